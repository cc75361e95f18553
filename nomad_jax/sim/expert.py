"""Expert driving for data collection: tours through random points of a floor with the known-map planner,
with per-episode speed and steering noise so the data covers a spread of behaviours."""

from __future__ import annotations

import math

import numpy as np

from nomad_jax.camera import CAMERA
from nomad_jax.sim.layout import make_layout
from nomad_jax.sim.planner import PathFollower, Planner
from nomad_jax.sim.world import Pose, World

CRUISE_SPEED = (0.3, 0.5)  # m/s: each episode's speed is drawn uniformly from this range
STEERING_NOISE = (0.05, 0.3)  # rad/s: each episode's steering noise std, drawn uniformly from this range


def drive_style(rng: np.random.Generator) -> tuple[float, float]:
    """(cruising speed m/s, steering noise rad/s) of one recorded drive, drawn from `rng` in that order."""
    return float(rng.uniform(*CRUISE_SPEED)), float(rng.uniform(*STEERING_NOISE))


def check_turn_speed(turn_speed: float) -> None:
    """`--turn-speed` (m/s, `PathFollower.min_v`) must stay within 0 ... the slowest cruising speed."""
    if not 0.0 <= turn_speed <= CRUISE_SPEED[0]:
        raise ValueError(f"--turn-speed {turn_speed} m/s: must be within 0 ... {CRUISE_SPEED[0]} (the expert's "
                         "slowest cruising speed)")


def expert_tour(world: World, planner: Planner, rng: np.random.Generator, turn_speed: float = 0.0,
                first_goal=None):
    """The expert's tour from the world's pose: to `first_goal` if given (nothing, if it cannot be
    planned), then on through random free points, at a cruising speed and steering noise drawn once
    (`drive_style`); `turn_speed` (m/s) is the forward speed kept in sharp turns (`PathFollower.min_v`).
    Yields before each command (the world's pose is the one it is computed from) and applies it when
    resumed; it never ends by itself."""
    speed, noise = drive_style(rng)
    follower, target = None, first_goal
    while True:
        if follower is None or follower.done(world.pose):
            path = planner.plan(world.pose.xy, planner.random_free_point(rng) if target is None else target)
            if path is None and target is not None:
                return
            target = None
            follower = None if path is None else PathFollower(path, max_v=speed, noise=noise, rng=rng,
                                                              min_v=turn_speed)
            if follower is None:
                continue
        pose = world.pose
        yield
        world.step(*follower.command(pose))


def expert_episode(world_seed: int, episode_seed: int, num_frames: int, image_size=CAMERA.image_size,
                   rows: int = 2, cols: int = 3, turn_speed: float = 0.0) -> dict:
    """Drives `num_frames` control ticks (4 Hz) through a tour of random goals in world `world_seed`;
    `turn_speed` (m/s) is the forward speed kept in sharp turns (`PathFollower.min_v`; 0: in place).

    Returns {frames: [uint8 (H, W, 3)], position (N, 2), yaw (N,), collisions, world_seed}. One frame and
    one exact pose per tick, before the tick's command is applied.
    """
    rng = np.random.default_rng([episode_seed, world_seed])
    layout = make_layout(world_seed, rows, cols)
    world, planner = World(layout, image_size), Planner(layout)
    try:
        start = planner.random_free_point(rng)
        world.set_pose(Pose(float(start[0]), float(start[1]), float(rng.uniform(-math.pi, math.pi))))
        frames, pos, yaw = [], [], []
        for _ in expert_tour(world, planner, rng, turn_speed):
            if len(frames) == num_frames:
                break
            frames.append(world.render())
            pos.append(world.pose.xy)
            yaw.append(world.pose.yaw)
        return {"frames": frames, "position": np.array(pos), "yaw": np.array(yaw),
                "collisions": world.collisions, "world_seed": world_seed}
    finally:
        world.close()
