"""python -m nomad_jax.data.topomap DATASET --out DIR [--split test] [--episode 0] [--every 1]
python -m nomad_jax.data.topomap --bag BAG --image-topic TOPIC [--every-s 1.0] --out DIR

A topological map from a recorded RLDS episode, or from a ROS 1 / ROS 2 bag of one drive along the route
(as the reference's `create_topomap.py`): every `every`-th frame (or one frame per `every-s` seconds)
written as DIR/0.png ... N-1.png, the layout `runtime.topomap.load_map` and the ROS 2 node read. DATASET
is a registry name or a TFDS directory. The spacing matters: the navigator's distances are in steps of
the training data, so the nodes should be about as far apart as the training `distance` labels count
frames (1 frame at the same frame rate).
"""

from __future__ import annotations

import argparse
import io
import shutil
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from nomad_jax.cli import non_negative_int, positive_int, run


def episode_frames(dataset: str, split: str = "test", episode: int = 0) -> list[np.ndarray]:
    """uint8 (H, W, 3) frames of one episode, in order."""
    from nomad_jax.data.pipeline import trajectories
    from nomad_jax.data.registry import resolve

    eps = trajectories(resolve(dataset), split)
    if not 0 <= episode < eps.num_episodes:
        raise ValueError(f"--episode {episode}: split {split!r} of {dataset!r} has episodes 0 ... {eps.num_episodes - 1}")
    ep = next(iter(eps.dataset.skip(episode).take(1).as_numpy_iterator()))
    return [np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in ep["images"]]


def write_map(frames: list[np.ndarray], out: str | Path, every: int = 1) -> Path:
    from nomad_jax.staging import check_output

    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    from nomad_jax import staging

    out = check_output(out, flag="--out")
    stage = staging.new(out)  # the map appears whole or not at all
    try:
        for i, f in enumerate(frames[::every] + ([] if (len(frames) - 1) % every == 0 else [frames[-1]])):
            Image.fromarray(f).save(stage / f"{i}.png")  # the last frame (the goal) is always a node
        return staging.publish(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


@run
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.data.topomap", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", nargs="?", help="a registry name or TFDS directory (or use --bag)")
    ap.add_argument("--bag", help="a ROS 1 .bag file or ROS 2 bag directory instead of a dataset")
    ap.add_argument("--image-topic", help="with --bag: the camera topic")
    ap.add_argument("--every-s", type=float, default=1.0, help="with --bag: seconds between nodes")
    ap.add_argument("--out", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--episode", type=non_negative_int, default=0)
    ap.add_argument("--every", type=positive_int, default=1)
    a = ap.parse_args(argv)
    if (a.dataset is None) == (a.bag is None) or (a.bag and not a.image_topic):
        ap.error("give a DATASET, or --bag with --image-topic")
    from nomad_jax.staging import check_output

    if a.bag:
        from nomad_jax.data.rosbag import bag_images

        check_output(a.out, flag="--out", inputs=(a.bag,))
        frames = bag_images(a.bag, a.image_topic, a.every_s)
    else:
        from nomad_jax.data.registry import resolve

        check_output(a.out, flag="--out", inputs=(resolve(a.dataset).path,))
        frames = episode_frames(a.dataset, a.split, a.episode)
    out = write_map(frames, a.out, a.every if a.dataset else 1)
    print(f"{len(list(out.glob('*.png')))} nodes from {len(frames)} frames -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
