"""python -m nomad_jax.data.convert gnm INPUT_DIR OUTPUT_DIR --dataset-name NAME
       [--metric-waypoint-spacing M] [--split-seed S] [--train-fraction F] [--overwrite]

Converts a GNM-layout dataset into an RLDS/TFDS directory (`tfds.builder_from_directory` loads it), with
a seeded train/test split recorded in `nomad_conversion.json`. Unreadable trajectories are skipped and
reported by name; the output appears only once complete.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from nomad_jax.artifacts import check_output
from nomad_jax.data.gnm import TrajectoryError, list_trajectories, read_trajectory, split_trajectories
from nomad_jax.data.registry import load_registry
from nomad_jax.data.rlds import make_episode, write_rlds

# A trajectory shorter than this yields no training sample at the reference settings (context 3,
# 8 waypoints, end_slack 0); it is kept, since its frames still serve as goals.
MIN_FRAMES_FOR_A_SAMPLE = 3 + 8 + 1


def convert_gnm(input_dir: str | Path, output_dir: str | Path, *, dataset_name: str,
                metric_waypoint_spacing: float | None = None, split_seed: int = 0, train_fraction: float = 0.8,
                overwrite: bool = False, progress: bool = True) -> dict:
    """Converts and returns the conversion report (also written as nomad_conversion.json)."""
    from tqdm import tqdm

    reg = load_registry()
    if metric_waypoint_spacing is None:
        if dataset_name not in reg:
            raise ValueError(f"dataset {dataset_name!r} is not in the registry; pass --metric-waypoint-spacing")
        metric_waypoint_spacing = reg[dataset_name]["metric_waypoint_spacing"]
    if not (isinstance(metric_waypoint_spacing, (int, float)) and math.isfinite(metric_waypoint_spacing)
            and metric_waypoint_spacing > 0):
        raise ValueError(f"--metric-waypoint-spacing must be a finite number of metres > 0, got {metric_waypoint_spacing}")
    if not 0 < train_fraction <= 1:  # also refuses NaN
        raise ValueError(f"--train-fraction must be in (0, 1], got {train_fraction}")
    if split_seed < 0:
        raise ValueError(f"--split-seed must be >= 0, got {split_seed}")
    input_dir = Path(input_dir)
    check_output(output_dir, flag="OUT", inputs=(input_dir,), overwrite=overwrite)  # before reading anything
    names = list_trajectories(input_dir)
    if not names:
        raise ValueError(f"no trajectories (sub-directories with traj_data.pkl) in {input_dir}")
    ids = {n: i for i, n in enumerate(names)}
    splits = split_trajectories(names, split_seed, train_fraction)
    report = {"dataset_name": dataset_name, "metric_waypoint_spacing": metric_waypoint_spacing,
              "end_slack": reg.get(dataset_name, {}).get("end_slack", 0), "split_seed": split_seed,
              "train_fraction": train_fraction, "source": str(input_dir.absolute()),
              "splits": {s: [] for s in splits}, "num_steps": {s: 0 for s in splits}, "skipped": {},
              "warnings": {}}
    # Pass 1 checks every trajectory (a split can only be written once its contents are known);
    # pass 2 streams the good ones into the dataset without holding more than one trajectory.
    for name in tqdm(names, desc=f"checking {dataset_name}", unit="traj", disable=not progress):
        try:
            n = len(read_trajectory(input_dir / name)["jpegs"])
        except TrajectoryError as e:
            report["skipped"][name] = str(e)
            continue
        if n < MIN_FRAMES_FOR_A_SAMPLE:
            report["warnings"][name] = f"{n} frames: too short for a training sample (kept as goals)"
    for name, why in report["skipped"].items():
        print(f"skipping {name}: {why}", file=sys.stderr)
    for split, members in splits.items():
        report["splits"][split] = [n for n in members if n not in report["skipped"]]
    empty = [s for s, members in report["splits"].items() if not members]
    for s in empty:
        report["warnings"][f"split:{s}"] = "no usable trajectory: split not written"
    bar = tqdm(total=len(names) - len(report["skipped"]), desc=f"writing {dataset_name}", unit="traj",
               disable=not progress)

    def episodes(split):
        for name in report["splits"][split]:
            traj = read_trajectory(input_dir / name, verify_frames=False)
            report["num_steps"][split] += len(traj["jpegs"])
            bar.update(1)
            yield make_episode(traj["jpegs"], traj["position"], traj["yaw"], trajectory=name,
                               dataset_name=dataset_name, metric_waypoint_spacing=metric_waypoint_spacing,
                               episode_id=ids[name])

    if len(empty) == len(splits):
        raise ValueError(f"no usable trajectory in {input_dir}: {report['skipped']}")
    try:
        write_rlds(output_dir, dataset_name, {s: episodes(s) for s in splits if s not in empty},
                   conversion_meta=report, overwrite=overwrite, inputs=(input_dir,),
                   description=f"{dataset_name} converted from the GNM layout by nomad_jax")
    finally:
        bar.close()
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.data.convert", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="fmt", required=True)
    g = sub.add_parser("gnm", help="GNM processed layout")
    g.add_argument("input_dir")
    g.add_argument("output_dir")
    g.add_argument("--dataset-name", required=True)
    g.add_argument("--metric-waypoint-spacing", type=float, help="metres per frame (default: registry)")
    g.add_argument("--split-seed", type=int, default=0)
    g.add_argument("--train-fraction", type=float, default=0.8)
    g.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    try:
        rep = convert_gnm(args.input_dir, args.output_dir, dataset_name=args.dataset_name,
                          metric_waypoint_spacing=args.metric_waypoint_spacing, split_seed=args.split_seed,
                          train_fraction=args.train_fraction, overwrite=args.overwrite)
    except (FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: rep[k] for k in ("dataset_name", "num_steps", "skipped", "warnings")}
                     | {"episodes": {s: len(v) for s, v in rep["splits"].items()}, "output": str(args.output_dir)},
                     indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
