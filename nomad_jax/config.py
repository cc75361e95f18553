"""Model configuration: one frozen dataclass, named presets.

Every architectural number lives here. The `nomad` preset is the reference `nomad.yaml` merged over
`defaults.yaml` (see docs/architecture.md); `tiny` keeps every code path but is small enough that a test
compiles and runs it in seconds.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any


@dataclasses.dataclass(frozen=True)
class ActionStats:
    """Min-max statistics of the per-step action deltas, in dataset units (metres / waypoint spacing)."""

    min: tuple[float, float] = (-2.5, -4.0)
    max: tuple[float, float] = (5.0, 4.0)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """NoMaD architecture.

    Images are `image_size = (height, width)`; the observation holds `context_size + 1` frames, oldest
    first. `width_coefficient` / `depth_coefficient` scale the EfficientNet-B0 backbone exactly as
    EfficientNet does (1.0 / 1.0 is B0).
    """

    context_size: int = 3
    image_size: tuple[int, int] = (96, 96)
    encoding_size: int = 256
    num_layers: int = 4
    num_heads: int = 4
    ff_dim_factor: int = 4
    len_traj_pred: int = 8
    action_dim: int = 2
    down_dims: tuple[int, ...] = (64, 128, 256)
    diffusion_step_embed_dim: int = 256
    unet_kernel_size: int = 3
    unet_groups: int = 8
    num_diffusion_iters: int = 10
    max_goal_distance: int = 20
    width_coefficient: float = 1.0
    depth_coefficient: float = 1.0
    efficientnet_dropout: float = 0.2
    drop_connect_rate: float = 0.2
    transformer_dropout: float = 0.1
    # "shift": depthwise convs as k*k shifted multiply-adds (7x faster on XLA:CPU than a grouped conv);
    # "conv": feature_group_count conv (what accelerators are tuned for); "auto": shift on CPU only.
    depthwise_impl: str = "auto"
    # Frames per chunk when an EfficientNet runs over many frames: the trunk runs as a scan over chunks,
    # rematerialised in the backward pass, so each chunk's activations stay in cache (2x faster training
    # on XLA:CPU). -1: on CPU for large batches (see efficientnet._chunk_size), off elsewhere; 0: off.
    # Same result (GroupNorm is per frame).
    encoder_chunk: int = -1
    action_stats: ActionStats = ActionStats()

    @property
    def num_frames(self) -> int:
        return self.context_size + 1

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown ModelConfig fields: {sorted(unknown)}")
        d = dict(d)
        if "action_stats" in d and isinstance(d["action_stats"], dict):
            s = d["action_stats"]
            d["action_stats"] = ActionStats(min=tuple(s["min"]), max=tuple(s["max"]))
        for k in ("image_size", "down_dims"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "ModelConfig":
        return cls.from_dict(json.loads(text))


PRESETS: dict[str, ModelConfig] = {
    # The reference recipe (nomad.yaml): 15,697,915 parameters.
    "nomad": ModelConfig(),
    # Every code path of `nomad`, a few hundred thousand parameters, 32x32 images.
    "tiny": ModelConfig(
        image_size=(32, 32),
        encoding_size=32,
        num_layers=1,
        num_heads=2,
        ff_dim_factor=2,
        down_dims=(16, 32, 64),
        diffusion_step_embed_dim=32,
        width_coefficient=0.5,
        depth_coefficient=0.25,
    ),
}


def get_model_config(name: str, **overrides: Any) -> ModelConfig:
    """Returns the named preset with field overrides applied."""
    if name not in PRESETS:
        raise KeyError(f"unknown model preset {name!r}; choose from {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides)
