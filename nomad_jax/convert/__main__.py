"""python -m nomad_jax.convert torch PATH.pth OUTDIR [--overwrite] [--parity FIXTURES]

Converts a reference `nomad.pth` into a nomad_jax model directory, without torch. Prints the parameter
count and, with --parity, the max error against golden outputs in `model_cases.npz` layout.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.convert", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("torch", help="convert a PyTorch state_dict (.pth)")
    t.add_argument("checkpoint")
    t.add_argument("outdir")
    t.add_argument("--overwrite", action="store_true", help="replace a non-empty OUTDIR")
    t.add_argument("--metric-waypoint-spacing", type=float, default=0.05,
                   help="metres per output unit (reference deployment: MAX_V / RATE = 0.05)")
    t.add_argument("--parity", metavar="NPZ", help="compare against golden outputs (model_cases.npz layout)")
    args = ap.parse_args(argv)

    from nomad_jax.artifacts import save_model
    from nomad_jax.config import Normalization
    from nomad_jax.convert import CheckpointFormatError, CheckpointMismatchError, load_torch_checkpoint
    from nomad_jax.models import count_params

    try:
        config, variables = load_torch_checkpoint(args.checkpoint)
    except (FileNotFoundError, CheckpointFormatError, CheckpointMismatchError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        out = save_model(args.outdir, config, variables, overwrite=args.overwrite, source=str(args.checkpoint),
                         normalization=Normalization(metric_waypoint_spacing=args.metric_waypoint_spacing))
    except FileExistsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    report = {"output": str(out), "parameters": count_params(variables)}
    if args.parity:
        from nomad_jax.parity import parity_report

        report["parity"] = parity_report(config, variables, args.parity)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
