"""Closed-loop benchmarks in unseen simulated floors.

    python -m nomad_jax.sim.benchmark NAME --policy expert|oracle|random|CHECKPOINT --out DIR [--episodes N]

- navigation: an expert traversal from start to goal records a topological map (a node image every
  `node_every` ticks); the robot restarts at the start and must reach the goal. Success: within
  `success_radius` of the goal before the budget ends. SPL = success * shortest / max(shortest, driven).
- exploration: the robot starts in an unseen floor and must find the place shown by a goal image (in
  another room) within the budget; success when it comes within `success_radius` (the given detector).
Episodes, seeds and budgets are fixed per benchmark; a policy draws each episode's random numbers from
its own `--seed` and the episode's world seed (`Task.seed`), so an episode replays alone. `--worlds B`
runs the same benchmark in block B of unseen worlds (block 0, the default, is the fixed one; each block
holds `WORLD_BLOCK` world seeds, all disjoint from the training worlds and from the other blocks), so
results can be checked on worlds nothing was tuned on. Writes DIR/report.json and DIR/episode_XXX.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from nomad_jax.camera import CAMERA
from nomad_jax.cli import non_negative_int, positive_int, run
from nomad_jax.deployment import PROFILES, add_flags, overrides
from nomad_jax.runtime.remote import is_server_url
from nomad_jax.runtime.sim_policy import LOCALIZERS, NoMaDSimPolicy  # the robot runtime's policy
from nomad_jax.sim import TEST_SEEDS
from nomad_jax.sim.layout import make_layout
from nomad_jax.sim.planner import PathFollower, Planner
from nomad_jax.sim.policies import Task, builtin_policy
from nomad_jax.sim.topdown import TopDown
from nomad_jax.sim.world import Pose, World


@dataclasses.dataclass(frozen=True)
class BenchmarkSpec:
    kind: str
    episodes: int
    rows: int = 2
    cols: int = 3
    min_path_m: float = 4.0
    budget_factor: float = 2.5  # navigation: budget = factor * expert ticks + 20
    budget_ticks: int = 400  # exploration
    success_radius: float = 0.5
    node_every: int = 4  # ticks between map nodes (1 s)
    image_size: tuple[int, int] = CAMERA.image_size
    seed_offset: int = 0


DRIVE_OFF_SPEED = 0.05  # m/s: a command faster than this drives off (reports' drive_off_heading_off_deg)
WORLD_BLOCK = 1000  # unseen world seeds per block; navigation uses TEST_SEEDS[0:10k), exploration [10k:20k)
WORLD_BLOCKS = 10

BENCHMARKS = {
    "navigation": BenchmarkSpec("navigation", episodes=20),
    "exploration": BenchmarkSpec("exploration", episodes=20, success_radius=1.0, seed_offset=10_000),
    "navigation-tiny": BenchmarkSpec("navigation", episodes=3, rows=1, cols=2, min_path_m=2.5),
    "exploration-tiny": BenchmarkSpec("exploration", episodes=2, rows=1, cols=2, budget_ticks=80,
                                      success_radius=1.0, seed_offset=10_000),
}


def episode_setup(spec: BenchmarkSpec, k: int):
    """Episode k of `spec`, fixed by its seed: (world seed, layout, planner, start pose, goal xy m)."""
    ws = TEST_SEEDS[spec.seed_offset + k]
    return (ws,) + setup_in_world(spec, ws, np.random.default_rng([ws, k]))


def setup_in_world(spec: BenchmarkSpec, ws: int, rng: np.random.Generator):
    """A start and goal of `spec`'s kind in world `ws`: (layout, planner, start pose, goal xy m)."""
    layout = make_layout(ws, spec.rows, spec.cols)
    planner = Planner(layout)
    while True:
        start, goal = planner.random_free_point(rng), planner.random_free_point(rng)
        if spec.kind == "exploration" and layout.room_at(start) == layout.room_at(goal):
            continue
        if planner.path_length(start, goal) >= spec.min_path_m:
            break
    return layout, planner, Pose(float(start[0]), float(start[1]), float(rng.uniform(-math.pi, math.pi))), goal


