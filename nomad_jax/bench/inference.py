"""python -m nomad_jax.bench inference [--preset nomad] [--runs 30] [--checkpoint DIR]

Latency of one robot tick, batch 1, JAX on this CPU, median over runs after warm-up:
- exploration: encode the context (goal hidden) + 10 denoising steps for 8 samples;
- navigation: encode against 10 candidate goal images (frames encoded once) + distances + 10 denoising
  steps for 8 samples toward the chosen subgoal.
Random weights of the preset unless --checkpoint is given (latency does not depend on the values).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from nomad_jax.bench.common import emit, machine, peak_rss_mb


def _median_ms(fn, runs: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(float(np.median(times)) * 1e3, 2)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.bench inference", description=__doc__)
    ap.add_argument("--preset", default="nomad")
    ap.add_argument("--checkpoint")
    ap.add_argument("--runs", type=int, default=30)
    args = ap.parse_args(argv)

    import jax

    from nomad_jax.config import get_model_config
    from nomad_jax.models.nomad import init_variables
    from nomad_jax.runtime.policy import Policy

    if args.checkpoint:
        policy = Policy.from_checkpoint(args.checkpoint)
    else:
        cfg = get_model_config(args.preset)
        policy = Policy(cfg, init_variables(cfg, 0))
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (120, 160, 3), np.uint8) for _ in range(12)]
    for f in frames[:6]:
        policy.observe(f)
    block = lambda out: jax.block_until_ready(out.trajectories)  # noqa: E731
    explore = _median_ms(lambda: block(policy.explore()), args.runs)
    navigate = _median_ms(lambda: block(policy.navigate(frames[:10])), args.runs)
    emit({"benchmark": "inference", "preset": args.preset, "backend": f"jax-{jax.default_backend()}",
          "explore_tick_ms": explore, "navigate_tick_10_goals_ms": navigate, "samples": policy.k,
          "denoising_steps": policy.n_steps, "runs": args.runs,
          "reference_pytorch_ms": {"explore_tick": 125, "navigate_tick_10_goals": 360},
          "onnxruntime": "not exported yet (issue 6)", "peak_rss_mb": round(peak_rss_mb(), 1), **machine()})
