"""python -m nomad_jax.export CHECKPOINT --format onnx|stablehlo --out DIR

Writes the encoder + distance head and the full K-sample denoising chain (noise as an input) with
export.json (config, normalisation statistics, check results) beside them, checks the written graphs
against JAX on seeded inputs and prints the max error of every output. CHECKPOINT is a model directory
(e.g. `python -m nomad_jax.convert nomad.pth`), or a training workdir (EMA weights).
"""

from __future__ import annotations

import argparse
import json
import sys

from nomad_jax.cli import positive_float, positive_int
from nomad_jax.runtime.controller import NUM_SAMPLES


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--format", choices=("onnx", "stablehlo"), default="onnx")
    ap.add_argument("--out", required=True)
    ap.add_argument("--num-samples", type=positive_int, default=NUM_SAMPLES,
                    help="K, the samples a tick draws: fixed in an ONNX sampler, dynamic in StableHLO "
                         "(default: the runtime's, %(default)s)")
    ap.add_argument("--num-inference-steps", type=positive_int, default=None,
                    help="denoising steps built into the sampler (default: all training steps)")
    ap.add_argument("--tolerance", type=positive_float, default=1e-4)
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)

    from nomad_jax.export import export_model

    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    try:
        meta = export_model(args.checkpoint, args.out, args.format, num_samples=args.num_samples,
                            num_inference_steps=args.num_inference_steps, overwrite=args.overwrite,
                            tolerance=args.tolerance, log=log)
    except (FileExistsError, FileNotFoundError, ValueError, RuntimeError, ImportError) as e:
        print(f"export failed: {e}", file=sys.stderr)
        return 1
    errs = meta["check"]["max_abs_error"]
    for k, v in errs.items():
        log(f"max abs error vs JAX  {k:20s} {v:.2e}")
    print(json.dumps({"out": args.out, "format": args.format, "max_abs_error": max(errs.values()),
                      "per_output": errs, "export_s": meta["export_s"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
