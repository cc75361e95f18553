"""Getting out of contact: a turn in place when the robot asks to drive on but does not move.

A policy whose samples run past the edge of a doorframe or a pillar can command full speed into it tick
after tick: the base does not move, the view hardly changes and the next samples ask the same (in the
simulator, 300 ticks at v = max_v with the heading jittering within 0.1 rad). The view alone does not tell this from slow driving (small turns change a small image as much as
driving does), so the check reads the base's odometry: `window` ticks of commanded forward speed (at
least `drive_fraction` of the profile's `max_v`) with under `min_motion_m` of displacement. The robot
then turns in place at the profile's `max_w` for `turn_ticks` ticks (6 at 4 Hz and 1.2 rad/s: ~100 deg,
so one pressed head-on against a wall ends facing slightly away from it), toward the side the policy's
turns leaned to in the window (left on no lean), and on the same way if the previous turn left it where
it was. The reference deployment has none; the simulator runs it only when asked (`--recovery on`).
"""

from __future__ import annotations

import collections
import dataclasses
import logging

import numpy as np

from nomad_jax.config import check_positive
from nomad_jax.deployment import RobotProfile

log = logging.getLogger(__name__)


@dataclasses.dataclass
class StuckRecovery:
    window: int = 8  # ticks (2 s at 4 Hz)
    min_motion_m: float = 0.02
    drive_fraction: float = 0.5
    turn_ticks: int = 6

    def __post_init__(self):
        check_positive(self, "StuckRecovery.", integers=("window", "turn_ticks"))
        check_positive(self, "StuckRecovery.", numbers=("min_motion_m", "drive_fraction"))
        self.reset()

    def reset(self) -> None:
        self._history: collections.deque = collections.deque(maxlen=self.window + 1)
        self._turning, self._sign, self._last_xy, self._warned = 0, 1.0, None, False
        self.recoveries = 0  # events this episode (benchmark reports)

    @property
    def active(self) -> bool:
        """True while a recovery turn is under way: the caller sends `command`'s turn, not its policy's."""
        return self._turning > 0

    def command(self, xy, v: float, w: float, profile: RobotProfile) -> tuple[float, float]:
        """The (v m/s, omega rad/s) to send, given the policy's command (v, w) and the odometry position
        `xy` (m, any fixed frame) at this tick."""
        xy = np.asarray(xy, np.float64)
        if xy.shape != (2,) or not np.isfinite(xy).all():  # no position this tick: no evidence of being stuck
            if not self._warned:
                log.warning("odometry position %s is not two finite numbers: the stuck recovery waits for a "
                            "valid one (the policy's commands pass through)", xy.tolist())
                self._warned = True
            if self._turning:  # a turn under way needs no position
                self._turning -= 1
                return 0.0, self._sign * profile.max_w
            self._history.clear()
            return v, w
        if self._turning:
            self._turning -= 1
            return 0.0, self._sign * profile.max_w
        self._history.append((xy, float(v), float(w)))
        h = self._history
        if (len(h) < h.maxlen or any(c < self.drive_fraction * profile.max_v for _, c, _ in h)
                or np.linalg.norm(h[-1][0] - h[0][0]) >= self.min_motion_m):
            return v, w
        if self._last_xy is None or np.linalg.norm(xy - self._last_xy) >= 5 * self.min_motion_m:
            self._sign = -1.0 if sum(t for *_, t in h) < 0 else 1.0  # else the same way on
        self._last_xy, self.recoveries = xy, self.recoveries + 1
        self._history.clear()
        self._turning = self.turn_ticks - 1
        return 0.0, self._sign * profile.max_w
