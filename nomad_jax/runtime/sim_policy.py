"""The robot runtime behind the simulator's policy interface (`nomad_jax.sim.policies.Policy`), so the
closed-loop benchmarks exercise exactly the code a robot runs.

- navigation: the task's topological map; each tick localise in a window around the last node
  (`TopoNavigator`), sample toward the subgoal, drive to the chosen waypoint; with `orient`, the route
  starts with a turn in place to the heading that sees the first subgoal closest (`runtime.orient`).
- exploration: `Explorer`: undirected samples while a topological graph grows online, a return to the
  frontier node when the surroundings are exhausted; the distance head watches the goal image, and once
  the predicted distance drops under `detect_threshold` the robot samples toward the goal instead.

`localize="oracle"` is a diagnostic that splits a navigation failure in two: the robot localises to the
window's map node nearest to its true position (the simulator's privileged node positions) and heads for
the node `subgoal_ahead` after it, so only the action head is the model's.
"""

from __future__ import annotations

import collections

import numpy as np

from nomad_jax.runtime.controller import PROFILES, RobotProfile, waypoint_to_command
from nomad_jax.runtime.exploration import ExplorationGraph, Explorer
from nomad_jax.runtime.orient import HeadingScan
from nomad_jax.runtime.policy import Policy
from nomad_jax.runtime.recovery import StuckRecovery
from nomad_jax.runtime.topomap import TopoNavigator, window_distances

LOCALIZERS = ("model", "oracle")
# Navigation heads for the node two past the reached one (the reference's navigate.py: the next one). With
# a node every second, the next node's view is nearly the robot's own; two ahead the goal-conditioned
# samples see which way the route goes: 10, 8 and 10 of 20 benchmark goals on blocks 0, 1 and 2 against
# 7, 6 and 6 for the same checkpoint (docs/results.md, session 18; docs/deviations.md row 39).
SIM_SUBGOAL_AHEAD = 2
# ... and does so every tick. The reference heads for the closest node itself until within
# `close_threshold` (3) predicted steps of it; a robot beside the route (views off by a metre) rarely is,
# so it drove back to a node it had passed. Heading ahead always: 43 of 80 navigation goals on blocks 0-3
# against 35 for the same checkpoint (docs/results.md, session 19; docs/deviations.md row 40).
SIM_CLOSE_THRESHOLD = None
# The stuck recovery frees robots pressed against a doorframe, but moved the totals within the episode
# noise (48 against 48 and 43 against 39 of 80 for two checkpoints; docs/results.md, session 20): optional.
SIM_RECOVERY = False
# Localised at the goal node, the robot stops (the reference's navigate.py and our ROS 2 node publish zero
# velocity once closest == goal); False: it drives on with the policy, which the data never taught to stop.
SIM_STOP_AT_GOAL = False
# A route can start with one turn in place to the heading that sees the subgoal closest (runtime.orient):
# away-facing starts gain, the others lose, the totals do not move (17 against 19 of 40 for run 34;
# docs/results.md, session 24): optional.
SIM_ORIENT = False


