"""Flax (linen) modules of NoMaD. Import needs only jax and flax."""

from nomad_jax.config import PRESETS, ModelConfig, get_model_config
from nomad_jax.models.nomad import DistanceHead, NoMaD, count_params, dummy_inputs, init_variables, param_shapes

__all__ = ["NoMaD", "DistanceHead", "ModelConfig", "PRESETS", "get_model_config", "count_params",
           "dummy_inputs", "init_variables", "param_shapes"]
