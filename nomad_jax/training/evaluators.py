"""Evaluators: small classes with `update(params, batch)` / `result()`, shared by the training loop's
periodic evaluation and `python -m nomad_jax.eval`."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nomad_jax.training.config import TrainConfig
from nomad_jax.training.step import losses


class DiffusionEvalLosses:
    """Reference `evaluate_nomad`: unmasked diffusion MSE under random / no / goal masking (one eps and t
    shared by the three), and `gc_dist_loss`, the distance MSE with the goal shown."""

    def __init__(self, cfg: TrainConfig, seed: int = 0):
        self.cfg, self.key = cfg, jax.random.key(seed)
        self.sums, self.n = {}, 0

        def fn(params, batch, key):
            b = batch["obs"].shape[0]
            masks = {"random masking": jax.random.uniform(jax.random.fold_in(key, 1), (b,)) < cfg.goal_mask_prob,
                     "no masking": jnp.zeros(b, bool), "goal masking": jnp.ones(b, bool)}
            out = {f"diffusion_eval_loss ({k})": losses(params, batch, key, cfg, False, m)["diffusion_mse_unmasked"]
                   for k, m in masks.items()}
            shown = losses(params, batch, key, cfg, False, masks["no masking"])
            out["gc_dist_loss"] = jnp.mean(shown["dist_sq"])
            return out

        self._fn = jax.jit(fn)

    def update(self, params, batch) -> None:
        self.key, k = jax.random.split(self.key)
        for name, v in self._fn(params, batch, k).items():
            self.sums[name] = self.sums.get(name, 0.0) + float(v)
        self.n += 1

    def result(self) -> dict[str, float]:
        return {k: v / max(self.n, 1) for k, v in self.sums.items()}
