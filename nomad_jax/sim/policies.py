"""The interface between the closed-loop benchmarks and a policy, and the built-in reference policies.

A policy sees what a robot sees (camera frame, odometry pose) plus the task (goal image or topological
map); `expert` additionally reads the privileged floor plan. The robot runtime implements the same
interface for trained checkpoints.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import numpy as np

from nomad_jax.actions import to_robot_frame
from nomad_jax.config import ModelConfig
from nomad_jax.deployment import PROFILES
from nomad_jax.runtime.controller import MIN_WAYPOINT_M, WAYPOINT_INDEX, choose_waypoint, waypoint_to_command
from nomad_jax.sim.layout import Layout
from nomad_jax.sim.planner import PathFollower, Planner
from nomad_jax.sim.world import Pose


@dataclasses.dataclass
class Task:
    kind: str  # "navigation" | "exploration"
    goal_image: np.ndarray  # uint8 (H, W, 3): the goal view (navigation: the last map node)
    map_images: list[np.ndarray]  # navigation: topological map nodes, start to goal; exploration: []
    dt: float  # control period, s
    # Privileged, for the expert and for scoring only:
    layout: Layout | None = None
    goal_xy: np.ndarray | None = None
    map_xy: np.ndarray | None = None  # navigation: (N, 2) m, world frame: where each map node was taken
    # The episode's own seed (the benchmarks: its world's): a policy that draws random numbers draws an
    # episode's from its own seed and this one, so each episode replays alone and two policies compared
    # on a benchmark meet the same draws episode by episode, whatever the episodes before them did.
    seed: int = 0


class Policy(Protocol):
    """A policy may also expose `localised_node` (int or None): the map node it localised to on its
    last tick, which the benchmark's episode pictures draw."""

    def reset(self, task: Task) -> None: ...

    def act(self, frame: np.ndarray, pose: Pose) -> tuple[float, float]:
        """One control tick: (v m/s, omega rad/s)."""
        ...


class ExpertPolicy:
    """Plans on the known map to the goal and follows the path without noise."""

    def __init__(self, max_v: float = PROFILES["sim"].max_v):
        self.max_v, self.follower = max_v, None

    def reset(self, task: Task) -> None:
        self.task, self.follower, self.planner = task, None, Planner(task.layout)

    def follow(self, pose: Pose) -> PathFollower | None:
        """The follower of the path to the goal, planned on the first tick; None while it is unreachable."""
        if self.follower is None:
            path = self.planner.plan(pose.xy, self.task.goal_xy)
            self.follower = None if path is None else PathFollower(path, max_v=self.max_v)
        return self.follower

    def act(self, frame, pose: Pose) -> tuple[float, float]:
        follower = self.follow(pose)
        return (0.0, 0.5) if follower is None else follower.command(pose)


class WaypointOraclePolicy(ExpertPolicy):
    """The expert's own next `horizon` positions, as the trajectory a model would predict (metres, robot
    frame), driven through the robot runtime's waypoint choice and controller: what a model that
    predicted the expert's future exactly would score, the ceiling the deployment side allows."""

    def __init__(self, max_v: float = PROFILES["sim"].max_v, horizon: int = ModelConfig.len_traj_pred,
                 waypoint_index: int = WAYPOINT_INDEX, min_waypoint_m: float = MIN_WAYPOINT_M):
        super().__init__(max_v)
        self.horizon, self.index, self.min_waypoint = horizon, waypoint_index, min_waypoint_m

    def act(self, frame, pose: Pose) -> tuple[float, float]:
        follower = self.follow(pose)
        if follower is None:
            return 0.0, 0.0
        future = to_robot_frame(follower.rollout(pose, self.horizon, self.task.dt), pose.xy, pose.yaw)
        follower.command(pose)  # advances its progress along the path
        wp = choose_waypoint(future, self.index, self.min_waypoint)
        return waypoint_to_command(float(wp[0]), float(wp[1]), PROFILES["sim"])


class RandomWalkPolicy:
    """Drives straight at a random speed and turns by a random amount every couple of seconds."""

    def __init__(self, seed: int = 0, max_v: float = PROFILES["sim"].max_v):
        self.seed, self.max_v, self.rng = seed, max_v, np.random.default_rng(seed)

    def reset(self, task: Task) -> None:
        self.rng = np.random.default_rng([self.seed, task.seed])
        self.left, self.cmd = 0, (0.0, 0.0)

    def act(self, frame, pose: Pose) -> tuple[float, float]:
        if self.left <= 0:
            self.left = int(self.rng.integers(4, 12))
            self.cmd = (float(self.rng.uniform(0.1, self.max_v)), float(self.rng.uniform(-math.pi / 4, math.pi / 4)))
        self.left -= 1
        return self.cmd


def builtin_policy(name: str, seed: int = 0):
    if name == "expert":
        return ExpertPolicy()
    if name == "random":
        return RandomWalkPolicy(seed)
    if name == "oracle":
        return WaypointOraclePolicy()
    raise KeyError(name)
