"""Strict, torch-free import of a reference NoMaD state_dict into (ModelConfig, Flax variables)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from nomad_jax.config import ModelConfig, get_model_config
from nomad_jax.convert.rename import is_unused, iter_leaves, to_flax, torch_key
from nomad_jax.convert.torch_pickle import read_state_dict
from nomad_jax.models.nomad import param_shapes


class CheckpointMismatchError(ValueError):
    """The state_dict does not match the model: lists every missing, unexpected and mis-shaped tensor."""


def strip_prefix(state_dict: dict[str, np.ndarray], prefix: str = "module.") -> dict[str, np.ndarray]:
    """Drops a DataParallel `module.` prefix (only when every key carries it)."""
    if state_dict and all(k.startswith(prefix) for k in state_dict):
        return {k[len(prefix):]: v for k, v in state_dict.items()}
    return state_dict


def infer_config(sd: dict[str, np.ndarray], base: ModelConfig | None = None) -> ModelConfig:
    """The architecture numbers that the tensors determine, over `base` (default: the `nomad` preset).

    Head count and prediction horizon leave no trace in the weights and come from `base`.
    """
    base = base or get_model_config("nomad")
    over = {}
    if "vision_encoder.compress_obs_enc.weight" in sd:
        over["encoding_size"] = int(sd["vision_encoder.compress_obs_enc.weight"].shape[0])
        layers = {int(m.group(1)) for k in sd if (m := re.match(r"vision_encoder\.sa_encoder\.layers\.(\d+)\.", k))}
        if layers:
            over["num_layers"] = max(layers) + 1
        w1 = sd.get("vision_encoder.sa_encoder.layers.0.linear1.weight")
        if w1 is not None:
            over["ff_dim_factor"] = int(w1.shape[0]) // over["encoding_size"]
    pe = sd.get("vision_encoder.positional_encoding.pos_enc")
    if pe is not None:
        over["context_size"] = int(pe.shape[1]) - 2
    dims = []
    while (w := sd.get(f"noise_pred_net.down_modules.{len(dims)}.0.blocks.0.block.0.weight")) is not None:
        dims.append(int(w.shape[0]))
    if dims:
        over["down_dims"] = tuple(dims)
    w = sd.get("noise_pred_net.diffusion_step_encoder.3.weight")
    if w is not None:
        over["diffusion_step_embed_dim"] = int(w.shape[0])
    return dataclasses.replace(base, **over)


def state_dict_to_variables(sd: dict[str, np.ndarray], config: ModelConfig) -> dict:
    """Maps every Flax parameter from `sd`; raises CheckpointMismatchError naming every problem."""
    shapes = param_shapes(config)["params"]
    params, used, missing, misshaped, nonfinite = {}, set(), [], [], []
    for path, leaf in iter_leaves(shapes):
        key = torch_key(path)
        if key not in sd:
            missing.append(f"{key} (for {'/'.join(path)}, shape {tuple(leaf.shape)})")
            continue
        used.add(key)
        value = to_flax(path[-1], len(leaf.shape))(np.asarray(sd[key]))
        if tuple(value.shape) != tuple(leaf.shape):
            misshaped.append(f"{key}: checkpoint {tuple(sd[key].shape)} -> {tuple(value.shape)}, "
                             f"model expects {tuple(leaf.shape)}")
            continue
        if not np.all(np.isfinite(value)):
            nonfinite.append(key)
            continue
        node = params
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = value.astype(np.float32)
    unexpected = sorted(k for k in sd if k not in used and not is_unused(k))
    if missing or unexpected or misshaped or nonfinite:
        lines = ["checkpoint does not match the model config:"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped),
                             ("not finite (NaN or inf values)", nonfinite)):
            if items:
                lines.append(f"  {len(items)} {title}:")
                lines.extend(f"    {x}" for x in items)
        raise CheckpointMismatchError("\n".join(lines))
    return {"params": params}


def load_torch_checkpoint(path: str | Path, config: ModelConfig | None = None) -> tuple[ModelConfig, dict]:
    """Reads a reference `nomad.pth` without torch. Returns (config, {'params': ...}) as NumPy arrays.

    With `config=None` the architecture is inferred from the tensor shapes over the `nomad` preset.
    Strict: any missing, unexpected (other than the known-unused) or mis-shaped tensor is an error.
    """
    sd = strip_prefix(read_state_dict(path))
    config = config or infer_config(sd)
    return config, state_dict_to_variables(sd, config)