def start_heading_off_deg(planner: Planner, start: Pose, goal) -> float:
    """Degrees (0 ... 180) between the start heading and the way the shortest route leaves the start (its
    first point 0.5 m away): over 90, the robot starts facing away from its route and must turn round."""
    path = planner.plan(start.xy, goal)
    far = np.linalg.norm(path - start.xy, axis=1) > 0.5
    d = path[int(np.argmax(far))] - start.xy if far.any() else np.asarray(goal) - start.xy
    off = (math.atan2(d[1], d[0]) - start.yaw + math.pi) % (2 * math.pi) - math.pi
    return round(abs(math.degrees(off)), 1)


def prior_traversal(world: World, planner: Planner, start: Pose, goal, spec: BenchmarkSpec):
    """Expert drive start -> goal; map nodes every `node_every` ticks plus the goal view."""
    world.set_pose(start)
    follower = PathFollower(planner.plan(start.xy, goal))
    images, poses, ticks = [], [], 0
    while not follower.done(world.pose, spec.success_radius / 2) and ticks < 2000:
        if ticks % spec.node_every == 0:
            images.append(world.render())
            poses.append(world.pose)
        world.step(*follower.command(world.pose))
        ticks += 1
    images.append(world.render())
    poses.append(world.pose)
    return images, poses, ticks


def make_task(spec: BenchmarkSpec, world: World, planner: Planner, start: Pose, goal, ws: int):
    """The task a policy is given, from `setup_in_world`'s start and goal: (Task, map node poses, budget
    ticks). Navigation drives the expert there first to record the map; the world's pose is left anywhere."""
    if spec.kind == "navigation":
        map_images, map_poses, expert_ticks = prior_traversal(world, planner, start, goal, spec)
        budget = int(spec.budget_factor * expert_ticks) + 20
        goal_image = map_images[-1]
    else:
        yaw = float(np.random.default_rng(ws).uniform(-math.pi, math.pi))
        map_images, map_poses, budget = [], [], spec.budget_ticks
        goal_image = world.render_at(Pose(float(goal[0]), float(goal[1]), yaw))
    task = Task(spec.kind, goal_image, map_images, world.dt, world.layout, np.asarray(goal),
                np.array([p.xy for p in map_poses]) if map_poses else None, seed=ws)
    return task, map_poses, budget


def drive_episode(world: World, policy, goal, success_radius: float, budget: int, before_act=None,
                  after_step=None) -> tuple[bool, int]:
    """The closed loop of one episode, for the benchmarks and DAgger's drives alike: each tick, success once
    the robot is within `success_radius` of `goal`, else the policy acts on the rendered frame and the
    world steps. Success counts after the budget's last step too. `before_act(tick, frame, pose)` and
    `after_step(pose_before, (v, w), collided)` see every tick. Returns (success, ticks driven)."""
    goal = np.asarray(goal)
    for tick in range(budget):
        pose = world.pose
        if np.linalg.norm(pose.xy - goal) < success_radius:
            return True, tick
        frame = world.render()
        if before_act is not None:
            before_act(tick, frame, pose)
        v, w = policy.act(frame, pose)
        before = world.collisions
        world.step(float(v), float(w))
        if after_step is not None:
            after_step(pose, (float(v), float(w)), world.collisions > before)
    return bool(np.linalg.norm(world.pose.xy - goal) < success_radius), budget


