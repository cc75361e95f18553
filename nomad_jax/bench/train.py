"""python -m nomad_jax.bench train [--preset nomad] [--batch-size 32] [--steps 10] [--compute-dtype auto]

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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.bench train", description=__doc__)
    ap.add_argument("--preset", default="nomad", help="model preset")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--compute-dtype", default="auto", choices=COMPUTE_DTYPES,
                    help="activations' dtype (TrainConfig.compute_dtype; auto: bfloat16 on GPU/TPU)")
    ap.add_argument("--peak-tflops", type=float, help="the device's peak for the fraction-of-peak figure")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from nomad_jax.config import get_model_config
    from nomad_jax.training.batches import synthetic_batch
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.mesh import batch_sharding, make_mesh
    from nomad_jax.training.state import create_state
    from nomad_jax.training.step import compile_train_step, compute_dtype

    cfg = get_train_config("nomad", model=get_model_config(args.preset), batch_size=args.batch_size,
                           compute_dtype=args.compute_dtype)
    mesh = make_mesh()
    state, shardings = create_state(cfg, mesh)
    b, lr = args.batch_size, jnp.float32(cfg.lr)
    batch = jax.device_put(synthetic_batch(cfg, b), batch_sharding(mesh))
    t = time.perf_counter()
    compiled = compile_train_step(cfg, mesh, shardings, state, batch)
    compile_s = time.perf_counter() - t
    cost = compiled.cost_analysis()
    flops = (cost[0] if isinstance(cost, (list, tuple)) else cost or {}).get("flops")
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
    emit({"benchmark": "train", "preset": args.preset, "batch_size": b, "steps": args.steps,
          "compute_dtype": dtype,
          "samples_per_s": round(args.steps * b / dt, 2), "step_s": round(dt / args.steps, 4),
          "compile_s": round(compile_s, 1), "peak_rss_mb": round(peak_rss_mb(), 1),
          "xla_gflop_per_step": round(flops / 1e9, 1) if flops else None,
          "achieved_tflops": round(tflops, 3) if tflops else None, "peak_tflops": peak,
          "fraction_of_peak": round(tflops / peak, 4) if tflops and peak else None, "device_kind": kind,
          "devices": jax.device_count(), "backend": jax.default_backend(), **machine()})
