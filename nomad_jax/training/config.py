"""Training configuration: a frozen dataclass with named presets (`nomad`, `demo`, `tiny`)."""

from __future__ import annotations

import dataclasses
from typing import Any

from nomad_jax.config import ModelConfig, from_dict, get_model_config
from nomad_jax.data.pipeline import DataConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    model: ModelConfig = get_model_config("nomad")
    data: DataConfig = DataConfig()
    batch_size: int = 256  # global, over all processes and devices
    steps: int = 100_000
    lr: float = 1e-4
    warmup_steps: int = 1000
    weight_decay: float = 0.01
    clip_norm: float | None = None  # global-norm clipping; the reference clips nothing
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    goal_mask_prob: float = 0.5
    alpha: float = 1e-4  # loss = alpha * distance + (1 - alpha) * diffusion
    fsdp: int = 1  # devices per parameter shard (1: replicate parameters)
    seed: int = 0
    log_every: int = 50
    eval_every: int = 1000
    eval_batches: int = 4
    eval_sampling: bool = True  # also the sampled-trajectory metrics (uc_/gc_*), as the reference logs
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    init_from: str | None = None  # a model directory (e.g. converted from nomad.pth): fine-tune from it

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        """What `to_dict` wrote (a run's config.json or checkpoint meta)."""
        return from_dict(cls, d)


def _small_model(**kw) -> ModelConfig:
    return get_model_config("nomad", image_size=(64, 64), encoding_size=128, num_layers=2, num_heads=4,
                            down_dims=(32, 64, 128), diffusion_step_embed_dim=64, width_coefficient=0.5,
                            depth_coefficient=0.5, **kw)


PRESETS: dict[str, TrainConfig] = {
    # The reference recipe at batch 256 (per-step warmup + cosine; see docs/training.md).
    "nomad": TrainConfig(data=DataConfig(datasets=("recon", "go_stanford", "cory_hall", "tartan_drive", "sacson"))),
    # The README's main job: a small model on the bundled simulator data, a few minutes on a laptop CPU.
    "demo": TrainConfig(model=_small_model(), data=DataConfig(datasets=("minisim",)),
                        batch_size=32, steps=300, lr=3e-4, warmup_steps=30, log_every=10, eval_every=150,
                        eval_batches=2, checkpoint_every=100),
    # Seconds: the tests' configuration.
    "tiny": TrainConfig(model=get_model_config("tiny"),
                        data=DataConfig(datasets=("minisim",), shuffle_buffer=64, negative_buffer=32),
                        batch_size=8, steps=6, lr=1e-3, warmup_steps=2, log_every=1, eval_every=3,
                        eval_batches=1, eval_sampling=False, checkpoint_every=2),
}


def get_train_config(name: str, **overrides: Any) -> TrainConfig:
    if name not in PRESETS:
        raise KeyError(f"unknown training preset {name!r}; choose from {sorted(PRESETS)}")
    return apply_overrides(PRESETS[name], overrides)


def apply_overrides(cfg: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """Dotted overrides: {'lr': 3e-4, 'data.shuffle_buffer': 100, 'model.num_layers': 2}."""
    nested: dict[str, dict[str, Any]] = {}
    flat = {}
    for k, v in overrides.items():
        if "." in k:
            head, tail = k.split(".", 1)
            nested.setdefault(head, {})[tail] = v
        else:
            flat[k] = v
    for head, sub in nested.items():
        flat[head] = dataclasses.replace(getattr(cfg, head), **sub)
    return dataclasses.replace(cfg, **flat)
