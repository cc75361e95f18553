"""python -m research.route_probe --policy CHECKPOINT --out DIR [--worlds B] [--episodes N]
                                      [--benchmark navigation|navigation-tiny]

A checkpoint along the navigation benchmark's routes, apart from the closed loop: the expert drives each
route again, with steering noise and at another speed (so no view repeats a map node's exactly), and at
every tick the model
- predicts its temporal distance to every map node: the recorded distances replay each localisation rule
  of `RULES` tick by tick, scored against the true node (the map node nearest to the robot);
- samples a trajectory toward the map node two after the true one: its lateral offset 2 s ahead is
  compared with where the expert actually went (robot frame, metres).
Writes DIR/report.json ("localization": per rule, the fraction of ticks on the true node, within one
node, the mean error in nodes, the fraction more than 2 nodes ahead; "steering": the correlation of the
predicted and the expert's lateral offsets, and on the ticks where the expert turns by more than 0.3 m
the fraction the model turns the same way) and DIR/distances_XXX.png (the distance matrix with the true
node and the reference rule's choice drawn over it).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from nomad_jax.actions import to_robot_frame
from nomad_jax.cli import positive_int
from nomad_jax.runtime.topomap import TopoNavigator
from nomad_jax.sim.benchmark import BENCHMARKS, WORLD_BLOCKS, benchmark_spec, episode_setup, prior_traversal
from nomad_jax.sim.planner import PathFollower
from nomad_jax.sim.world import World

# name -> TopoNavigator keyword arguments; "reference" is the deployment's default (navigate.py's radius 4)
RULES = {"reference": {}, "radius 2": {"radius": 2}, "radius 8": {"radius": 8}}
SUBGOAL_AHEAD = 2  # nodes: the steering check's goal is the map node this many after the true one
TURN_M = 0.3  # the expert "turns" when its lateral offset 2 s ahead exceeds this


def record_episode(spec, k: int, policy, noise: float = 0.15, speed: float = 0.3) -> dict:
    """The expert's noisy drive along episode k's route. Per tick: the model's distance to every map node
    (T, N), the true node (T,), the model's chosen trajectory toward the node SUBGOAL_AHEAD after the
    true one (T, L, 2) m and the expert's own next L positions (T, L, 2) m, both in the robot frame."""
    ws, layout, planner, start, goal = episode_setup(spec, k)
    world = World(layout, spec.image_size)
    try:
        images, poses, expert_ticks = prior_traversal(world, planner, start, goal, spec)
        node_xy = np.array([p.xy for p in poses])
        world.set_pose(start)
        follower = PathFollower(planner.plan(start.xy, goal), max_v=speed, noise=noise,
                                rng=np.random.default_rng([ws, k, 1]))
        policy.reset()
        pad = 16 * math.ceil(len(images) / 16)  # one compiled shape for most routes
        dists, true, predicted, trail = [], [], [], []
        for tick in range(int(spec.budget_factor * expert_ticks)):
            if follower.done(world.pose, spec.success_radius / 2):
                break
            pose = world.pose
            policy.observe(world.render(), tick * world.dt)
            c, d = policy.distances(images, pad_to=pad)
            true.append(int(np.argmin(np.linalg.norm(node_xy - pose.xy, axis=1))))
            out = policy.toward(c, d, min(true[-1] + SUBGOAL_AHEAD, len(images) - 1))
            dists.append(d)
            predicted.append(out.trajectories[out.chosen])
            trail.append(pose)
            world.step(*follower.command(pose))
        horizon = len(predicted[0]) if predicted else 0
        keep = max(0, len(trail) - horizon)  # ticks with the expert's whole future recorded
        expert = np.array([to_robot_frame(np.array([q.xy for q in trail[t + 1:t + 1 + horizon]]), trail[t].xy,
                                          trail[t].yaw) for t in range(keep)]).reshape(keep, horizon, 2)
        return {"episode": k, "world_seed": ws, "distances": np.array(dists), "true": np.array(true),
                "node_xy": node_xy, "predicted": np.array(predicted)[:keep], "expert": expert}
    finally:
        world.close()


