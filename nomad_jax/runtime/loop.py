"""`RobotLoop`: one tick of a deployed policy, camera frames in, a waypoint and a velocity command out.
The ROS 2 node and the simulator's adapter only wrap it, so what the benchmarks score is what a robot runs.

Each episode (`start`) is one of
- navigation along a topological map (its images, goal last): localise in a window around the last node
  (`TopoNavigator`), sample toward the node `subgoal_ahead` past it, drive to the chosen waypoint; with
  `orient`, a turn in place first to the heading that sees the first subgoal closest (`runtime.orient`);
  with `stop_at_goal`, zero velocity while localised at the goal node;
- goal search (a goal image, no map): `Explorer`, an exploration graph grown online, a return to its
  frontier when the surroundings are exhausted, and samples toward the goal once the distance head puts
  it within `detect_threshold`;
- undirected exploration (neither): the goal-masked samples alone (the reference's explore.py).
With `recovery`, a base that does not move while commanded forward turns in place (`runtime.recovery`;
it reads the odometry position given to `tick`).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
from typing import Callable

import numpy as np

from nomad_jax.deployment import DeploymentConfig
from nomad_jax.runtime.controller import waypoint_to_command
from nomad_jax.runtime.exploration import ExplorationGraph, Explorer
from nomad_jax.runtime.orient import HeadingScan
from nomad_jax.runtime.policy import PolicyOutput
from nomad_jax.runtime.recovery import StuckRecovery
from nomad_jax.runtime.remote import PolicyUnavailable
from nomad_jax.runtime.topomap import TopoNavigator, window_distances

log = logging.getLogger(__name__)

# A localiser other than the model's (a diagnostic): the window's map nodes in, the map node to take as
# the robot's position out.
Localizer = Callable[[range], int]


@dataclasses.dataclass
class Command:
    """One tick's result. `v` m/s and `w` rad/s are what to send to the base."""

    v: float
    w: float
    mode: str  # navigate | explore | goal | frontier | orient | recovery | fault (a non-finite output: stopped)
    #            | unavailable (a policy server gave no answer in the tick: stopped)
    output: PolicyOutput | None = None  # the policy's samples (None on a turn the loop commands itself)
    reached: bool = False  # navigation: localised at the goal node

    @property
    def waypoint(self) -> np.ndarray | None:
        """(2,) m in the robot frame, the waypoint the command drives to."""
        return None if self.output is None else self.output.waypoint


