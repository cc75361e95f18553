"""python -m nomad_jax.bench data [--data NAME|PATH] [--batch-size 32] [--batches 50] [--threads N]
                                [--decode episode|sample]

Samples per second of the training input pipeline at the model's image size, after a warm-up, with the
peak host memory and the number of threads the pipeline used.
"""

from __future__ import annotations

import argparse
import os
import time

from nomad_jax.bench.common import emit, machine, peak_rss_mb


def main(argv=None) -> None:
    from nomad_jax.config import get_model_config
    from nomad_jax.data.pipeline import DECODE_MODES, DataConfig, iterate

    ap = argparse.ArgumentParser(prog="python -m nomad_jax.bench data", description=__doc__)
    ap.add_argument("--data", default="minisim", help="registry name or TFDS directory")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--batches", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--image-size", type=int, nargs=2, default=(96, 96), metavar=("H", "W"))
    ap.add_argument("--threads", type=int, default=-1, help="decode threads (-1: tf.data AUTOTUNE)")
    ap.add_argument("--decode", default=DataConfig.decode, choices=DECODE_MODES,
                    help="where frames are decoded (DataConfig.decode)")
    args = ap.parse_args(argv)

    cfg = DataConfig(datasets=(args.data,), num_parallel_calls=args.threads, decode=args.decode)
    it = iterate(cfg, get_model_config("nomad", image_size=tuple(args.image_size)), "train", args.batch_size, seed=0)
    for _ in range(args.warmup):
        next(it)
    t0 = time.perf_counter()
    for _ in range(args.batches):
        next(it)
    dt = time.perf_counter() - t0
    emit({"benchmark": "data", "data": args.data, "image_size": list(args.image_size),
          "batch_size": args.batch_size, "batches": args.batches, "decode": cfg.decode,
          "samples_per_s": round(args.batches * args.batch_size / dt, 1),
          "peak_rss_mb": round(peak_rss_mb(), 1),
          "decode_threads": args.threads if args.threads > 0 else f"autotune (<= {os.cpu_count()} cores)",
          "process_threads": len(os.listdir("/proc/self/task")) if os.path.isdir("/proc/self/task") else None,
          **machine()})
