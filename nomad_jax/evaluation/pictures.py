"""PNG pictures of what a policy does (the paper's Fig. 4 style) and of its distance predictions."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def action_distribution(path: Path, obs: np.ndarray, goal: np.ndarray, uc: np.ndarray, gc: np.ndarray,
                        truth: np.ndarray, goal_pos: np.ndarray, label_distance: int, gc_dist: np.ndarray) -> None:
    """uc / gc: (K, L, 2) sampled trajectories, truth (L, 2), robot frame (x forward drawn up, y left
    drawn left), dataset units; obs / goal uint8 images."""
    plt = pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(12, 4))
    plot = lambda t, **kw: ax[0].plot(-np.concatenate([[0], t[:, 1]]), np.concatenate([[0], t[:, 0]]), **kw)  # noqa: E731
    for t in uc:
        plot(t, color="red", alpha=0.1)
    for t in gc:
        plot(t, color="green", alpha=0.1)
    plot(truth, color="magenta", lw=2, label="ground truth")
    ax[0].plot([0], [0], "o", color="green", label="robot")
    ax[0].plot([-goal_pos[1]], [goal_pos[0]], "*", color="red", ms=10, label="goal")
    ax[0].plot([], [], color="red", label=f"undirected ({len(uc)})")
    ax[0].plot([], [], color="green", label=f"goal-conditioned ({len(gc)})")
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("-y (left is left)")
    ax[0].set_ylabel("x forward (dataset units)")
    ax[0].legend(fontsize=7, loc="lower right")
    ax[1].imshow(obs)
    ax[1].set_title("observation (current)")
    ax[2].imshow(goal)
    ax[2].set_title(f"goal: label {label_distance}, predicted {gc_dist.mean():.1f} ± {gc_dist.std():.1f}")
    for a in ax[1:]:
        a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def distance_histogram(path: Path, pred: np.ndarray, true: np.ndarray) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].scatter(true, pred, s=8, alpha=0.5)
    lim = [0, max(float(np.max(true)), float(np.max(pred)), 1.0) + 1]
    ax[0].plot(lim, lim, "k--", lw=1)
    ax[0].set_xlabel("true temporal distance")
    ax[0].set_ylabel("predicted")
    ax[1].hist([true, pred], bins=21, label=["true", "predicted"])
    ax[1].legend()
    ax[1].set_xlabel("temporal distance (frames)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def learning_curve(path: Path, records: list[dict], batch_size: int) -> bool:
    """A training run's curves against samples trained, from its metrics.jsonl records: the distance
    head (test Spearman, closer-than accuracy), the test diffusion loss with the goal hidden and shown,
    and every periodic closed-loop benchmark's success rate and collisions. False (nothing drawn) when
    the run has no evaluation yet."""
    evals = [r for r in records if any(k.endswith("(test)") for k in r)]
    sims = sorted({k[4:-len(" success_rate")] for r in records for k in r
                   if k.startswith("sim ") and k.endswith(" success_rate")})
    if not evals and not sims:
        return False
    plt = pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))

    def curve(a, key, rows, **kw):
        rows = [r for r in rows if key in r]
        return a.plot([r["step"] * batch_size for r in rows], [r[key] for r in rows], **{"marker": "o", **kw})[0]

    curve(ax[0], "dist_spearman (test)", evals, label="Spearman (test)")
    curve(ax[0], "dist_closer_than_accuracy (test)", evals, label="closer-than accuracy (test)")
    ax[0].set_title("distance head")
    ax[0].set_ylim(-0.2, 1.0)
    curve(ax[1], "diffusion_eval_loss (goal masking) (test)", evals, label="goal hidden")
    curve(ax[1], "diffusion_eval_loss (no masking) (test)", evals, label="goal shown")
    ax[1].set_yscale("log")
    ax[1].set_title("diffusion loss (test)")
    for name in sims:
        line = curve(ax[2], f"sim {name} success_rate", records, label=f"{name} success")
        curve(ax[2], f"sim {name} collisions_per_episode", records, ls="--", color=line.get_color(),
              label=f"{name} collisions / episode")
    ax[2].set_title("closed loop (periodic, held-out worlds)")
    for a in ax:
        a.set_xlabel("samples trained")
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:  # a panel with nothing logged (no closed loop) has no legend
            a.legend(fontsize=7)
        else:
            a.text(0.5, 0.5, "not logged in this run", ha="center", va="center", transform=a.transAxes, color="gray")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


def distance_matrix(path: Path, distances: np.ndarray, true: np.ndarray, chosen: np.ndarray, title: str = "") -> None:
    """Predicted temporal distance (T ticks, N map nodes) as an image, with the true node and the
    localised one per tick drawn over it: a good head shows a dark valley along the true line."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    im = ax.imshow(distances.T, aspect="auto", origin="lower", cmap="viridis", interpolation="nearest")
    ax.plot(true, "w-", lw=1.5, label="true node")
    ax.plot(chosen, "r.", ms=3, label="localised")
    ax.set_xlabel("tick (0.25 s)")
    ax.set_ylabel("map node")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.colorbar(im, ax=ax, label="predicted distance (frames)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
