"""Flax (linen) modules of NoMaD. Import needs only jax and flax (the `train` extra, Python 3.12 or newer)."""

from nomad_jax.hosts import require_training_python

require_training_python("the model in JAX (nomad_jax.models)")

from nomad_jax.config import PRESETS, ModelConfig, get_model_config
from nomad_jax.models.nomad import DistanceHead, NoMaD, count_params, dummy_inputs, init_variables, param_shapes

__all__ = ["NoMaD", "DistanceHead", "ModelConfig", "PRESETS", "get_model_config", "count_params",
           "dummy_inputs", "init_variables", "param_shapes"]
