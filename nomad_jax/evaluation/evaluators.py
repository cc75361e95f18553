"""Evaluators: small classes with `update(params, batch)` / `result()`, shared by the training loop's
periodic evaluation and `python -m nomad_jax.eval`. They are handed what they evaluate (the run's
objective, the model config) rather than reaching for the training code."""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.config import ModelConfig


class DiffusionEvalLosses:
    """Reference `evaluate_nomad`: unmasked diffusion MSE under random / no / goal masking (one eps and t
    shared by the three), and `gc_dist_loss`, the distance MSE with the goal shown.

    `objective(params, batch, rng, train, goal_mask)` -> {"diffusion_mse_unmasked", "dist_sq", ...}, with
    a `goal_mask_prob` attribute (`training.step.Objective`); hashable, so one program per objective."""

    def __init__(self, objective: Callable, seed: int = 0):
        self.key = jax.random.key(seed)
        self.sums, self.n = {}, 0
        self._fn = _diffusion_eval_fn(objective)

    def update(self, params, batch) -> None:
        self.key, k = jax.random.split(self.key)
        for name, v in self._fn(params, batch, k).items():
            self.sums[name] = self.sums.get(name, 0.0) + float(v)
        self.n += 1

    def result(self) -> dict[str, float]:
        return {k: v / max(self.n, 1) for k, v in self.sums.items()}


@functools.lru_cache(maxsize=8)
def _diffusion_eval_fn(objective):
    """One compiled program per objective, shared by every evaluator instance (EMA and raw weights)."""

    def fn(params, batch, key):
        b = batch["obs"].shape[0]
        masks = {"random masking": jax.random.uniform(jax.random.fold_in(key, 1), (b,)) < objective.goal_mask_prob,
                 "no masking": jnp.zeros(b, bool), "goal masking": jnp.ones(b, bool)}
        losses = {k: objective(params, batch, key, False, m) for k, m in masks.items()}
        out = {f"diffusion_eval_loss ({k})": v["diffusion_mse_unmasked"] for k, v in losses.items()}
        out["gc_dist_loss"] = jnp.mean(losses["no masking"]["dist_sq"])  # the goal shown to every sample
        return out

    return jax.jit(fn)


class SamplingMetrics:
    """Reference `_compute_losses_nomad`: one sampled trajectory per example for the undirected (goal
    hidden) and goal-conditioned paths -> uc_* / gc_* action metrics (gc against `goal_actions`, the
    goal-shown labels); gc_dist_loss; plus the distance head's rank
    correlation and closer-than accuracy, the spread of `spread_samples` undirected samples
    (multimodality) and whether the goal-conditioned samples stop at a near goal. Keeps per-dataset
    breakdowns."""

    def __init__(self, model: ModelConfig, seed: int = 0, spread_samples: int = 8):
        self.model, self.k, self.rng = model, spread_samples, np.random.default_rng(seed)
        self._run = _sampling_fn(model)
        self.rows: list[dict] = []

    def _noise(self, b):
        shape = (b, self.model.len_traj_pred, self.model.action_dim)
        n = self.model.num_diffusion_iters
        return (self.rng.standard_normal(shape).astype(np.float32),
                self.rng.standard_normal((n,) + shape).astype(np.float32))

    def samples(self, params, batch, goal_hidden: bool, repeats: int = 1):
        """(B, repeats, L, 2) trajectories in dataset units and (B, repeats) distances."""
        return self._draw(params, batch, [(goal_hidden, repeats)])[0]

    def _draw(self, params, batch, plan: list[tuple[bool, int]]):
        """`samples` for each (goal_hidden, repeats) of `plan`, run as one batch through one program (the
        noise is drawn part by part, in order, as separate calls would draw it)."""
        b = len(batch["obs"])
        rep = lambda x, r: np.repeat(np.asarray(x), r, axis=0)  # noqa: E731
        obs = np.concatenate([rep(batch["obs"], r) for _, r in plan])
        goal = np.concatenate([rep(batch["goal"], r) for _, r in plan])
        hidden = np.concatenate([np.full(b * r, h) for h, r in plan])
        noise = [self._noise(b * r) for _, r in plan]
        init, z = np.concatenate([n[0] for n in noise]), np.concatenate([n[1] for n in noise], axis=1)
        pos, d = (np.asarray(x) for x in self._run(params, obs, goal, hidden, init, z))
        out, start = [], 0
        for _, r in plan:
            out.append((pos[start:start + b * r].reshape(b, r, *pos.shape[1:]), d[start:start + b * r].reshape(b, r)))
            start += b * r
        return out

    def update(self, params, batch) -> None:
        (uc, _), (gc, dist), (spread, _) = self._draw(params, batch, [(True, 1), (False, 1), (True, self.k)])
        for i in range(len(batch["obs"])):
            self.rows.append({"uc": uc[i, 0], "gc": gc[i, 0], "dist_pred": float(dist[i, 0]),
                              "spread": spread[i], "actions": batch["actions"][i],
                              "goal_actions": batch["goal_actions"][i],
                              "goal_pos": batch["goal_pos"][i],
                              "distance": int(batch["distance"][i]), "mask": bool(batch["action_mask"][i]),
                              "negative": bool(batch["goal_is_negative"][i]),
                              "dataset": int(batch["dataset_index"][i])})

    def result(self, rows: list[dict] | None = None) -> dict[str, float]:
        from nomad_jax.evaluation import metrics as M

        rows = self.rows if rows is None else rows
        if not rows:
            return {}
        st = lambda k: np.stack([r[k] for r in rows])  # noqa: E731
        label, mask, dist, pred = st("actions"), st("mask"), st("distance"), st("dist_pred")
        # gc against what a goal-shown sample learns (the same labels unless they stop at the goal), on
        # the same samples as uc
        out = {**M.action_metrics(st("uc"), label, mask, "uc"),
               **M.action_metrics(st("gc"), st("goal_actions"), mask, "gc"),
               "gc_dist_loss": float(np.mean((pred - dist) ** 2)),
               "dist_spearman": M.spearman(pred, dist), "dist_closer_than_accuracy": M.closer_than_accuracy(pred, dist),
               "uc_sample_spread": M.sample_spread(st("spread")),
               **M.near_goal_travel(st("gc"), st("goal_pos"), dist, st("negative")), "num_samples": len(rows)}
        return out

    def per_dataset(self) -> dict[int, dict[str, float]]:
        keys = sorted({r["dataset"] for r in self.rows})
        return {k: self.result([r for r in self.rows if r["dataset"] == k]) for k in keys}


@functools.lru_cache(maxsize=8)
def _sampling_fn(model_cfg):
    """Encode -> K-step sampling -> waypoints in dataset units, and the distance head; compiled once."""
    from nomad_jax.actions import normalized_to_positions
    from nomad_jax.data.preprocess import to_model_input
    from nomad_jax.diffusion import DDPM
    from nomad_jax.models.nomad import NoMaD

    model, ddpm, stats = NoMaD(model_cfg), DDPM.of(model_cfg), model_cfg.action_stats

    def run(params, obs, goal, mask, init, z):
        c = model.apply(params, to_model_input(obs), to_model_input(goal), mask, method=NoMaD.encode)
        eps = lambda x, t: model.apply(params, x, t, c, method=NoMaD.predict_noise)  # noqa: E731
        return normalized_to_positions(ddpm.sample(eps, init, z), stats), \
            model.apply(params, c, method=NoMaD.predict_distance)

    return jax.jit(run)
