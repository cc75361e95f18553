"""python -m nomad_jax.sim.dagger OUT_DIR --policy CHECKPOINT --tasks N [--seed S] [--test-tasks M]
                                [--fork-every K] [--fork-ticks E] [--turn-speed V] [--context-frames C]

Expert corrections from the states a policy reaches itself (DAgger, Ross et al. 2011). The policy drives
benchmark-style tasks (navigation along a recorded map, exploration toward a goal image) in training
worlds; every `fork_every` ticks the expert branches off from the policy's pose, plans to the task's
goal (then tours on, as `collect` does) and drives `fork_ticks` ticks; the world is then put back and
the policy drives on. Each branch is one episode of the RLDS schema `collect` writes: the policy's last
`context_frames` frames, then the branch point and the expert's frames. The data pipeline's first sample
time is `context_size * waypoint_spacing` (`data.labels.sample_times`), so with `context_frames` equal
to it every sample's action and distance labels are the expert's, while the first samples' contexts are
the policy's own frames: the states expert data never shows (circling a junction, facing a wall).
Fine-tune on it mixed with the expert data (docs/results.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from nomad_jax.camera import CAMERA
from nomad_jax.cli import add_setting_flags, non_negative_int, run, setting_values
from nomad_jax.config import Corrections, ModelConfig
from nomad_jax.sim import DATASET_TEST_WORLDS, TRAIN_SEEDS, dataset_test_world, episode_id, held_out
from nomad_jax.sim.collect import DATASET_NAME


def expert_branch(world, planner, goal, rng, ticks: int, turn_speed: float) -> tuple[list, list] | None:
    """The expert's tour from the world's pose to `goal`, then on to random points (`expert_tour`, as
    `collect` drives): `ticks` (frame, pose) pairs after each command; None if `goal` is unplannable."""
    from nomad_jax.sim.expert import expert_tour

    frames, poses = [], []
    for i, _ in enumerate(expert_tour(world, planner, rng, turn_speed, first_goal=np.asarray(goal))):
        if i:
            frames.append(world.render())
            poses.append(world.pose)
        if len(frames) == ticks:
            return frames, poses
    return None


def drive_and_fork(spec, ws: int, rng, policy, *, fork_every: int, fork_ticks: int, context_frames: int,
                   turn_speed: float, image_size, max_ticks: int | None = None):
    """One task of `spec`'s kind in world `ws`, driven by `policy`, with expert branches. Yields one
    dict per branch {frames, position (N, 2), yaw (N,), fork_tick}; returns the drive's summary."""
    from nomad_jax.sim.benchmark import drive_episode, make_task, setup_in_world
    from nomad_jax.sim.world import World

    layout, planner, start, goal = setup_in_world(spec, ws, rng)
    world = World(layout, image_size)
    try:
        task, _, budget = make_task(spec, world, planner, start, goal, ws)
        policy.reset(task)
        world.set_pose(start)
        world.reset_counters()
        history, branches = [], []

        def fork(tick, frame, pose):
            history.append((frame, pose))
            del history[:-(context_frames + 1)]
            if len(history) == context_frames + 1 and tick % fork_every == 0:
                saved = world.snapshot()
                branch = expert_branch(world, planner, goal, rng, fork_ticks, turn_speed)
                world.restore(saved)
                if branch is not None:
                    poses = [p for _, p in history] + branch[1]
                    branches.append({"frames": [f for f, _ in history] + branch[0],
                                     "position": np.array([p.xy for p in poses]),
                                     "yaw": np.array([p.yaw for p in poses]), "fork_tick": tick})

        success, ticks = drive_episode(world, policy, goal, spec.success_radius,
                                       budget if max_ticks is None else min(budget, max_ticks), before_act=fork)
        yield from branches
        return {"world_seed": ws, "kind": spec.kind, "success": success, "ticks": ticks,
                "collisions": world.collisions, "branches": len(branches)}
    finally:
        world.close()


