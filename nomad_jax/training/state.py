"""Train state, optimiser, learning-rate schedule and EMA."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from nomad_jax.training.config import TrainConfig


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer updates done
    params: Any
    ema_params: Any
    opt_state: Any
    rng: jax.Array  # uint32 key data (a raw array, so orbax stores it like any other leaf)


def lr_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warmup from 0 over `warmup_steps`, then cosine decay to 0 at `steps`, per optimizer step.

    (The reference steps a per-epoch schedule twice per epoch: one full cosine down-and-up in 100
    epochs. We run the schedule it intended; docs/training.md.)
    """
    warmup = max(cfg.warmup_steps, 1)
    return optax.warmup_cosine_decay_schedule(0.0, cfg.lr, warmup, max(cfg.steps, warmup + 1), 0.0)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """AdamW (torch defaults: b1 0.9, b2 0.999, eps 1e-8) with weight decay on every parameter."""
    tx = optax.adamw(lr_schedule(cfg), b1=0.9, b2=0.999, eps=1e-8, weight_decay=cfg.weight_decay)
    if cfg.clip_norm:
        tx = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), tx)
    return tx


def ema_decay(n: jax.Array, power: float = 0.75, max_decay: float = 0.9999) -> jax.Array:
    """diffusers 0.11.1 EMAModel: 0 for the first two updates, then min(max, 1 - n^-power)."""
    n = n.astype(jnp.float32)
    return jnp.where(n <= 1, 0.0, jnp.minimum(max_decay, 1.0 - jnp.maximum(n, 1.0) ** -power))


def ema_update(ema, params, decay):
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)
