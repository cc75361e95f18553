"""Draws docs/results_compute_curve.png: closed-loop successes of the `sim` recipe against the samples it
trained on, from the seeded scores recorded in research/results-log.md (the rows named below; their
`runs/` were on other machines). Run from the project root: `python -m research.compute_curve`.

Each score is (navigation block 0, navigation block 1, exploration block 0, exploration block 1), successes
of 20, one `sim.benchmark --seed S` draw each. Samples: the base's 5000 steps x 32, then 2000 x 32 for each
DAgger round's fine-tune.
"""

from __future__ import annotations

import numpy as np

from nomad_jax.evaluation.pictures import pyplot
from research.compare import GOALS  # issue 14's success goals

BASE, ROUND = 5000 * 32, 2000 * 32
# (label, DAgger rounds, {seed: scores}, drawn this many thousand samples aside so points of one x do not
# overlap); rows of docs/results.md's table.
RUNS = [
    ("run 46's base", 0, {0: (4, 8, 3, 4), 1: (6, 6, 5, 3)}, 0),
    ("run 46: the one command", 1, {0: (7, 7, 5, 8), 1: (8, 9, 8, 9)}, -5),
    ("run 40: the one command", 1, {0: (9, 7, 7, 8), 1: (10, 9, 9, 8)}, 0),
    ("run 41: round 2", 2, {0: (5, 8, 11, 12), 1: (10, 11, 11, 11), 2: (11, 8, 9, 10)}, 0),
    ("run 42: round 3", 3, {0: (8, 10, 7, 9), 1: (10, 11, 6, 13)}, 0),
    ("run 43: round 4", 4, {0: (6, 11, 9, 12), 1: (8, 10, 9, 11)}, 0),
    ("run 45: the reference's U-Net width", 1, {0: (9, 4, 12, 7), 1: (6, 7, 10, 11)}, 5),
]


def main(out: str = "docs/results_compute_curve.png") -> None:
    plt = pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.5))
    markers = iter("osD^vPX")
    for label, rounds, seeds, dx in RUNS:
        scores = np.array(list(seeds.values()), float)
        x = (BASE + rounds * ROUND) / 1e3 + dx
        m = next(markers)
        ax.scatter([x] * len(scores), scores.sum(1), marker=m, label=f"{label} ({len(scores)} draws)")
        ax.plot([x - 3, x + 3], [scores.sum(1).mean()] * 2, c="k", lw=1)
        for cols, c in (([0, 1], "C0"), ([2, 3], "C1")):  # navigation, exploration
            rate = scores[:, cols].sum() / (20 * len(cols) * len(scores))
            bx.scatter([x], [rate], marker=m, c=c)
    goal = 40 * GOALS["navigation"] + 40 * GOALS["exploration"]
    ax.axhline(80, ls="--", c="gray")
    t = ax.get_yaxis_transform()
    ax.text(0.02, 77, "expert: 80 of 80", fontsize=8, color="gray", transform=t)
    ax.axhline(goal, ls=":", c="gray")
    ax.text(0.02, goal + 1, f"the navigation and exploration goals: {goal:.0f} of 80", fontsize=8, color="gray", transform=t)
    ax.text(0.02, 2, "random walk: 0 of 80", fontsize=8, color="gray", transform=t)
    ax.set(xlabel="training samples (thousands): the base, then 64 k per DAgger round",
           ylabel="successes of 80 (2 benchmarks x 2 blocks x 20)", ylim=(0, 82))
    ax.legend(fontsize=7, loc="lower right")
    for kind, g in GOALS.items():
        c = "C0" if kind == "navigation" else "C1"
        bx.axhline(g, ls=":", c=c)
        bx.text(0.02, g + 0.01, f"{kind} goal ({g:.0%})", fontsize=8, color=c, transform=bx.get_yaxis_transform())
    bx.scatter([], [], c="C0", label="navigation")
    bx.scatter([], [], c="C1", label="exploration")
    bx.set(xlabel="training samples (thousands)", ylabel="success rate over both blocks and all draws",
           ylim=(0, 1))
    bx.legend(fontsize=8, loc="lower right")
    fig.suptitle("The `sim` recipe on 2 CPU cores: successes against training samples (docs/results.md)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(out)


if __name__ == "__main__":
    main()
