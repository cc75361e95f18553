"""Metric functions on NumPy arrays, with the reference's names and definitions (reference-nomad.md
section 5) plus what the reference lacks. Shapes: actions (B, L, 2) in dataset units; mask (B,)."""

from __future__ import annotations

import numpy as np

EPS = 1e-8


def action_reduce(per_elem: np.ndarray, mask: np.ndarray) -> float:
    """Reference `action_reduce`: per-sample mean over non-batch dims, then mean(v m) / (mean(m) + 0.01)."""
    v = per_elem.reshape(per_elem.shape[0], -1).mean(axis=1)
    m = np.asarray(mask, np.float64)
    return float((v * m).mean() / (m.mean() + 1e-2))


def cosine(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    """torch.nn.functional.cosine_similarity (eps 1e-8)."""
    na = np.maximum(np.linalg.norm(a, axis=axis), EPS)
    nb = np.maximum(np.linalg.norm(b, axis=axis), EPS)
    return (a * b).sum(axis=axis) / (na * nb)


def action_metrics(pred: np.ndarray, label: np.ndarray, mask: np.ndarray, prefix: str) -> dict[str, float]:
    """`{prefix}_action_loss`, `{prefix}_action_waypts_cos_sim`, `{prefix}_multi_action_waypts_cos_sim`."""
    b = len(pred)
    return {f"{prefix}_action_loss": action_reduce((pred - label) ** 2, mask),
            f"{prefix}_action_waypts_cos_sim": action_reduce(cosine(pred[..., :2], label[..., :2]), mask),
            f"{prefix}_multi_action_waypts_cos_sim": action_reduce(
                cosine(pred[..., :2].reshape(b, -1), label[..., :2].reshape(b, -1)), mask)}


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Rank correlation (average ranks for ties); nan for constant input."""
    def ranks(v):
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v))
        for val in np.unique(v):  # average ties
            idx = v == val
            r[idx] = r[idx].mean()
        return r

    rx, ry = ranks(np.asarray(x, float)), ranks(np.asarray(y, float))
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def closer_than_accuracy(pred: np.ndarray, true: np.ndarray) -> float:
    """Over all pairs with different true distances: how often the prediction orders them right (the
    decision topological navigation makes)."""
    pred, true = np.asarray(pred, float), np.asarray(true, float)
    dp, dt = pred[:, None] - pred[None], true[:, None] - true[None]
    valid = dt != 0
    return float((np.sign(dp[valid]) == np.sign(dt[valid])).mean()) if valid.any() else float("nan")


def sample_spread(samples: np.ndarray) -> float:
    """Multimodality of K samples per observation (B, K, L, 2): mean distance of the final waypoints
    to their per-observation mean."""
    end = samples[:, :, -1, :]
    return float(np.linalg.norm(end - end.mean(axis=1, keepdims=True), axis=-1).mean())


def near_goal_travel(pred: np.ndarray, goal_pos: np.ndarray, distance: np.ndarray, negative: np.ndarray,
                     within: int = 3) -> dict[str, float]:
    """Whether goal-conditioned samples stop at a goal that close: over positive goals 1..`within` steps
    ahead (where the reference masks the action loss out), the mean length of the samples' last waypoint,
    `gc_near_goal_travel`, beside the goals' own distance, `near_goal_distance` (dataset units). A policy
    that stops at the goal travels about as far as the goal; one that drives on travels its usual 8 steps.
    pred (B, L, 2), goal_pos (B, 2); nan where the batch has no such goal."""
    sel = ~np.asarray(negative, bool) & (np.asarray(distance) >= 1) & (np.asarray(distance) <= within)
    if not sel.any():
        return {"gc_near_goal_travel": float("nan"), "near_goal_distance": float("nan")}
    return {"gc_near_goal_travel": float(np.linalg.norm(pred[sel, -1], axis=-1).mean()),
            "near_goal_distance": float(np.linalg.norm(goal_pos[sel], axis=-1).mean())}
