"""python -m nomad_jax.sim.collect OUT_DIR --episodes N --seed S [--test-episodes M] [--frames F]
                                 [--turn-speed V]

Records expert episodes in simulated floors as an RLDS dataset in the schema the data pipeline reads
(the project's bundled default dataset, `minisim`). Train episodes use worlds from the training seed
range, test episodes worlds from the unseen range (disjoint from the benchmark worlds too).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from nomad_jax.camera import CAMERA
from nomad_jax.cli import at_least, non_negative_int, positive_int, run
from nomad_jax.sim import TRAIN_SEEDS, dataset_test_world, episode_id, held_out

DATASET_NAME = "minisim"


def held_out_episodes(episodes: int, test_episodes: int | None = None) -> int:
    """The test split's size: `test_episodes`, or where a collection does not say, a fifth of the training
    episodes."""
    return held_out(episodes, test_episodes, per=5)


def collect(out_dir, *, episodes: int, seed: int = 0, test_episodes: int | None = None, frames: int = 100,
            image_size=CAMERA.image_size, turn_speed: float = 0.0, overwrite: bool = False, progress: bool = True) -> dict:
    from tqdm import tqdm

    from nomad_jax.data.rlds import encode_jpeg, make_episode, write_rlds
    from nomad_jax.sim.expert import check_turn_speed, expert_episode

    check_turn_speed(turn_speed)
    if not (isinstance(frames, int) and frames >= 2):
        raise ValueError(f"--frames {frames}: an episode needs at least 2 frames (the spacing is measured between them)")
    test_episodes = held_out_episodes(episodes, test_episodes)
    plan = {"train": [TRAIN_SEEDS[(seed * 7919 + i) % len(TRAIN_SEEDS)] for i in range(episodes)],
            "test": [dataset_test_world(seed * 7919 + i) for i in range(test_episodes)]}
    report = {"dataset_name": DATASET_NAME, "seed": seed, "frames_per_episode": frames, "end_slack": 0,
              "image_size": list(image_size), "expert_turn_speed": turn_speed, "world_seeds": plan,
              "collisions": 0, "num_steps": {},
              "metric_waypoint_spacing": None, "render_s": 0.0, "camera": CAMERA.record()}
    steps = []
    bar = tqdm(total=episodes + test_episodes, desc="collecting minisim", unit="ep", disable=not progress)
    nominal = 0.1  # m per frame at the mean commanded speed (0.4 m/s at 4 Hz); per-episode actual below

    def gen(split):
        report["num_steps"][split] = 0
        for k, ws in enumerate(plan[split]):
            t = time.perf_counter()
            ep = expert_episode(ws, seed * 100_003 + episode_id(split, k), frames, image_size,
                                turn_speed=turn_speed)
            report["render_s"] += time.perf_counter() - t
            d = np.linalg.norm(np.diff(ep["position"], axis=0), axis=1)
            steps.extend(d.tolist())
            report["collisions"] += ep["collisions"]
            report["num_steps"][split] += len(ep["frames"])
            bar.update(1)
            yield make_episode([encode_jpeg(f) for f in ep["frames"]], ep["position"], ep["yaw"],
                               trajectory=f"{split}_{k:05d}_world{ws}", dataset_name=DATASET_NAME,
                               metric_waypoint_spacing=float(d.mean()) if len(d) else nominal,
                               episode_id=episode_id(split, k))

    def finish():  # after the generators ran: the measured mean step is the dataset's spacing
        report["metric_waypoint_spacing"] = float(np.mean(steps))

    t0 = time.perf_counter()
    try:
        write_rlds(out_dir, DATASET_NAME, {s: gen(s) for s in ("train", "test")}, overwrite=overwrite,
                   description="Expert episodes in procedural MiniWorld floors (nomad_jax.sim)",
                   conversion_meta=lambda: (finish(), report)[1])
    finally:
        bar.close()
    report["total_s"] = round(time.perf_counter() - t0, 2)
    return report


@run
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.sim.collect", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out_dir")
    ap.add_argument("--episodes", type=positive_int, default=40, help="train episodes")
    ap.add_argument("--test-episodes", type=positive_int, help="test episodes (default: episodes / 5)")
    ap.add_argument("--seed", type=non_negative_int, default=0)
    ap.add_argument("--frames", type=at_least(2), default=100,
                    help="frames per episode (4 Hz; at least 2: a spacing is measured between frames)")
    ap.add_argument("--image-size", type=positive_int, nargs=2, default=CAMERA.image_size, metavar=("H", "W"))
    ap.add_argument("--turn-speed", type=float, default=0.0, metavar="M_PER_S",
                    help="the expert's forward speed in sharp turns (0: it turns in place)")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    rep = collect(args.out_dir, episodes=args.episodes, seed=args.seed, test_episodes=args.test_episodes,
                  frames=args.frames, image_size=tuple(args.image_size), turn_speed=args.turn_speed,
                  overwrite=args.overwrite)
    print(json.dumps({k: rep[k] for k in ("num_steps", "metric_waypoint_spacing", "collisions", "total_s")}
                     | {"output": args.out_dir}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