def collect_corrections(out_dir, policy, settings: Corrections, *, seed: int = 0, turn_speed: float = 0.0,
                        context_frames: int | None = None, metric_waypoint_spacing: float | None = None,
                        image_size=CAMERA.image_size, overwrite: bool = False, inputs: tuple = (),
                        progress: bool = True) -> dict:
    """Writes the branches of `settings.tasks` training-world tasks (and `settings.test_tasks` in the
    dataset's unseen test worlds, disjoint from the benchmarks') as an RLDS dataset at `out_dir`; returns
    its report.

    `context_frames`: the policy's frames kept before each branch point; None: the policy's model's first
    sample time, context_size * waypoint_spacing (`policy_frames`). `metric_waypoint_spacing` (m): the
    unit of the labels. Mixed with the data the policy was trained on, it must be that data's
    (`policy_spacing`); the branches' own mean step is shorter (they start in the policy's awkward states,
    turning) and is reported as `measured_step_m`. None: the measured mean.
    """
    from tqdm import tqdm

    from nomad_jax.data.rlds import encode_jpeg, make_episode, write_rlds
    from nomad_jax.sim.benchmark import BENCHMARKS
    from nomad_jax.sim.expert import check_turn_speed

    tasks, kinds, fork_every, fork_ticks = settings.tasks, settings.kinds, settings.fork_every, settings.fork_ticks
    max_ticks = settings.max_ticks
    bad = [k for k in kinds if k not in BENCHMARKS]
    if bad or not kinds:
        raise ValueError(f"--kinds {bad or list(kinds)}: choose from {sorted(BENCHMARKS)}")
    check_turn_speed(turn_speed)
    first, horizon = policy_frames(policy)
    context_frames = first if context_frames is None else context_frames
    if fork_ticks <= horizon:  # a sample needs its predicted future positions inside the branch
        raise ValueError(f"--fork-ticks {fork_ticks}: a branch must be longer than the policy's {horizon} frames of "
                         "predicted waypoints (len_traj_pred * waypoint_spacing), or it holds no training sample")
    test_tasks = held_out(tasks, settings.test_tasks, per=10)
    image_size = tuple(image_size)
    specs = [BENCHMARKS[k] for k in kinds]
    report = {"dataset_name": DATASET_NAME, "seed": seed, "image_size": list(image_size), "camera": CAMERA.record(),
              "policy_frames_per_episode": context_frames, "fork_every": fork_every, "fork_ticks": fork_ticks,
              "expert_turn_speed": turn_speed, "end_slack": 0, "drives": {"train": [], "test": []},
              "num_steps": {}, "metric_waypoint_spacing": None, "measured_step_m": None}
    steps = []
    bar = tqdm(total=tasks + test_tasks, desc="policy drives", unit="task", disable=not progress)

    def gen(split):
        n, stream = (tasks, 0) if split == "train" else (test_tasks, 1)
        rng = np.random.default_rng([seed, stream])
        report["num_steps"][split], k = 0, 0
        for i in range(n):
            ws = (TRAIN_SEEDS[int(rng.integers(len(TRAIN_SEEDS)))] if split == "train"
                  else dataset_test_world(int(rng.integers(DATASET_TEST_WORLDS))))
            drive = drive_and_fork(specs[i % len(specs)], ws, rng, policy, fork_every=fork_every,
                                   fork_ticks=fork_ticks, context_frames=context_frames, turn_speed=turn_speed,
                                   image_size=image_size, max_ticks=max_ticks)
            while True:
                try:
                    b = next(drive)
                except StopIteration as done:
                    report["drives"][split].append(done.value)
                    break
                d = np.linalg.norm(np.diff(b["position"][context_frames:], axis=0), axis=1)
                steps.extend(d.tolist())
                report["num_steps"][split] += len(b["frames"])
                yield make_episode([encode_jpeg(f) for f in b["frames"]], b["position"], b["yaw"],
                                   trajectory=f"{split}_{i:05d}_world{ws}_fork{b['fork_tick']:03d}",
                                   dataset_name=DATASET_NAME,
                                   metric_waypoint_spacing=metric_waypoint_spacing or float(d.mean()),
                                   episode_id=episode_id(split, k))
                k += 1
            bar.update(1)

    def finish():
        report["measured_step_m"] = float(np.mean(steps)) if steps else None
        report["metric_waypoint_spacing"] = metric_waypoint_spacing or report["measured_step_m"]
        for split, drives in report["drives"].items():
            report[f"policy_success_{split}"] = (sum(d["success"] for d in drives) / len(drives)) if drives else None
        return report

    t0 = time.perf_counter()
    try:
        write_rlds(out_dir, DATASET_NAME, {s: gen(s) for s in ("train", "test")}, overwrite=overwrite,
                   inputs=inputs, conversion_meta=finish,
                   description="Expert branches from a policy's own states in procedural MiniWorld floors "
                               "(nomad_jax.sim.dagger)")
    finally:
        bar.close()
    report["total_s"] = round(time.perf_counter() - t0, 2)
    return report


def policy_frames(policy) -> tuple[int, int]:
    """(the first sample time, the frames of predicted waypoints) of the policy's model, in frames:
    context_size and len_traj_pred times its data's waypoint_spacing; a built-in policy (no model) takes
    the reference model's."""
    inner = getattr(policy, "policy", None)
    cfg, spacing = (inner.config, inner.norm.waypoint_spacing) if inner is not None else (ModelConfig(), 1)
    return cfg.context_size * spacing, cfg.len_traj_pred * spacing


def policy_spacing(policy) -> float | None:
    """The label unit (m) of a checkpoint's policy: its training data's `metric_waypoint_spacing`."""
    inner = getattr(policy, "policy", None)
    return None if inner is None else float(inner.norm.metric_waypoint_spacing)


@run
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.sim.dagger", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out_dir")
    ap.add_argument("--policy", required=True, help="CHECKPOINT_DIR (or a built-in: random, expert, oracle)")
    names = add_setting_flags(ap, Corrections)
    ap.add_argument("--seed", type=non_negative_int, default=0)
    ap.add_argument("--kinds", nargs="+", default=list(Corrections.kinds), help="benchmark kinds the drives take in turn")
    ap.add_argument("--context-frames", type=non_negative_int,
                    help="policy frames before each branch point (default: the policy's context_size * "
                         "waypoint_spacing, its first sample time)")
    ap.add_argument("--turn-speed", type=float, default=0.0, metavar="M_PER_S",
                    help="the expert's forward speed in sharp turns (as collect's)")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    from pathlib import Path

    from nomad_jax.sim.benchmark import load_policy

    policy = load_policy(args.policy)
    settings = Corrections(kinds=tuple(args.kinds), **setting_values(args, names))
    rep = collect_corrections(args.out_dir, policy, settings, seed=args.seed, context_frames=args.context_frames,
                              turn_speed=args.turn_speed, metric_waypoint_spacing=policy_spacing(policy),
                              overwrite=args.overwrite, inputs=(args.policy,) if Path(args.policy).exists() else ())
    print(json.dumps({k: rep[k] for k in ("num_steps", "metric_waypoint_spacing", "measured_step_m", "policy_success_train",
                                          "policy_success_test", "total_s")} | {"output": args.out_dir}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