class RobotLoop:
    def __init__(self, policy, deployment: DeploymentConfig | None = None, localizer: Localizer | None = None):
        """`policy`: a `Policy`; `deployment`: its settings (default: the checkpoint's, `policy.deployment`);
        `localizer`: replaces the model's localisation on a map (the simulator's oracle diagnostic)."""
        self.policy = policy
        self.deployment = d = policy.deployment if deployment is None else deployment
        self.profile, self.localizer = d.profile, localizer
        self.recovery = StuckRecovery() if d.recovery else None
        self.scan = HeadingScan(d.profile) if d.orient else None
        self.start()

    def _navigator(self, num_nodes: int) -> TopoNavigator:
        d = self.deployment
        return TopoNavigator(num_nodes, d.radius, d.close_threshold, ahead=d.subgoal_ahead)

    def start(self, map_images=None, goal_image=None, episode: int | None = None) -> None:
        """A new episode: navigate `map_images` (goal last), search for `goal_image`, or explore.
        `episode` seeds the policy's noise (`Policy.reset`)."""
        d = self.deployment
        self.map = None if map_images is None else list(map_images)  # a list of frames or an (N, H, W, 3) array
        if self.map is not None and not self.map:
            raise ValueError("map_images is empty: a topological map needs at least one node (the goal, last); "
                             "pass None to explore")
        self.goal = None if goal_image is None or self.map else goal_image
        self.policy.reset(episode=episode)
        if self.recovery is not None:
            self.recovery.reset()
        if self.scan is not None:
            self.scan.reset()
        self.nav = self._navigator(len(self.map)) if self.map else None
        self.explorer = None if self.goal is None else Explorer(
            self.policy, ExplorationGraph(revisit=d.revisit), d.detect_threshold,
            close_threshold=d.close_threshold, goal_hold=d.goal_hold)
        self.facing = self.scan is None or self.nav is None
        self.frame, self.t = None, None
        self.modes: collections.Counter = collections.Counter()
        self.faults = 0  # ticks stopped for a non-finite policy output this episode
        self.unanswered = 0  # ticks stopped because a policy server did not answer in time

    def observe(self, frame: np.ndarray, t: float | None = None) -> None:
        """A camera frame taken at time t (s; the policy's context spacing apart when None)."""
        self.policy.observe(frame, t)
        self.frame, self.t = frame, self.policy.time

    @property
    def localised_node(self) -> int | None:
        """The map node the robot last localised to (navigation), else None."""
        return None if self.nav is None else self.nav.closest

    def tick(self, odometry_xy=None) -> Command:
        """One control tick on the frames observed so far. `odometry_xy`: the base's position (m, any
        fixed frame), needed with `recovery`."""
        if self.frame is None:
            raise RuntimeError("no camera frame observed yet")
        if self.recovery is not None and odometry_xy is None:
            raise ValueError("deployment.recovery needs the base's odometry position at every tick")
        try:
            cmd = self._tick()
        except FloatingPointError as e:  # a non-finite output or scan distance (`_command`, the scan)
            cmd = self._fault(str(e))
        except PolicyUnavailable as e:  # a policy server that did not answer in the tick: stop, never a stale action
            cmd = self._unavailable(str(e))
        self.modes[cmd.mode] += 1
        if self.recovery is not None:
            v, w = self.recovery.command(odometry_xy, cmd.v, cmd.w, self.profile)
            if (v, w) != (cmd.v, cmd.w):
                cmd = Command(v, w, "recovery", cmd.output, cmd.reached)
        return cmd

    def _tick(self) -> Command:
        p = self.policy
        if self.recovery is not None and self.recovery.active:
            return Command(0.0, 0.0, "recovery")  # the recovery's turn replaces it
        if not self.facing:
            try:
                turn = self.scan.route_command(p, self.nav, self.map)
            except ValueError as e:  # the scan's distance was not finite
                raise FloatingPointError(str(e)) from None
            if turn is not None:
                return Command(*turn, "orient")
            # facing the route: it starts as from a standstill, this view its only context (not the turn's)
            self.facing = True
            p.reset()
            p.observe(self.frame, self.t)
        if self.nav is None:
            if self.explorer is None:
                out, mode = p.explore(), "explore"
            else:
                out, mode = self.explorer.tick(self.frame, self.goal)
            return self._command(out, mode)
        if self.localizer is not None:
            self.nav.closest = self.localizer(self.nav.nodes())
            c, _, d = window_distances(p, self.nav, self.map)
            out = p.toward(c, d, self.nav.ahead_of_closest)
        else:
            out, _ = p.navigate_map(self.nav, self.map)
        return self._command(out, "navigate", self.nav.at_goal)

    def _unavailable(self, why: str) -> Command:
        """The stop command, for a tick the policy server did not answer; warned when the link is lost."""
        if not self.unanswered:
            log.warning("%s: sending the stop command until it answers again", why)
        self.unanswered += 1
        return Command(0.0, 0.0, "unavailable")

    def _fault(self, why: str) -> Command:
        """The stop command, for an output that must not drive the base; warned once per episode."""
        if not self.faults:
            log.warning("%s: sending the stop command (warned once per episode; a damaged or diverged model?)", why)
        self.faults += 1
        return Command(0.0, 0.0, "fault")

    def _command(self, out: PolicyOutput, mode: str, reached: bool = False) -> Command:
        """What the policy's output commands: a non-finite one never drives (FloatingPointError, a fault);
        localised at the goal with `stop_at_goal`, the stop; else the controller's (v, w) to its waypoint."""
        if not (np.isfinite(out.trajectories).all() and (out.distances is None or np.isfinite(out.distances).all())):
            raise FloatingPointError("the policy's trajectories or distances are not finite (NaN or inf)")
        if reached and self.deployment.stop_at_goal:
            return Command(0.0, 0.0, mode, out, reached)
        v, w = waypoint_to_command(float(out.waypoint[0]), float(out.waypoint[1]), self.profile)
        return Command(v, w, mode, out, reached)

    def stats(self) -> dict:
        """What the loop did this episode: stuck recoveries; the heading the orient scan chose; exploration's
        ticks per mode, its graph's nodes and the loops it closed (edges beyond a tree's)."""
        out = {} if self.recovery is None else {"recoveries": self.recovery.recoveries}
        if self.faults:
            out["fault_ticks"] = self.faults
        if self.scan is not None and self.nav is not None and self.scan.best_offset_rad is not None:
            out["orient_offset_deg"] = round(float(np.degrees(self.scan.best_offset_rad)), 1)
        if self.explorer is not None:
            g = self.explorer.graph
            edges = sum(len(e) for e in g.edges.values()) // 2
            out.update(modes=dict(sorted(self.modes.items())), graph_nodes=len(g),
                       graph_loops=max(edges - len(g) + 1, 0))
        return out
