"""Waypoint -> (v, omega): the reference deployment's controller, within a robot profile's limits."""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class RobotProfile:
    """Limits and rates of a robot. `locobot` is the reference deployment (robot.yaml)."""

    max_v: float = 0.2  # m/s
    max_w: float = 0.4  # rad/s
    rate: float = 4.0  # policy ticks per second (the reference's DT = 1 / rate)


PROFILES = {"locobot": RobotProfile(), "sim": RobotProfile(max_v=0.4, max_w=1.2, rate=4.0)}


def waypoint_to_command(dx: float, dy: float, profile: RobotProfile = RobotProfile()) -> tuple[float, float]:
    """A waypoint (dx, dy) m in the robot frame -> (v m/s, omega rad/s) reaching it in one period, clipped.

    The reference `pd_controller.py`: v = dx / DT, omega = atan(dy / dx) / DT; a waypoint straight
    sideways turns in place at pi / (2 DT); v is clipped to [0, max_v], omega to [-max_w, max_w].
    """
    dt = 1.0 / profile.rate
    if abs(dx) < 1e-8 and abs(dy) < 1e-8:
        v, w = 0.0, 0.0
    elif abs(dx) < 1e-8:
        v, w = 0.0, math.copysign(math.pi / (2 * dt), dy)
    else:
        v, w = dx / dt, math.atan(dy / dx) / dt
    return min(max(v, 0.0), profile.max_v), min(max(w, -profile.max_w), profile.max_w)