def run_episode(spec: BenchmarkSpec, k: int, policy, out_dir: Path | None = None) -> dict:
    ws, layout, planner, start, goal = episode_setup(spec, k)
    world = World(layout, spec.image_size)
    try:
        task, map_poses, budget = make_task(spec, world, planner, start, goal, ws)
        policy.reset(task)
        world.set_pose(start)
        world.reset_counters()
        trail, t0 = [start.xy], time.perf_counter()
        localised, hits = [], []  # (robot xy, map node it localised to) per tick; where contacts began
        drive_yaw = []  # the heading at the first tick the robot drives forward (after any turn in place)

        def record(pose, command, collided):
            if not drive_yaw and command[0] > DRIVE_OFF_SPEED:
                drive_yaw.append(pose.yaw)
            node = getattr(policy, "localised_node", None)
            if node is not None and map_poses:
                localised.append((pose.xy, map_poses[node].xy))
            if collided:
                hits.append(world.pose.xy)
            trail.append(world.pose.xy)

        success, ticks = drive_episode(world, policy, goal, spec.success_radius, budget, after_step=record)
        shortest = planner.path_length(start.xy, goal)
        driven = world.path_length
        result = {"episode": k, "world_seed": ws, "success": success, "collisions": world.collisions,
                  "ticks": ticks, "time_s": round(ticks * world.dt, 2),
                  "path_length_m": round(driven, 3), "shortest_m": round(shortest, 3),
                  "spl": round(float(success) * shortest / max(shortest, driven, 1e-9), 4),
                  "nearest_to_goal_m": round(float(np.linalg.norm(np.array(trail) - goal, axis=1).min()), 3),
                  "start_heading_off_deg": start_heading_off_deg(planner, start, goal),
                  "drive_off_heading_off_deg": None if not drive_yaw else
                  start_heading_off_deg(planner, dataclasses.replace(start, yaw=drive_yaw[0]), goal),
                  **getattr(policy, "episode_stats", dict)(),  # what the runtime did (NoMaDSimPolicy)
                  "wall_s": round(time.perf_counter() - t0, 2)}
        if out_dir is not None:
            td = TopDown(layout)
            if map_poses:
                td.nodes([p.xy for p in map_poses])
            td.links(localised).path(trail).marker(start.xy, (0, 150, 0), "start").marker(goal, (200, 0, 0), "goal")
            td.crosses(hits)
            td.save(out_dir / f"episode_{k:03d}.png")
        return result
    finally:
        world.close()


def summarize(results: list[dict]) -> dict:
    n = len(results)
    away = [r["success"] for r in results if r["start_heading_off_deg"] > 90]
    along = [r["success"] for r in results if r["start_heading_off_deg"] <= 90]
    rate = lambda s: sum(s) / len(s) if s else None  # noqa: E731
    return {"episodes": n, "success_rate": sum(r["success"] for r in results) / n,
            # the starts facing away from the route (> 90 degrees off) apart: they need a turn on the spot
            "facing_away_episodes": len(away), "success_rate_facing_away": rate(away),
            "success_rate_facing_route": rate(along),
            "spl": float(np.mean([r["spl"] for r in results])),
            "collisions_per_episode": float(np.mean([r["collisions"] for r in results])),
            "mean_time_s": float(np.mean([r["time_s"] for r in results])),
            "mean_path_length_m": float(np.mean([r["path_length_m"] for r in results]))}


def benchmark_spec(name: str, worlds: int = 0) -> BenchmarkSpec:
    """The benchmark `name` in block `worlds` of unseen worlds."""
    if name not in BENCHMARKS:
        raise KeyError(f"unknown benchmark {name!r}; choose from {sorted(BENCHMARKS)}")
    if not 0 <= worlds < WORLD_BLOCKS:
        raise ValueError(f"--worlds must be a block in 0 ... {WORLD_BLOCKS - 1}, got {worlds}")
    spec = BENCHMARKS[name]
    return dataclasses.replace(spec, seed_offset=spec.seed_offset + worlds * WORLD_BLOCK)


