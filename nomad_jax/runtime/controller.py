"""Waypoint -> (v, omega): the reference deployment's controller, within a robot profile's limits, and
which waypoint of a sampled trajectory it drives to."""

from __future__ import annotations

import logging
import math

import numpy as np

from nomad_jax.deployment import RobotProfile

log = logging.getLogger(__name__)

WAYPOINT_INDEX = 2  # the reference deployment's `--waypoint`: the third predicted waypoint
NUM_SAMPLES = 8  # the reference deployment's `num_samples`: trajectories sampled per tick
MIN_WAYPOINT_M = 0.05  # a waypoint nearer than this says "turn in place", not "stop" (choose_waypoint)


def waypoint_to_command(dx: float, dy: float, profile: RobotProfile = RobotProfile()) -> tuple[float, float]:
    """A waypoint (dx, dy) m in the robot frame -> (v m/s, omega rad/s) reaching it in one period, clipped.

    The reference `pd_controller.py`: v = dx / DT, omega = atan(dy / dx) / DT; a waypoint straight
    sideways turns in place at pi / (2 DT); v is clipped to [0, max_v], omega to [-max_w, max_w].
    Here omega = atan2(dy, dx) / DT: the same for a waypoint ahead or sideways, and for one behind the
    robot a turn toward it, where the reference's atan turns away from it (docs/deviations.md).
    A non-finite waypoint (NaN or inf from a broken model) gives the stop command (0, 0) and a logged
    warning: a raised error would end a control loop and leave many bases driving on their last command.
    """
    if not (math.isfinite(dx) and math.isfinite(dy)):
        log.warning("non-finite waypoint (%s, %s): sending the stop command", dx, dy)
        return 0.0, 0.0
    dt = profile.dt
    if abs(dx) < 1e-8 and abs(dy) < 1e-8:
        v, w = 0.0, 0.0
    else:
        v, w = dx / dt, math.atan2(dy, dx) / dt
    return min(max(v, 0.0), profile.max_v), min(max(w, -profile.max_w), profile.max_w)


def choose_waypoint(trajectory: np.ndarray, index: int, min_distance: float = 0.0) -> np.ndarray:
    """The waypoint (2,) of a trajectory (L, 2) m to drive to: `trajectory[index]` (the reference's 2),
    or, when that lies within `min_distance` m of the robot, the first later one beyond it (the last if
    none is). A trajectory that turns in place first (what the data shows where the way on is behind
    the robot) moves its early waypoints by millimetres, which the controller reads as "stop"; its later
    waypoints say which way to turn (docs/deviations.md)."""
    far = np.flatnonzero(np.linalg.norm(trajectory[index:], axis=-1) >= min_distance)
    return trajectory[index + int(far[0])] if len(far) else trajectory[-1]
