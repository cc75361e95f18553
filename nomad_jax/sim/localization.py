"""python -m nomad_jax.sim.localization --policy CHECKPOINT --out DIR [--worlds B] [--episodes N] [--benchmark NAME]

How well a checkpoint localises along a topological map, apart from its actions. In each navigation
benchmark episode the expert drives the route again, with steering noise and at another speed (so no
view repeats a map node's exactly), while the model predicts its temporal distance to every map node at
every tick. The recorded distances then replay each localisation rule of `RULES` tick by tick, and are
scored against the true node (the map node nearest to the robot). Writes DIR/report.json (per rule: the
fraction of ticks on the true node, within one node, the mean error in nodes, and the fraction more
than 2 nodes ahead) and DIR/distances_XXX.png (the predicted distances per tick and node, the true node
and the reference rule's choice drawn over them).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from nomad_jax.cli import positive_int
from nomad_jax.runtime.topomap import TopoNavigator
from nomad_jax.sim.benchmark import BENCHMARKS, WORLD_BLOCKS, benchmark_spec, episode_setup, prior_traversal
from nomad_jax.sim.planner import PathFollower
from nomad_jax.sim.world import World

# name -> TopoNavigator keyword arguments; "reference" is the deployment's default (navigate.py's radius 4)
RULES = {"reference": {}, "radius 2": {"radius": 2}, "radius 8": {"radius": 8}}


def record_episode(spec, k: int, policy, noise: float = 0.15, speed: float = 0.3) -> dict:
    """The expert's noisy drive along episode k's route: per tick the model's distance to every map
    node (T, N) and the true node (T,); map node positions (N, 2) m."""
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
        dists, true = [], []
        for tick in range(int(spec.budget_factor * expert_ticks)):
            if follower.done(world.pose, spec.success_radius / 2):
                break
            policy.observe(world.render(), tick * world.dt)
            dists.append(policy.distances(images, pad_to=pad)[1])
            true.append(int(np.argmin(np.linalg.norm(node_xy - world.pose.xy, axis=1))))
            world.step(*follower.command(world.pose))
        return {"episode": k, "world_seed": ws, "distances": np.array(dists), "true": np.array(true),
                "node_xy": node_xy}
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


def distance_picture(path: Path, rec: dict, chosen: np.ndarray) -> None:
    from nomad_jax.evaluation.pictures import distance_matrix

    distance_matrix(path, rec["distances"], rec["true"], chosen,
                    title=f"episode {rec['episode']} (world {rec['world_seed']})")


def run(policy, out_dir, *, benchmark: str = "navigation", worlds: int = 0, episodes: int | None = None,
        progress: bool = True) -> dict:
    from tqdm import tqdm

    spec = benchmark_spec(benchmark, worlds)
    if spec.kind != "navigation":
        raise ValueError(f"--benchmark {benchmark}: localisation needs a navigation benchmark's map")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chosen = {name: [] for name in RULES}
    truth, per_episode = [], []
    for k in tqdm(range(spec.episodes if episodes is None else episodes), desc="localization", disable=not progress):
        rec = record_episode(spec, k, policy)
        picks = {name: replay(rec["distances"], **kw) for name, kw in RULES.items()}
        for name in RULES:
            chosen[name].append(picks[name])
        truth.append(rec["true"])
        distance_picture(out / f"distances_{k:03d}.png", rec, picks["reference"])
        per_episode.append({"episode": k, "world_seed": rec["world_seed"], "ticks": len(rec["true"]),
                            "nodes": len(rec["node_xy"]), **score(picks["reference"], rec["true"])})
    true = np.concatenate(truth)
    report = {"benchmark": benchmark, "worlds": worlds, "ticks": len(true),
              "rules": {name: {"navigator": RULES[name], **score(np.concatenate(chosen[name]), true)} for name in RULES},
              "episodes": per_episode}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.sim.localization", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="a checkpoint: training workdir, model directory or export")
    ap.add_argument("--out", required=True)
    ap.add_argument("--worlds", type=int, default=0, choices=range(WORLD_BLOCKS), metavar="BLOCK")
    ap.add_argument("--episodes", type=positive_int)
    ap.add_argument("--benchmark", default="navigation", choices=[n for n in BENCHMARKS if n.startswith("navigation")])
    args = ap.parse_args(argv)
    try:
        from nomad_jax.artifacts import check_output
        from nomad_jax.runtime.policy import Policy

        check_output(args.out, flag="--out", inputs=(args.policy,), overwrite=True)
        policy = Policy.from_checkpoint(args.policy)
        rep = run(policy, args.out, benchmark=args.benchmark, worlds=args.worlds, episodes=args.episodes)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"worlds": args.worlds, "ticks": rep["ticks"], "rules": rep["rules"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