def replay(distances: np.ndarray, **navigator) -> np.ndarray:
    """The node a `TopoNavigator(**navigator)` localises to at each tick, fed the recorded distances (T, N)."""
    nav = TopoNavigator(distances.shape[1], **navigator)
    return np.array([nav.update(row[nav.nodes().start:nav.nodes().stop])[0] for row in distances])


def score(chosen: np.ndarray, true: np.ndarray) -> dict:
    err = chosen - true
    return {"on_node": float(np.mean(err == 0)), "within_1": float(np.mean(np.abs(err) <= 1)),
            "mean_abs_error_nodes": float(np.mean(np.abs(err))), "ahead_by_more_than_2": float(np.mean(err > 2))}


def steering(predicted: np.ndarray, expert: np.ndarray) -> dict:
    """Predicted vs the expert's lateral offset at the horizon, (T, L, 2) m each."""
    p, e = predicted[:, -1, 1], expert[:, -1, 1]
    turns = np.abs(e) > TURN_M
    corr = float(np.corrcoef(p, e)[0, 1]) if len(p) > 1 and p.std() > 0 and e.std() > 0 else float("nan")
    return {"lateral_corr": corr, "turn_ticks": int(turns.sum()),
            "turns_same_way": float(np.mean(np.sign(p[turns]) == np.sign(e[turns]))) if turns.any() else float("nan"),
            "mean_abs_lateral_m": {"model": float(np.mean(np.abs(p))), "expert": float(np.mean(np.abs(e)))}}


def run(policy, out_dir, *, benchmark: str = "navigation", worlds: int = 0, episodes: int | None = None,
        progress: bool = True) -> dict:
    from tqdm import tqdm

    from nomad_jax.evaluation.pictures import distance_matrix

    spec = benchmark_spec(benchmark, worlds)
    if spec.kind != "navigation":
        raise ValueError(f"--benchmark {benchmark}: the route probe needs a navigation benchmark's map")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chosen = {name: [] for name in RULES}
    truth, predicted, expert, per_episode = [], [], [], []
    for k in tqdm(range(spec.episodes if episodes is None else episodes), desc="route probe", disable=not progress):
        rec = record_episode(spec, k, policy)
        picks = {name: replay(rec["distances"], **kw) for name, kw in RULES.items()}
        for name in RULES:
            chosen[name].append(picks[name])
        truth.append(rec["true"])
        predicted.append(rec["predicted"])
        expert.append(rec["expert"])
        distance_matrix(out / f"distances_{k:03d}.png", rec["distances"], rec["true"], picks["reference"],
                        title=f"episode {k} (world {rec['world_seed']})")
        per_episode.append({"episode": k, "world_seed": rec["world_seed"], "ticks": len(rec["true"]),
                            "nodes": len(rec["node_xy"]), **score(picks["reference"], rec["true"])})
    true = np.concatenate(truth)
    report = {"benchmark": benchmark, "worlds": worlds, "ticks": len(true),
              "localization": {name: {"navigator": RULES[name], **score(np.concatenate(chosen[name]), true)}
                               for name in RULES},
              "steering": steering(np.concatenate(predicted), np.concatenate(expert)), "episodes": per_episode}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m research.route_probe", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="a checkpoint: training workdir, model directory or export")
    ap.add_argument("--out", required=True)
    ap.add_argument("--worlds", type=int, default=0, choices=range(WORLD_BLOCKS), metavar="BLOCK")
    ap.add_argument("--episodes", type=positive_int)
    ap.add_argument("--benchmark", default="navigation", choices=[n for n in BENCHMARKS if n.startswith("navigation")])
    args = ap.parse_args(argv)
    try:
        from nomad_jax.runtime.policy import Policy
        from nomad_jax.staging import check_output

        check_output(args.out, flag="--out", inputs=(args.policy,), overwrite=True)
        policy = Policy.from_checkpoint(args.policy)
        rep = run(policy, args.out, benchmark=args.benchmark, worlds=args.worlds, episodes=args.episodes)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: rep[k] for k in ("benchmark", "worlds", "ticks", "localization", "steering")}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
