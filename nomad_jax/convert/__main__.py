"""python -m nomad_jax.convert torch PATH.pth OUTDIR [--overwrite] [--parity FIXTURES]

Converts a reference `nomad.pth` into a nomad_jax model directory, without torch. Prints the parameter
count and, with --parity, the max error against golden outputs in `model_cases.npz` layout.
"""

from __future__ import annotations

import argparse
import json
import sys

from nomad_jax.cli import run


@run
@run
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
    from nomad_jax.convert import load_torch_checkpoint
    from nomad_jax.models import count_params
    from nomad_jax.staging import check_output

    # everything that can be refused is refused before OUTDIR is touched
    norm = Normalization(metric_waypoint_spacing=args.metric_waypoint_spacing)
    check_output(args.outdir, flag="OUTDIR", inputs=(args.checkpoint, args.parity), overwrite=args.overwrite)
    cases = _parity_cases(args.parity) if args.parity else None
    config, variables = load_torch_checkpoint(args.checkpoint)
    out = save_model(args.outdir, config, variables, overwrite=args.overwrite, source=str(args.checkpoint),
                     normalization=norm)
    report = {"output": str(out), "parameters": count_params(variables)}
    if cases is not None:
        from nomad_jax.parity import parity_report

        report["parity"] = parity_report(config, variables, cases)
    print(json.dumps(report, indent=2))
    return 0


def _parity_cases(path: str) -> dict:
    """The golden cases of --parity, read (and checked to be a model_cases.npz) before anything is written."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as f:
            cases = dict(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"--parity {path}: no such file") from None
    except Exception as e:
        raise ValueError(f"--parity {path}: not a readable .npz of golden outputs ({type(e).__name__})") from e
    from nomad_jax.parity import CASE_KEYS

    missing = [k for k in CASE_KEYS if k not in cases]
    if missing:
        raise ValueError(f"--parity {path}: not a model_cases.npz (it lacks {missing[:4]})")
    return cases


if __name__ == "__main__":
    sys.exit(main())
