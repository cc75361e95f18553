"""python -m nomad_jax.bench train [--preset nomad] [--batch-size 32 [64 ...]] [--steps 10] [--compute-dtype auto]

Training throughput of the compiled train step (samples/s after compilation) on synthetic batches, the
compile time, the peak host memory, and the FLOP rate XLA's cost analysis of the step implies; on a GPU
whose peak is known (PEAK_TFLOPS, dense tensor-core figures: bf16, and TF32 for float32 matmuls at JAX's
default precision) or given with --peak-tflops, its fraction of peak. Data loading is benchmarked
separately (`bench data`).
"""

from __future__ import annotations

import argparse
import time

from nomad_jax.bench.common import emit, machine, peak_rss_mb
from nomad_jax.training.config import COMPUTE_DTYPES

# Vendor datasheet peaks, dense (TFLOP/s): {device kind substring: {compute dtype: peak}}.
PEAK_TFLOPS = {"H100": {"bfloat16": 989.0, "float32": 494.7}, "H200": {"bfloat16": 989.0, "float32": 494.7},
               "A100": {"bfloat16": 312.0, "float32": 156.0}}


def _measure(args, batch_size: int) -> dict:
    """One batch size: compile, one warm-up step, then `args.steps` timed steps."""
    import jax
    import jax.numpy as jnp

    from nomad_jax.config import get_model_config
    from nomad_jax.training.batches import synthetic_batch
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.mesh import batch_sharding, make_mesh
    from nomad_jax.training.state import create_state
    from nomad_jax.training.step import compile_train_step, compute_dtype

    cfg = get_train_config("nomad", model=get_model_config(args.preset), batch_size=batch_size,
                           compute_dtype=args.compute_dtype)
    mesh = make_mesh()
    state, shardings = create_state(cfg, mesh)
    lr = jnp.float32(cfg.lr)
    batch = jax.device_put(synthetic_batch(cfg, batch_size), batch_sharding(mesh))
    t = time.perf_counter()
    compiled = compile_train_step(cfg, mesh, shardings, state, batch)
    compile_s = time.perf_counter() - t
    flops, temp = compiled.flops(), compiled.temp_bytes()
    state, m = compiled(state, batch, lr)
    jax.block_until_ready(m)
    t = time.perf_counter()
    for _ in range(args.steps):
        state, m = compiled(state, batch, lr)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t
    kind, dtype = jax.devices()[0].device_kind, compute_dtype(cfg)
    peak = args.peak_tflops or next((p[dtype] for k, p in PEAK_TFLOPS.items() if k in kind), None)
    tflops = flops / (dt / args.steps) / 1e12 if flops else None
    return {"batch_size": batch_size, "compute_dtype": dtype, "samples_per_s": round(args.steps * batch_size / dt, 2),
            "step_s": round(dt / args.steps, 4), "compile_s": round(compile_s, 1),
            "xla_temp_mb": round(temp / 2**20, 1) if temp is not None else None,
            "xla_gflop_per_step": round(flops / 1e9, 1) if flops else None,
            "achieved_tflops": round(tflops, 3) if tflops else None, "peak_tflops": peak,
            "fraction_of_peak": round(tflops / peak, 4) if tflops and peak else None, "device_kind": kind}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.bench train", description=__doc__)
    ap.add_argument("--preset", default="nomad", help="model preset")
    ap.add_argument("--batch-size", type=int, nargs="+", default=[32],
                    help="one or more global batch sizes; more than one adds the growth with batch size")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--compute-dtype", default="auto", choices=COMPUTE_DTYPES,
                    help="activations' dtype (TrainConfig.compute_dtype; auto: bfloat16 on GPU/TPU)")
    ap.add_argument("--peak-tflops", type=float, help="the device's peak for the fraction-of-peak figure")
    args = ap.parse_args(argv)

    import jax

    runs = [_measure(args, b) for b in args.batch_size]
    out = {"benchmark": "train", "preset": args.preset, "steps": args.steps, **runs[0]}
    if len(runs) > 1:  # XLA's temp memory per size; the process's peak RSS is that of the largest
        out["by_batch_size"] = runs
    emit({**out, "peak_rss_mb": round(peak_rss_mb(), 1), "devices": jax.device_count(),
          "backend": jax.default_backend(), **machine()})