def run_benchmark(name: str, policy, out_dir: str | Path | None = None, episodes: int | None = None,
                  progress: bool = True, worlds: int = 0) -> dict:
    """Runs the benchmark's episodes; the report records the policy's deployment settings, where it has
    them (a checkpoint's `NoMaDSimPolicy.settings`)."""
    from tqdm import tqdm

    spec = benchmark_spec(name, worlds)
    episodes = spec.episodes if episodes is None else episodes
    if not 1 <= episodes <= WORLD_BLOCK:
        raise ValueError(f"--episodes must be in 1 ... {WORLD_BLOCK}, got {episodes}")
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    results = [run_episode(spec, k, policy, out) for k in tqdm(range(episodes),
                                                                desc=name, unit="ep", disable=not progress)]
    report = {"benchmark": name, "worlds": worlds, "spec": dataclasses.asdict(spec), "deployment": getattr(policy, "settings", dict)(),
              "summary": summarize(results), "episodes": results}
    if out is not None:
        (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


SERVER_WAIT_S = 600.0  # how long a simulated robot waits for a policy server's answer (its first compiles)


def load_policy(name: str, seed: int = 0, localize: str = "model", **deployment):
    """A built-in policy, or a checkpoint's through the robot runtime; `deployment`: overrides of the
    checkpoint's recorded deployment (`nomad_jax.deployment.overrides`), for a checkpoint only."""
    try:
        policy = builtin_policy(name, seed)
    except KeyError:
        pass
    else:
        flags = [f"--localize {localize}"] * (localize != "model") + ["--" + k.replace("_", "-") for k in deployment]
        if flags:
            raise ValueError(f"{', '.join(flags)}: for a checkpoint's policy, not the built-in {name!r}")
        return policy
    if not (Path(name).exists() or is_server_url(name)):
        raise FileNotFoundError(f"--policy {name!r} is neither 'expert', 'oracle', 'random' nor a checkpoint directory")
    if deployment.get("rate", PROFILES["sim"].rate) != PROFILES["sim"].rate:
        raise ValueError(f"--rate {deployment['rate']}: the simulator steps at {PROFILES['sim'].rate} Hz")
    policy = NoMaDSimPolicy.from_checkpoint(name, localize=localize, seed=seed, **deployment)
    if is_server_url(name):  # simulated time stands still while the server answers: no tick budget
        policy.policy.graphs.timeout_s = SERVER_WAIT_S
    return policy


@run
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.sim.benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name", choices=sorted(BENCHMARKS))
    ap.add_argument("--policy", default="expert", help="expert | oracle | random | CHECKPOINT_DIR | ws://HOST:PORT "
                    "(a policy server, `nomad_jax.serve`)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=positive_int, help="override the episode count (numbers then not comparable)")
    ap.add_argument("--worlds", type=int, default=0, choices=range(WORLD_BLOCKS), metavar="BLOCK",
                    help=f"block of unseen worlds, 0 ... {WORLD_BLOCKS - 1} (0: the fixed benchmark worlds)")
    ap.add_argument("--seed", type=non_negative_int, default=0,
                    help="the policy's seed (0): a checkpoint's diffusion noise, the random walk's turns; each "
                         "episode draws from it and the episode's world seed")
    ap.add_argument("--localize", choices=LOCALIZERS, default="model",
                    help="a checkpoint's navigation: 'oracle' localises from the true position (a diagnostic: "
                         "only the action head is the model's)")
    add_flags(ap)
    args = ap.parse_args(argv)
    deployment = overrides(args)
    try:
        policy = load_policy(args.policy, seed=args.seed, localize=args.localize, **deployment)
    except ImportError as e:  # the simulator is an extra: a missing package is the user's to install
        raise ValueError(str(e)) from e
    if Path(args.policy).exists():
        from nomad_jax.staging import check_output

        check_output(args.out, flag="--out", inputs=(args.policy,), overwrite=True)
    rep = run_benchmark(args.name, policy, args.out, args.episodes, worlds=args.worlds)
    print(json.dumps({"benchmark": args.name, "policy": args.policy, "worlds": args.worlds, **rep["summary"]},
                     indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
