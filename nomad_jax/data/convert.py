"""python -m nomad_jax.data.convert gnm INPUT_DIR OUTPUT_DIR --dataset-name NAME
       [--metric-waypoint-spacing M] [--split-seed S] [--train-fraction F] [--overwrite]
python -m nomad_jax.data.convert rosbag BAG [BAG ...] OUTPUT_DIR --dataset-name NAME
       (--robot NAME | --image-topic T --odom-topic T [--angle-offset RAD]) [--rate HZ] [...]

Converts a GNM-layout dataset, or ROS 1 / ROS 2 bags (data/rosbag.py says what is kept), into an
RLDS/TFDS directory (`tfds.builder_from_directory` loads it), with a seeded train/test split recorded in
`nomad_conversion.json`. Unreadable trajectories or bags are skipped and reported by name; the output
appears only once complete.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from nomad_jax import cli
from nomad_jax.config import ModelConfig
from nomad_jax.data.gnm import TrajectoryError, list_trajectories, read_trajectory, split_trajectories
from nomad_jax.data.registry import load_registry
from nomad_jax.data.rlds import make_episode, write_rlds
from nomad_jax.paths import not_regular
from nomad_jax.staging import check_output

# A trajectory shorter than this yields no training sample at the reference model's context and horizon
# (end_slack 0); it is kept, since its frames still serve as goals.
MIN_FRAMES_FOR_A_SAMPLE = ModelConfig.context_size + ModelConfig.len_traj_pred + 1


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


def convert_bags(bags: list[str | Path], output_dir: str | Path, *, dataset_name: str, topics,
                 sampling=None, split_seed: int = 0, train_fraction: float = 0.8, overwrite: bool = False,
                 progress: bool = True) -> dict:
    """ROS bags -> RLDS (`rosbag.Topics` says where the camera and odometry are). Pass 1 plans every bag
    (odometry and image times only), pass 2 decodes the chosen frames while writing. A bag that fails is
    reported by name and skipped; the spacing is measured from the kept trajectories."""
    from tqdm import tqdm

    from nomad_jax.data.rosbag import BagError, Sampling, plan_bag, segment_frames

    sampling = sampling or Sampling()
    if not 0 < train_fraction <= 1:
        raise ValueError(f"--train-fraction must be in (0, 1], got {train_fraction}")
    bags = [Path(b) for b in bags]
    if not bags:
        raise ValueError("no bags given")
    for b in bags:  # a ROS 1 file or a ROS 2 bag directory; a FIFO or a device would hang the reader
        kind = not_regular(b)
        if kind not in (None, "a directory"):
            raise ValueError(f"bag {b}: {kind}, not a bag file or directory")
    check_output(output_dir, flag="OUT", inputs=tuple(bags), overwrite=overwrite)
    report = {"dataset_name": dataset_name, "end_slack": 0, "split_seed": split_seed, "train_fraction": train_fraction,
              "topics": dataclasses.asdict(topics), "sampling": dataclasses.asdict(sampling),
              "sources": [str(b.absolute()) for b in bags], "splits": {}, "num_steps": {}, "skipped": {},
              "warnings": {}, "metric_waypoint_spacing": None}
    plans = {}
    for bag in tqdm(bags, desc=f"reading {dataset_name} bags", unit="bag", disable=not progress):
        try:
            plans[bag] = plan_bag(bag, topics, sampling)
        except BagError as e:
            report["skipped"][str(bag)] = str(e)
            print(f"skipping {e}", file=sys.stderr)
            continue
        if not plans[bag]:
            report["warnings"][str(bag)] = "no stretch of forward driving: nothing kept"
    unique_stems = len({b.stem for b in bags}) == len(bags)  # else prefix the parent directory
    names = {f"{b.stem if unique_stems else b.parent.name + '_' + b.stem}_{i}": (b, seg)
             for b, segs in plans.items() for i, seg in enumerate(segs)}
    if not names:
        raise ValueError(f"nothing to convert: {report['skipped'] or report['warnings']}")
    steps = [np.linalg.norm(np.diff(seg.position, axis=0), axis=1) for _, seg in names.values()]
    spacing = float(np.mean(np.concatenate(steps)))
    if not spacing > 0:
        raise ValueError(f"the robot did not move in {', '.join(str(b) for b in plans)}: no spacing to measure")
    report["metric_waypoint_spacing"] = spacing
    report.update(frame_spacing(names, report["warnings"]))
    splits = split_trajectories(sorted(names), split_seed, train_fraction)
    if len(names) == 1 and train_fraction < 1:  # one drive: its end becomes the test split
        (name, (bag, seg)), = names.items()
        k = int(round(train_fraction * len(seg.stamps)))
        if len(seg.stamps) - k >= MIN_FRAMES_FOR_A_SAMPLE and k >= MIN_FRAMES_FOR_A_SAMPLE:
            names = {name: (bag, seg.part(0, k)), f"{name}_end": (bag, seg.part(k, len(seg.stamps)))}
            splits = {"train": [name], "test": [f"{name}_end"]}
            report["warnings"]["split"] = (f"one trajectory ({len(seg.stamps)} frames): split by time, its first "
                                           f"{k} frames the train split, the last {len(seg.stamps) - k} the test split")
    for s in ("train", "test"):
        if not splits.get(s):
            report["warnings"][f"split:{s}"] = (f"no trajectory in the {s} split (--train-fraction {train_fraction}, "
                                                f"{len(names)} trajectories): training needs both")
    splits = {s: m for s, m in splits.items() if m}
    report["splits"], ids = splits, {n: i for i, n in enumerate(sorted(names))}
    bar = tqdm(total=len(names), desc=f"writing {dataset_name}", unit="traj", disable=not progress)

    def episodes(split):
        members = set(splits[split])
        report["num_steps"][split] = 0
        for bag, segs in plans.items():
            chosen = [(n, seg) for n, (b, seg) in names.items() if b == bag and n in members]
            if not chosen:
                continue
            bad: dict[int, str] = {}
            written = set()
            try:
                for k, seg, frames in segment_frames(bag, [seg for _, seg in chosen], topics, bad):
                    name = chosen[k][0]
                    report["num_steps"][split] += len(frames)
                    bar.update(1)
                    written.add(k)
                    yield make_episode(frames, seg.position, seg.yaw, trajectory=name, dataset_name=dataset_name,
                                       metric_waypoint_spacing=spacing, episode_id=ids[name])
            except BagError as e:  # the bag cannot be read again: what it gave so far is kept
                bad.update({k: str(e) for k in range(len(chosen)) if k not in written and k not in bad})
            for k, why in bad.items():  # left out: no longer listed in the split the meta records
                report["skipped"][chosen[k][0]] = why
                report["splits"][split].remove(chosen[k][0])
                print(f"skipping {chosen[k][0]}: {why}", file=sys.stderr)

    try:
        write_rlds(output_dir, dataset_name, {s: episodes(s) for s in splits}, conversion_meta=report,
                   overwrite=overwrite, inputs=tuple(bags), description=f"{dataset_name} converted from ROS bags by nomad_jax")
    except Exception:
        empty = [s for s in splits if report["num_steps"].get(s) == 0]
        if empty:  # every trajectory of a split had a frame that could not be read: nothing was published
            raise ValueError(f"no readable trajectory left in the {' and '.join(empty)} split; nothing was written "
                             f"to {output_dir} (skipped: {report['skipped']})") from None
        raise
    finally:
        bar.close()
    return report


def frame_spacing(names: dict, warnings: dict) -> dict:
    """The kept frames' spacing in time over every trajectory (mean, spread) and the rates; a warning where
    it is uneven by more than 10 % (a rate that does not divide the camera's)."""
    gaps = np.concatenate([np.diff(seg.stamps) / 1e9 for _, seg in names.values()])
    cams = sorted({round(seg.camera_hz, 2) for _, seg in names.values()})
    rates = sorted({round(seg.rate_hz, 3) for _, seg in names.values()})
    out = {"frame_period_s": float(np.mean(gaps)), "frame_period_spread_s": [float(gaps.min()), float(gaps.max())],
           "camera_hz": cams, "rate_hz": rates}
    if gaps.max() > 1.1 * gaps.mean() or gaps.min() < 0.9 * gaps.mean():
        from nomad_jax.data.rosbag import auto_rate

        warnings["frame_spacing"] = (f"kept frames are {gaps.min():.3f} ... {gaps.max():.3f} s apart (mean "
                                     f"{gaps.mean():.3f} s) at {rates} Hz from a {cams} Hz camera; a rate that "
                                     f"divides the camera's spaces them evenly (the default: "
                                     f"{', '.join(f'{auto_rate(c):.3f}' for c in cams)} Hz)")
    return out


@cli.run
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.data.convert", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="fmt", required=True)
    g = sub.add_parser("gnm", help="GNM processed layout")
    g.add_argument("input_dir")
    g.add_argument("output_dir")
    g.add_argument("--dataset-name", required=True, type=cli.dataset_name)
    g.add_argument("--metric-waypoint-spacing", type=float, help="metres per frame (default: registry)")
    g.add_argument("--split-seed", type=int, default=0)
    g.add_argument("--train-fraction", type=float, default=0.8)
    g.add_argument("--overwrite", action="store_true")
    r = sub.add_parser("rosbag", help="ROS 1 .bag files or ROS 2 bag directories (sqlite3 or MCAP)")
    r.add_argument("bags", nargs="+", metavar="BAG")
    r.add_argument("output_dir", metavar="OUT")
    r.add_argument("--dataset-name", required=True, type=cli.dataset_name)
    r.add_argument("--robot", help="a row of the robot table (the packaged robots.json, or $NOMAD_ROBOTS: topics, angle offset, image "
                   "processing)")
    r.add_argument("--image-topic", action="append", help="instead of --robot (repeat for alternatives)")
    r.add_argument("--odom-topic", action="append", help="instead of --robot (repeat for alternatives)")
    r.add_argument("--angle-offset", type=float, default=0.0, help="radians added to the odometry yaw")
    r.add_argument("--rate", type=float, help="frames per second kept (default: the camera's rate divided by the "
                   "whole number nearest to 4 Hz, so the kept frames are evenly spaced)")
    r.add_argument("--max-gap", type=float, default=1.0, help="s between frames that cuts a trajectory")
    r.add_argument("--split-seed", type=int, default=0)
    r.add_argument("--train-fraction", type=float, default=0.8)
    r.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    if args.fmt == "gnm":
        rep = convert_gnm(args.input_dir, args.output_dir, dataset_name=args.dataset_name,
                          metric_waypoint_spacing=args.metric_waypoint_spacing, split_seed=args.split_seed,
                          train_fraction=args.train_fraction, overwrite=args.overwrite)
    else:
        rep = convert_bags(args.bags, args.output_dir, dataset_name=args.dataset_name, topics=_bag_topics(args),
                           sampling=_sampling(args), split_seed=args.split_seed,
                           train_fraction=args.train_fraction, overwrite=args.overwrite)
    print(json.dumps({k: rep[k] for k in ("dataset_name", "num_steps", "skipped", "warnings")}
                     | {"episodes": {s: len(v) for s, v in rep["splits"].items()}, "output": str(args.output_dir)},
                     indent=2))
    return 0


def _bag_topics(args):
    from nomad_jax.data.rosbag import Topics, robot_topics

    if args.robot and (args.image_topic or args.odom_topic):
        raise ValueError("give --robot or --image-topic/--odom-topic, not both")
    if args.robot:
        return robot_topics(args.robot)
    if not (args.image_topic and args.odom_topic):
        raise ValueError("--robot NAME, or both --image-topic and --odom-topic, are needed")
    return Topics(tuple(args.image_topic), tuple(args.odom_topic), args.angle_offset)


def _sampling(args):
    from nomad_jax.data.rosbag import Sampling

    return Sampling(rate_hz=args.rate, max_gap_s=args.max_gap)


if __name__ == "__main__":
    sys.exit(main())
