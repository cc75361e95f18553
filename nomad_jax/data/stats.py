"""python -m nomad_jax.data.stats DATASET... [--split train] [--waypoint-spacing 1] [--percentiles 0.5 99.5]

Action statistics of a dataset, computed from its poses: the per-step deltas of every training sample's
action label (the model's `len_traj_pred` next waypoints in the robot frame, in dataset units: metres /
(the dataset's metric_waypoint_spacing x waypoint_spacing), exactly as the data pipeline labels them),
per axis (x forward, y left): min, max, mean, std and the chosen percentiles, and `action_stats`, the
min-max range a model normalises them with (`ModelConfig.action_stats`): the outer percentiles widened by
`MARGIN` of their span on each side and rounded outward to `ROUND`, so the sampler's [-1, 1] clip cuts
off only the rare extreme step.

The statistics are cached beside the dataset (`DATASET/nomad_action_stats.json`, keyed by a fingerprint of
its dataset_info.json and the settings), so a second call reads them back. Prints one JSON object,
{dataset name: statistics}. A training run takes them with `action_stats_from=DATASET` (docs/data.md).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys

import numpy as np

from nomad_jax.actions import positions_to_deltas
from nomad_jax.cli import positive_int, run
from nomad_jax.config import PRESETS, ActionStats, ModelConfig, get_model_config
from nomad_jax.data.labels import LabelSpec, future_positions, sample_times
from nomad_jax.data.pipeline import DataConfig, trajectories
from nomad_jax.data.registry import DatasetSpec, resolve
from nomad_jax.paths import as_path
from nomad_jax.staging import umask

CACHE_FILE = "nomad_action_stats.json"
PERCENTILES = (0.5, 99.5)
MARGIN = 0.1  # of the outer percentiles' span, added on each side
ROUND = 0.05  # dataset units: the range is rounded outward to a multiple of this


def fingerprint(spec: DatasetSpec, settings: dict) -> str:
    """A digest of the dataset's dataset_info.json (its splits, shard lengths and sizes) and the settings."""
    info = (as_path(spec.path) / "dataset_info.json").read_bytes()
    key = json.dumps({"settings": settings, "spacing": spec.metric_waypoint_spacing}, sort_keys=True).encode()
    return hashlib.sha256(info + key).hexdigest()[:16]


def trajectory_poses(spec: DatasetSpec, split: str):
    """(position (N, 2) m, yaw (N,) rad) of every episode of `split`, in order (no image is decoded)."""
    ds = trajectories(spec, split).dataset.map(lambda ep: (ep["position"], ep["yaw"]))
    yield from ds.as_numpy_iterator()


def action_deltas(poses, labels: LabelSpec) -> np.ndarray:
    """(S * len_traj_pred, 2) per-step deltas of the action labels of every sample time of every trajectory."""
    out = [positions_to_deltas(future_positions(position, yaw, int(t), labels))
           for position, yaw in poses for t in sample_times(len(position), labels)]
    return np.concatenate(out) if out else np.zeros((0, 2))


def summarize(deltas: np.ndarray, percentiles=PERCENTILES) -> dict:
    """Per-axis statistics of (M, 2) deltas and the `action_stats` range derived from them."""
    if len(deltas) == 0:
        raise ValueError("no training sample: every trajectory is shorter than context + horizon")
    pct = {f"p{p:g}": np.percentile(deltas, p, axis=0).tolist() for p in percentiles}
    lo, hi = np.percentile(deltas, min(percentiles), axis=0), np.percentile(deltas, max(percentiles), axis=0)
    pad = MARGIN * (hi - lo)
    stats = ActionStats(min=tuple(math.floor(round(x / ROUND, 6)) * ROUND for x in lo - pad),
                        max=tuple(math.ceil(round(x / ROUND, 6)) * ROUND for x in hi + pad))
    return {"samples": len(deltas), "min": deltas.min(0).tolist(), "max": deltas.max(0).tolist(),
            "mean": deltas.mean(0).tolist(), "std": deltas.std(0).tolist(), **pct,
            "action_stats": {"min": [round(x, 4) for x in stats.min], "max": [round(x, 4) for x in stats.max]}}


