"""python -m research.compare OUT.png LABEL=DIR [LABEL=DIR ...]

Closed-loop results of several policies side by side: for each LABEL=DIR, the benchmark reports
DIR/bench{block}/{navigation,exploration}/report.json (the layout `launch/sim_dagger.sh` writes), or,
where DIR contains `{block}`, DIR with the block filled in (e.g. `runs/sim20_bench{block}`), holding
either a benchmark's `{navigation,exploration}/report.json` or an `eval --sim` output (its checkpoint's
`sim/{navigation,exploration}/checkpoint/report.json`). Prints one
JSON object (successes, SPL and collisions per policy, benchmark and block) and draws OUT.png: successes
of each benchmark and block per policy, with the issue's goals drawn in.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

KINDS = ("navigation", "exploration")
BLOCKS = (0, 1)
GOALS = {"navigation": 0.9, "exploration": 0.8}  # issue 14's success goals


def read_reports(template: str) -> dict[str, dict]:
    """{"navigation, block 0": report, ...} of the reports that exist under `template`."""
    if "{block}" not in template:
        template = str(Path(template) / "bench{block}")
    out = {}
    for kind in KINDS:
        for b in BLOCKS:
            d = Path(template.format(block=b))
            for p in (d / kind / "report.json", d / "sim" / kind / "checkpoint" / "report.json"):
                if p.is_file():
                    out[f"{kind}, block {b}"] = json.loads(p.read_text())
                    break
    return out


def table(runs: dict[str, dict[str, dict]]) -> dict:
    return {label: {col: {"successes": sum(e["success"] for e in r["episodes"]), "episodes": len(r["episodes"]),
                          "spl": round(r["summary"]["spl"], 3),
                          "collisions_per_episode": round(r["summary"]["collisions_per_episode"], 2)}
                    for col, r in reports.items()}
            for label, reports in runs.items()}


def draw(path: str | Path, rows: dict) -> None:
    from nomad_jax.evaluation.pictures import pyplot

    plt = pyplot()
    cols = [f"{k}, block {b}" for k in KINDS for b in BLOCKS]
    fig, ax = plt.subplots(figsize=(2 + 1.7 * len(rows), 4))
    w = 0.8 / len(cols)
    for j, col in enumerate(cols):
        # A benchmark a policy was not run on gets no bar (NaN), not a zero that reads as a result.
        rates = [rows[r][col]["successes"] / rows[r][col]["episodes"] if col in rows[r] else float("nan") for r in rows]
        ax.bar([i + (j - (len(cols) - 1) / 2) * w for i in range(len(rows))], rates, w, label=col)
    for kind, goal in GOALS.items():
        ax.axhline(goal, ls=":", c="gray")
        ax.text(-0.45, goal + 0.01, f"{kind} goal ({goal:.0%})", fontsize=8, color="gray")
    ax.set_xticks(range(len(rows)), list(rows))
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate")
    ax.set_title("closed loop on the held-out blocks of worlds")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0.0, 0.76))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m research.compare", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", help="the PNG to write")
    ap.add_argument("runs", nargs="+", metavar="LABEL=DIR")
    args = ap.parse_args(argv)
    runs = {}
    for arg in args.runs:
        label, sep, where = arg.partition("=")
        if not sep or not label or not where:
            print(f"error: {arg!r}: expected LABEL=DIR", file=sys.stderr)
            return 2
        runs[label] = read_reports(where)
        if not runs[label]:
            print(f"error: {arg!r}: no benchmark report under {where}", file=sys.stderr)
            return 2
    if Path(args.out).suffix.lower() != ".png" or any(Path(args.out).resolve() == Path(w).resolve()
                                                       for w in (a.partition("=")[2] for a in args.runs)):
        print(f"error: OUT {args.out!r} must be a new .png file, not one of the inputs", file=sys.stderr)
        return 2
    rows = table(runs)
    draw(args.out, rows)
    print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
