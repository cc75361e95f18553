"""Robot ticks on JAX and on ONNX Runtime exports, measured alternately in one process: A/B figures that a
noisy machine cannot tilt (each round times every backend in turn; the report is the median of the
rounds' medians, and each export's ratio to JAX per round).

    python -m research.onnx_ab CHECKPOINT EXPORT [EXPORT ...] [--rounds 8] [--ticks 10]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from nomad_jax.bench.inference import _camera, _median_ms
from nomad_jax.camera import CAMERA
from nomad_jax.runtime.policy import Policy


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("exports", nargs="+")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--ticks", type=int, default=10)
    args = ap.parse_args(argv)
    policies = {"jax": Policy.from_checkpoint(args.checkpoint)}
    policies.update({e: Policy.from_checkpoint(e) for e in args.exports})
    rng = np.random.default_rng(0)
    goals = [rng.integers(0, 255, CAMERA.image_size + (3,), np.uint8) for _ in range(10)]
    camera = _camera()
    for p in policies.values():
        for _ in range(6):
            p.observe(camera())
    rows = {name: {"explore": [], "navigate": []} for name in policies}
    for _ in range(args.rounds):
        for name, p in policies.items():
            rows[name]["explore"].append(_median_ms(lambda: p.explore(camera()), args.ticks, warmup=1))
            rows[name]["navigate"].append(_median_ms(lambda: p.navigate(goals, camera()), args.ticks, warmup=1))
    out = {}
    for name, r in rows.items():
        out[name] = {f"{m}_ms": round(float(np.median(v)), 2) for m, v in r.items()}
        if name != "jax":
            out[name].update({f"{m}_ratio": round(float(np.median(np.array(v) / np.array(rows["jax"][m]))), 3)
                              for m, v in r.items()})
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
