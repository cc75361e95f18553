"""Facing the route before following it: one turn in place at a route's start, then back to the heading
from which the distance head saw the subgoal closest.

A robot put down facing away from its route sees none of the map's views, and the goal-conditioned
samples rarely turn it round (in the simulator's navigation benchmark 8 of 20 starts face more than 90
deg off the route). The distance head already knows which way the route goes: over a full turn, the
heading with the smallest predicted distance to the subgoal node lies within 45 deg of the route's for
most starts.
So the scan turns once at the profile's `max_w` in `ticks_per_turn` equal steps, recording that distance
at each heading, then turns the shorter way back to the best one, counting ticks at the same rate (the
base's commanded turn rate stands in for odometry; a few degrees off is harmless at a start). The
reference deployment has none, and neither preset turns it on (`deployment.orient`, `--orient on`): on
the benchmark it saves some away-facing starts and loses others, without moving the totals
(docs/results.md, "Where it fails").
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nomad_jax.deployment import RobotProfile
from nomad_jax.runtime.topomap import TopoNavigator, window_distances


def ticks_per_turn(profile: RobotProfile) -> int:
    """Ticks for a full turn in place at no more than `profile.max_w`."""
    return math.ceil(2 * math.pi * profile.rate / profile.max_w)


@dataclasses.dataclass
class HeadingScan:
    """The scan's state over ticks: `command(distance)` takes the predicted distance from this tick's
    view to the subgoal and returns the (v m/s, omega rad/s) to send, or None once the robot faces the
    best heading (the caller then drives with its policy)."""

    profile: RobotProfile

    def __post_init__(self):
        self.n = ticks_per_turn(self.profile)
        self.w = 2 * math.pi * self.profile.rate / self.n  # rad/s: n ticks make exactly one turn
        self.reset()

    def reset(self) -> None:
        self.scores: list[float] = []
        self._back, self._sign = 0, 1.0
        self.best_offset_rad: float | None = None  # the chosen heading from the start's, (-pi, pi], left > 0

    @property
    def scanning(self) -> bool:
        """True during the first turn, the ticks that need a distance."""
        return self.best_offset_rad is None

    @property
    def done(self) -> bool:
        return self.best_offset_rad is not None and self._back == 0

    def command(self, distance: float | None) -> tuple[float, float] | None:
        """`distance`: predicted steps from this tick's view to the subgoal (read during the turn only;
        None afterwards)."""
        if self.done:
            return None
        if self.scanning:
            if distance is None or not math.isfinite(distance):
                raise ValueError(f"the heading scan needs a finite predicted distance each turning tick, got {distance}")
            self.scores.append(float(distance))
            if len(self.scores) < self.n:
                return 0.0, self.w
            best = int(np.argmin(self.scores))  # views were taken at best * (2 pi / n) left of the start
            self.best_offset_rad = (best if best <= self.n / 2 else best - self.n) * 2 * math.pi / self.n
            # the last command completes the turn; then the shorter way to the best heading
            self._back, self._sign = (best, 1.0) if best <= self.n - best else (self.n - best, -1.0)
            return 0.0, self.w
        self._back -= 1
        return 0.0, self._sign * self.w

    def route_command(self, policy, navigator: TopoNavigator, images) -> tuple[float, float] | None:
        """One tick at a route's start (`Policy`, its `TopoNavigator` and the map's images): while
        turning, the distance from this view to the navigator's first subgoal; None once done."""
        d = None
        if self.scanning:
            _, _, dists = window_distances(policy, navigator, images)
            d = float(dists[navigator.ahead_of_closest])
        return self.command(d)
