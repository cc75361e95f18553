"""python -m nomad_jax.bench inference [--preset nomad] [--runs 30] [--checkpoint DIR] [--onnx DIR|auto|none]
                                      [--steps N]
                                      [--scaling]

Latency of one robot tick, batch 1, median over runs after warm-up, for JAX on this CPU and for the
ONNX export on ONNX Runtime (CPU execution provider), through the same `Policy`. A tick is what a robot
runs at its control rate: one new camera frame (crop and resize included), then
- exploration: encode the context (goal hidden) + 10 denoising steps for 8 samples;
- navigation: encode against 10 candidate goal images (frames encoded once) + distances + 10 denoising
  steps for 8 samples toward the chosen subgoal.
The policy keeps each frame's observation token, so a tick encodes its new frame only (on ONNX Runtime
through the export's token graphs; an export made before them encodes the whole context every tick).
Random weights of the preset unless --checkpoint is given (latency does not depend on the values). A
--checkpoint that is an ONNX export is measured on ONNX Runtime alone: the robot install (no JAX) runs
that. Each timing is keyed by what ran it (`jax_<version>_<platform>`, `onnxruntime_<version>_<provider>`),
and `checkpoint` says what was measured (the preset's random weights, or the path and its kind).
`--onnx auto` exports the same weights once into runs/bench/ (a few minutes) and reuses that export
(exporting again when it lacks graphs the exporter now writes).
`--steps N`: N denoising steps instead of the model's 10 (an auto export of its own: the exported sampler
is unrolled, so its size and export time grow with the steps).
`--scaling` adds how the JAX ticks grow: navigation against the number of goal candidates, exploration
against the samples K and the denoising steps (one compile per point).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nomad_jax.bench.common import emit, machine, peak_rss_mb
from nomad_jax.camera import CAMERA
from nomad_jax.cli import positive_int


def _median_ms(fn, runs: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(float(np.median(times)) * 1e3, 2)


def _camera(seed: int = 0):
    """A new camera frame (`CAMERA.image_size`) per call, from a few random ones in turn."""
    rng = np.random.default_rng(seed)
    frames = [rng.integers(0, 255, CAMERA.image_size + (3,), np.uint8) for _ in range(7)]
    n = iter(range(10**9))
    return lambda: frames[next(n) % len(frames)]


def _ticks(policy, runs: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    goals = [rng.integers(0, 255, CAMERA.image_size + (3,), np.uint8) for _ in range(10)]
    camera = _camera()
    policy.reset()
    for _ in range(6):
        policy.observe(camera())
    # PolicyOutput holds NumPy arrays: each tick is complete when it returns.
    return {"explore_tick_ms": _median_ms(lambda: policy.explore(camera()), runs),
            "navigate_tick_10_goals_ms": _median_ms(lambda: policy.navigate(goals, camera()), runs)}


SCALING_POINTS = (1, 2, 4, 8, 16, 32)
STEP_POINTS = (1, 2, 5, 10)  # of the 10 noise levels NoMaD trains on


def _scaling(policy, model_dir: Path, runs: int) -> dict[str, dict[int, float]]:
    """Median tick ms by goal candidates (navigation with `policy`, whose context `_ticks` filled), by
    samples and by denoising steps (exploration, a policy of `model_dir` per point)."""
    from nomad_jax.runtime.policy import Policy

    rng = np.random.default_rng(0)
    goals = [rng.integers(0, 255, CAMERA.image_size + (3,), np.uint8) for _ in range(max(SCALING_POINTS))]
    camera = _camera()

    def explore_ms(policy):
        for _ in range(6):
            policy.observe(camera())
        return _median_ms(lambda: policy.explore(camera()), runs)

    return {"navigate_tick_ms_by_goals": {m: _median_ms(lambda m=m: policy.navigate(goals[:m], camera()), runs)
                                          for m in SCALING_POINTS},
            "explore_tick_ms_by_samples": {k: explore_ms(Policy.from_checkpoint(model_dir, num_samples=k))
                                           for k in SCALING_POINTS},
            "explore_tick_ms_by_steps": {n: explore_ms(Policy.from_checkpoint(model_dir, num_inference_steps=n))
                                         for n in STEP_POINTS}}


def _model_dir(args) -> Path:
    if args.checkpoint:
        return Path(args.checkpoint)
    from nomad_jax.artifacts import save_model
    from nomad_jax.config import get_model_config
    from nomad_jax.models.nomad import init_variables

    cfg = get_model_config(args.preset)
    return save_model(Path(tempfile.mkdtemp()) / args.preset, cfg, init_variables(cfg, 0))


def current_export(directory: Path) -> bool:
    """An ONNX export as the exporter writes it today: every graph file (the token and step graphs came
    later) and the sampler's K fixed (it came later too)."""
    import json

    from nomad_jax.runtime.interface import in_format

    path = directory / "export.json"
    meta = json.loads(path.read_text()) if path.is_file() else {}
    k = meta.get("inputs", {}).get("step", {}).get("x", ["K"])[0]  # the recorded shape: "8" or "K"
    return set(meta.get("graphs", {}).get("onnx", {})) == set(in_format("onnx")) and k.isdigit()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.bench inference", description=__doc__)
    ap.add_argument("--preset", default="nomad", help="random weights of this preset (without --checkpoint)")
    ap.add_argument("--checkpoint", help="a model directory, a workdir, or an export (measured on its own runtime)")
    ap.add_argument("--onnx", default="auto", help="an export directory, 'auto' (export once) or 'none'")
    ap.add_argument("--runs", type=positive_int, default=30)
    ap.add_argument("--steps", type=positive_int, default=None,
                    help="denoising steps of the ticks and of the auto export (default: the model's)")
    ap.add_argument("--scaling", action="store_true", help="also tick time against goals, samples and steps")
    args = ap.parse_args(argv)
    try:
        emit(measure(args))
    except (OSError, ValueError, ImportError) as e:
        raise SystemExit(f"error: {e}") from None


