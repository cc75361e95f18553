"""Numerical parity against golden outputs of the reference PyTorch model (`model_cases.npz` layout).

PyTorch layouts in, ours out: obs (B, 3T, H, W) with frames stacked on channels oldest first ->
(B, T, H, W, 3); goal (B, 3, H, W) -> (B, H, W, 3).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.config import ModelConfig
from nomad_jax.diffusion import DDPM
from nomad_jax.models.nomad import NoMaD


def obs_from_torch(obs_nchw: np.ndarray) -> np.ndarray:
    """(B, 3T, H, W) -> (B, T, H, W, 3)."""
    b, c, h, w = obs_nchw.shape
    return np.ascontiguousarray(obs_nchw.reshape(b, c // 3, 3, h, w).transpose(0, 1, 3, 4, 2))


def image_from_torch(img_nchw: np.ndarray) -> np.ndarray:
    """(B, 3, H, W) -> (B, H, W, 3)."""
    return np.ascontiguousarray(img_nchw.transpose(0, 2, 3, 1))


@functools.lru_cache(maxsize=4)
def programs(config: ModelConfig) -> dict[str, Callable]:
    """The model's jitted pieces with the weights as an argument (not baked in as constants), shared by
    every parity check of one config in the process:
    encode(v, obs, goal, goal_mask) -> c; distance(v, c) -> (B,); noise(v, x, t, c) -> eps;
    sample(v, c, init_noise, step_noise) -> x_0 (the full reverse chain, one sample per context)."""
    model, ddpm = NoMaD(config), DDPM.of(config)

    def sample(v, c, init, z):
        return ddpm.sample(lambda x, t: model.apply(v, x, t, c, method=NoMaD.predict_noise), init, z)

    return {"encode": jax.jit(lambda v, o, g, m: model.apply(v, o, g, m, method=NoMaD.encode)),
            "distance": jax.jit(lambda v, c: model.apply(v, c, method=NoMaD.predict_distance)),
            "noise": jax.jit(lambda v, x, t, c: model.apply(v, x, t, c, method=NoMaD.predict_noise)),
            "sample": jax.jit(sample)}


def reference_outputs(config: ModelConfig, variables: dict, cases: dict) -> dict[str, np.ndarray]:
    """Our outputs for the inputs of a golden case file, keyed like the file's outputs."""
    f = programs(config)
    obs, goal = obs_from_torch(cases["obs_img"]), image_from_torch(cases["goal_img"])
    c_ref = jnp.asarray(cases["encoder_out"])  # each head is checked on the reference's own input
    return {
        "encoder_out": np.asarray(f["encode"](variables, obs, goal, cases["goal_hidden"])),
        "distance_out": np.asarray(f["distance"](variables, c_ref))[:, None],
        "unet_out": np.asarray(f["noise"](variables, cases["unet_sample"], cases["unet_timestep"], c_ref)),
        "sampling_out": np.asarray(f["sample"](variables, c_ref, cases["sampling_init_noise"],
                                               cases["sampling_step_noise"])),
    }


CASE_KEYS = ("obs_img", "goal_img", "goal_hidden", "encoder_out", "distance_out", "unet_sample", "unet_timestep",
             "unet_out", "sampling_init_noise", "sampling_step_noise", "sampling_out")


def parity_report(config: ModelConfig, variables: dict, cases: dict) -> dict[str, float]:
    """{output name: max abs error} against golden cases (a loaded `model_cases.npz`)."""
    missing = [k for k in CASE_KEYS if k not in cases]
    if missing:
        raise ValueError(f"golden cases lack {missing}")
    ours = reference_outputs(config, variables, cases)
    return {k: float(np.max(np.abs(v - cases[k]))) for k, v in ours.items()}