class NoMaDSimPolicy:
    def __init__(self, policy: Policy, profile: RobotProfile = PROFILES["sim"], radius: int = 4,
                 close_threshold: float | None = SIM_CLOSE_THRESHOLD, detect_threshold: float = 4.0,
                 localize: str = "model", subgoal_ahead: int = SIM_SUBGOAL_AHEAD, recovery: bool = SIM_RECOVERY,
                 goal_hold: int = 0, revisit: int = 0, stop_at_goal: bool = SIM_STOP_AT_GOAL,
                 orient: bool = SIM_ORIENT):
        if localize not in LOCALIZERS:
            raise ValueError(f"localize must be one of {LOCALIZERS}, got {localize!r}")
        self.policy, self.profile, self.localize = policy, profile, localize
        # the pose's displacement stands in for the base's odometry (runtime.recovery)
        self.recovery = StuckRecovery() if recovery else None
        self.radius, self.close, self.detect, self.ahead = radius, close_threshold, detect_threshold, subgoal_ahead
        self.goal_hold, self.revisit, self.stop_at_goal = goal_hold, revisit, stop_at_goal
        self.scan = HeadingScan(profile) if orient else None
        self._navigator(1), self._explorer()  # refuse a bad setting before any episode

    def settings(self) -> dict:
        """The deployment settings this policy runs with (recorded in benchmark reports)."""
        return {"radius": self.radius, "close_threshold": self.close, "subgoal_ahead": self.ahead,
                "detect_threshold": self.detect, "goal_hold": self.goal_hold, "revisit": self.revisit,
                "stop_at_goal": self.stop_at_goal, "localize": self.localize,
                "seed": self.policy.seed, "resample_noise": self.policy.resample_noise,
                "guidance": self.policy.guidance,
                "recovery": self.recovery is not None,
                "orient": self.scan is not None}

    def _navigator(self, num_nodes: int) -> TopoNavigator:
        return TopoNavigator(num_nodes, self.radius, self.close, ahead=self.ahead)

    def _explorer(self) -> Explorer:
        return Explorer(self.policy, ExplorationGraph(revisit=self.revisit), self.detect,
                        close_threshold=self.close, goal_hold=self.goal_hold)

    @classmethod
    def from_checkpoint(cls, path, resample_noise: bool = True, guidance: float = 1.0, seed: int = 0,
                        **kw) -> "NoMaDSimPolicy":
        """`resample_noise`, `guidance` and `seed` are the policy's own (`Policy`); `kw` the deployment's."""
        return cls(Policy.from_checkpoint(path, resample_noise=resample_noise, guidance=guidance, seed=seed), **kw)

    def reset(self, task) -> None:
        if self.localize == "oracle" and task.map_images and task.map_xy is None:
            raise ValueError("localize='oracle' needs the task's map node positions (Task.map_xy)")
        self.task, self.tick, self.localised_node = task, 0, None
        self.policy.reset(episode=task.seed)
        if self.recovery is not None:
            self.recovery.reset()
        if self.scan is not None:
            self.scan.reset()
        self.facing = self.scan is None
        self.nav = self._navigator(len(task.map_images)) if task.map_images else None
        self.explorer = None if task.map_images else self._explorer()
        self.modes = collections.Counter()

    def episode_stats(self) -> dict:
        """What the runtime did this episode (benchmark reports): stuck recoveries; exploration's ticks per
        mode, its graph's nodes and the loops it closed (edges beyond a tree's)."""
        out = {} if self.recovery is None else {"recoveries": self.recovery.recoveries}
        if self.scan is not None and self.nav is not None and self.scan.best_offset_rad is not None:
            out["orient_offset_deg"] = round(float(np.degrees(self.scan.best_offset_rad)), 1)
        if self.explorer is not None:
            g = self.explorer.graph
            edges = sum(len(e) for e in g.edges.values()) // 2
            out.update(modes=dict(sorted(self.modes.items())), graph_nodes=len(g), graph_loops=max(edges - len(g) + 1, 0))
        return out

    def act(self, frame: np.ndarray, pose) -> tuple[float, float]:
        self.tick += 1
        self.policy.observe(frame, self.tick * self.task.dt)
        if self.recovery is not None and self.recovery.active:
            return self.recovery.command(pose.xy, 0.0, 0.0, self.profile)
        if self.nav is not None and not self.facing:  # facing is True without a scan
            cmd = self.scan.route_command(self.policy, self.nav, self.task.map_images)
            if cmd is not None:
                return cmd
            # facing the route: it starts as from a standstill, this view its only context (not the turn's)
            self.facing = True
            self.policy.reset()
            self.policy.observe(frame, self.tick * self.task.dt)
        if self.nav is not None and self.localize == "oracle":
            out = self._toward_true_next_node(pose)
        elif self.nav is not None:
            out, _ = self.policy.navigate_map(self.nav, self.task.map_images)
        else:
            out, mode = self.explorer.tick(frame, self.task.goal_image)
            self.modes[mode] += 1
        if self.nav is not None:
            self.localised_node = self.nav.closest  # drawn in the benchmark's episode pictures
            if self.stop_at_goal and self.nav.at_goal:
                return 0.0, 0.0  # localised at the goal node: the reference and the ROS 2 node stop there
        v, w = waypoint_to_command(float(out.waypoint[0]), float(out.waypoint[1]), self.profile)
        return (v, w) if self.recovery is None else self.recovery.command(pose.xy, v, w, self.profile)

    def _toward_true_next_node(self, pose):
        """The window's node nearest to the true position becomes the localisation; sample toward the next."""
        nodes = self.nav.nodes()
        near = np.linalg.norm(self.task.map_xy[nodes.start:nodes.stop] - np.asarray(pose.xy), axis=1)
        self.nav.closest = nodes.start + int(np.argmin(near))
        c, _, d = window_distances(self.policy, self.nav, self.task.map_images)
        return self.policy.toward(c, d, self.nav.ahead_of_closest)