def dataset_statistics(name_or_path: str, model: ModelConfig, data: DataConfig, *, split: str = "train",
                       percentiles=PERCENTILES, cache: bool = True, poses=None) -> dict:
    """The statistics of one dataset (a registry name or a TFDS directory) for the samples `data` draws
    for `model` (its context and horizon set which times are samples and how far their labels reach),
    from the cache when its fingerprint matches. `poses`: the trajectories, where the caller has them
    already (tests)."""
    spec = resolve(name_or_path)
    labels = LabelSpec.of(data, model, spec)
    settings = {"split": split, "waypoint_spacing": labels.waypoint_spacing, "percentiles": list(percentiles),
                "context_size": labels.context_size, "len_traj_pred": labels.len_traj_pred,
                "end_slack": labels.end_slack, "margin": MARGIN, "round": ROUND}
    key = fingerprint(spec, settings)
    path = as_path(spec.path) / CACHE_FILE
    cached = read_cache(path) if cache else {}
    if key in cached:
        return cached[key]
    deltas = action_deltas(trajectory_poses(spec, split) if poses is None else poses, labels)
    out = {"dataset": spec.name, "fingerprint": key, **settings, "unit_m": labels.unit_m,
           **summarize(deltas, percentiles)}
    if cache:
        try:
            write_cache(path, key, out)
        except OSError as e:  # a read-only dataset: the statistics are still printed
            print(f"warning: could not cache the statistics in {path}: {e}", file=sys.stderr)
    return out


def read_cache(path) -> dict:
    """The statistics cached in `path` by fingerprint; a damaged cache (cut short, not an object) is
    ignored with a warning, and rebuilt by the next write."""
    if not path.is_file():
        return {}
    try:
        cached = json.loads(path.read_text())
        assert isinstance(cached, dict)
    except (ValueError, AssertionError, UnicodeDecodeError):
        print(f"warning: {path} is damaged (not the JSON object this writes): ignored, and written again",
              file=sys.stderr)
        return {}
    return cached


def write_cache(path, key: str, entry: dict) -> None:
    """Adds `entry` under `key` to the cache in `path`, atomically: the file is written beside it and
    renamed over it, so a reader never sees it half-written, and a writer racing another keeps both
    entries it can see (the last rename wins; a lost entry is computed again)."""
    import os
    import tempfile

    merged = {**read_cache(path), key: entry}
    if "://" in str(path):
        path.write_text(json.dumps(merged, indent=2))
        return
    fd, tmp = tempfile.mkstemp(prefix=f".{CACHE_FILE}.", dir=str(path.parent))
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(merged, f, indent=2)
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def action_stats_of(name_or_path: str, model: ModelConfig, data: DataConfig) -> ActionStats:
    """The `action_stats` range of a dataset's training split for `model` (computed once, then cached)."""
    r = dataset_statistics(name_or_path, model, data)["action_stats"]
    return ActionStats(min=tuple(r["min"]), max=tuple(r["max"]))


@run
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.data.stats", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("datasets", nargs="+", metavar="DATASET", help="registry names or TFDS directories")
    ap.add_argument("--split", default="train")
    ap.add_argument("--waypoint-spacing", type=positive_int, default=DataConfig.waypoint_spacing,
                    help="the training's data.waypoint_spacing")
    ap.add_argument("--model", default="nomad", help="the model preset whose samples are counted (its context_size "
                    "and len_traj_pred): " + ", ".join(PRESETS))
    ap.add_argument("--percentiles", type=float, nargs="+", default=list(PERCENTILES), metavar="P")
    ap.add_argument("--no-cache", action="store_true", help="compute again and leave the cache as it is")
    args = ap.parse_args(argv)
    if not all(0 <= p <= 100 for p in args.percentiles):
        ap.error(f"--percentiles {args.percentiles}: each must be within 0 ... 100")
    out = {}
    for name in args.datasets:
        out[name] = dataset_statistics(name, get_model_config(args.model),
                                       DataConfig(waypoint_spacing=args.waypoint_spacing), split=args.split,
                                       percentiles=tuple(args.percentiles), cache=not args.no_cache)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