def measure(args) -> dict:
    from nomad_jax.artifacts import checkpoint_kind
    from nomad_jax.runtime.policy import Policy

    kind = checkpoint_kind(args.checkpoint) if args.checkpoint else None
    what = {"checkpoint": {"path": args.checkpoint, "kind": kind} if kind else {"preset": args.preset,
                                                                                  "weights": "random"}}
    if kind == "export":  # what the robot runs: the export on its own runtime, nothing else
        policy = Policy.from_checkpoint(args.checkpoint)
        return {"benchmark": "inference", **what, "samples": policy.k, "denoising_steps": policy.n_steps,
                "runs": args.runs, policy.graphs.backend: _ticks(policy, args.runs),
                "peak_rss_mb": round(peak_rss_mb(), 1), **machine()}
    model_dir = _model_dir(args)
    policy = Policy.from_checkpoint(model_dir, num_inference_steps=args.steps)
    result = {"benchmark": "inference", **what, "samples": policy.k, "denoising_steps": policy.n_steps,
              "runs": args.runs, policy.graphs.backend: _ticks(policy, args.runs)}
    if args.scaling:
        result[f"{policy.graphs.backend}_scaling"] = _scaling(policy, model_dir, args.runs)
    onnx_dir = None if args.onnx == "none" else Path(args.onnx)
    if args.onnx == "auto":
        name = Path(args.checkpoint).name if args.checkpoint else args.preset
        onnx_dir = Path("runs/bench") / (f"onnx-{name}" + (f"-{args.steps}steps" if args.steps else ""))
        if not current_export(onnx_dir):
            from nomad_jax.export import export_model

            # progress on stderr: stdout is the benchmark's one JSON object
            export_model(model_dir, onnx_dir, "onnx", num_inference_steps=args.steps, overwrite=True,
                         log=lambda m: print(m, file=sys.stderr))
    if onnx_dir is not None:
        onnx = Policy.from_checkpoint(onnx_dir)
        result[onnx.graphs.backend] = _ticks(onnx, args.runs)
        result["onnx_export"] = str(onnx_dir)
    return {**result, "peak_rss_mb": round(peak_rss_mb(), 1), **machine()}
