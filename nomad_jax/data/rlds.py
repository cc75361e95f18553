"""The RLDS episode schema our converters write, and an atomic writer.

Each episode: `steps` with `observation/{image (JPEG, original size), position (2,) m, yaw (1,) rad}`,
`is_first`, `is_last`; `episode_metadata` with `trajectory`, `dataset_name`, `metric_waypoint_spacing`,
`episode_id`. The same observation keys as Open X-Embodiment's `berkeley_gnm_*`, so one reader serves both.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from nomad_jax import staging
from nomad_jax.data.registry import CONVERSION_FILE
from nomad_jax.data.tf_setup import import_tf
from nomad_jax.paths import is_remote, upload_tree
from nomad_jax.staging import check_output

VERSION = "1.0.0"


def episode_features():
    _, tfds = import_tf()
    enc = tfds.features.Encoding.BYTES
    return tfds.features.FeaturesDict({
        "steps": tfds.features.Dataset({
            "observation": tfds.features.FeaturesDict({
                "image": tfds.features.Image(shape=(None, None, 3), encoding_format="jpeg"),
                # BYTES encoding keeps float64 exact (a tf.train float_list is float32).
                "position": tfds.features.Tensor(shape=(2,), dtype=np.float64, encoding=enc),
                "yaw": tfds.features.Tensor(shape=(1,), dtype=np.float64, encoding=enc),
            }),
            "is_first": np.bool_,
            "is_last": np.bool_,
        }),
        "episode_metadata": tfds.features.FeaturesDict({
            "trajectory": tfds.features.Text(),
            "dataset_name": tfds.features.Text(),
            "metric_waypoint_spacing": np.float32,
            "episode_id": np.int64,
        }),
    })


def encode_jpeg(frame: np.ndarray, quality: int = 95) -> bytes:
    """uint8 RGB (H, W, 3) -> the JPEG bytes an episode stores."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def make_episode(jpegs: list[bytes], positions: np.ndarray, yaws: np.ndarray, *, trajectory: str,
                 dataset_name: str, metric_waypoint_spacing: float, episode_id: int) -> dict:
    n = len(jpegs)
    yaws = np.asarray(yaws, np.float64).reshape(n, 1)
    steps = [{"observation": {"image": jpegs[i], "position": np.asarray(positions[i], np.float64),
                              "yaw": yaws[i]}, "is_first": i == 0, "is_last": i == n - 1} for i in range(n)]
    return {"steps": steps, "episode_metadata": {"trajectory": trajectory, "dataset_name": dataset_name,
                                                 "metric_waypoint_spacing": metric_waypoint_spacing,
                                                 "episode_id": episode_id}}


def write_rlds(out_dir: str | Path, dataset_name: str, splits: dict[str, Iterable[dict]], *, description: str,
               conversion_meta: dict | Callable[[], dict], overwrite: bool = False, inputs: tuple = ()) -> Path:
    """Writes the episodes of each split as a TFDS dataset directory at `out_dir`.

    Written into a staging directory beside `out_dir` and moved into place only when complete, so an
    interrupted conversion never leaves a dataset that looks complete. `conversion_meta` (split seed,
    skipped trajectories, spacing, ...) is stored as `nomad_conversion.json` next to `dataset_info.json`;
    it may be filled in by the generators while they run (or be a callable evaluated then), so it is
    written last. `inputs`: what the episodes are read from; an `out_dir` overlapping one is refused.
    """
    _, tfds = import_tf()

    out_dir = check_output(out_dir, flag="OUT", inputs=inputs, overwrite=overwrite)
    remote = is_remote(out_dir)
    if not remote:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
    # Staged beside OUT (one rename when complete), or for object storage on local disk, then uploaded
    stage = staging.new(out_dir, local_only=remote)
    try:
        keyed = {split: _keyed(eps) for split, eps in splits.items()}
        with contextlib.redirect_stdout(io.StringIO()):  # TFDS prints "Downloading and preparing ..."
            tfds.dataset_builders.store_as_tfds_dataset(
                name=_builder_name(dataset_name), version=VERSION, features=episode_features(), split_datasets=keyed,
                data_dir=str(stage), description=description, disable_shuffling=True)
        built = stage / _builder_name(dataset_name) / VERSION
        meta = conversion_meta() if callable(conversion_meta) else conversion_meta
        (built / CONVERSION_FILE).write_text(json.dumps(meta, indent=2))
        if remote:  # dataset_info.json last: until it is there, the prefix is no dataset to any reader
            if out_dir.exists():
                out_dir.rmtree()
            upload_tree(built, out_dir, last=("dataset_info.json",))
        else:
            staging.publish(stage, out_dir, built)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return out_dir


def _keyed(episodes: Iterable[dict]) -> Iterator[tuple[int, dict]]:
    for i, ep in enumerate(episodes):
        yield i, ep


def _builder_name(dataset_name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in dataset_name.lower())
