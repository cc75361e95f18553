"""Torch-free import of reference PyTorch checkpoints (`nomad.pth`)."""

from nomad_jax.convert.torch_import import (
    CheckpointMismatchError,
    infer_config,
    load_torch_checkpoint,
    state_dict_to_variables,
    strip_prefix,
)
from nomad_jax.convert.torch_pickle import CheckpointFormatError, read_state_dict, read_torch_file

__all__ = ["load_torch_checkpoint", "CheckpointMismatchError", "CheckpointFormatError", "infer_config",
           "read_state_dict", "read_torch_file", "state_dict_to_variables", "strip_prefix"]
