"""The bfloat16-against-float32 comparison of research/dtype_ab.sh: each run's last test metrics, the
spread between seeds at one dtype, and the difference between dtypes at one seed.

    python research/dtype_ab.py OUTDIR   (one JSON object on stdout)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def last_test(run: Path) -> dict:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rows = [r for r in rows if any(k.endswith("(test)") for k in r)]
    last = rows[-1]
    return {"step": last["step"], **{k: v for k, v in last.items() if k.endswith("(test)")}}


def main(out: Path) -> dict:
    runs = {p.name: last_test(p) for p in sorted(out.iterdir()) if (p / "metrics.jsonl").exists()}
    metrics = sorted({k for r in runs.values() for k in r if k != "step"})
    seeds = sorted({name.rsplit("_seed", 1)[1] for name in runs})
    table = {}
    for k in metrics:
        v = {name: r.get(k) for name, r in runs.items()}
        seed_spread = max(abs(v[f"{dt}_seed{seeds[0]}"] - v[f"{dt}_seed{seeds[1]}"]) for dt in ("float32", "bfloat16"))
        dtype_diff = max(abs(v[f"bfloat16_seed{s}"] - v[f"float32_seed{s}"]) for s in seeds)
        table[k] = {"runs": v, "seed_spread": seed_spread, "dtype_difference": dtype_diff,
                    "within_spread": dtype_diff <= seed_spread}
    return {"runs": runs, "metrics": table}


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1])), indent=2))
