"""The expert: A* on the known floor plan (clearance-weighted) and a pure-pursuit path follower."""

from __future__ import annotations

import dataclasses
import heapq
import math

import numpy as np
from scipy import ndimage

from nomad_jax.deployment import PROFILES
from nomad_jax.sim.layout import Layout, occupancy
from nomad_jax.sim.world import ROBOT_RADIUS, SUBSTEPS, Pose, advance

RES = 0.1


class Planner:
    """Shortest clearance-aware paths between world points."""

    def __init__(self, layout: Layout, margin: float = 0.2):
        free, self.origin = occupancy(layout, RES)
        self.clearance = ndimage.distance_transform_edt(free) * RES
        self.ok = self.clearance > ROBOT_RADIUS + margin

    def cell(self, xy) -> tuple[int, int]:
        c = np.round((np.asarray(xy) - self.origin) / RES).astype(int)
        return int(np.clip(c[1], 0, self.ok.shape[0] - 1)), int(np.clip(c[0], 0, self.ok.shape[1] - 1))

    def point(self, rc) -> np.ndarray:
        return self.origin + np.array([rc[1], rc[0]]) * RES

    def nearest_ok(self, rc) -> tuple[int, int]:
        if self.ok[rc]:
            return rc
        rows, cols = np.nonzero(self.ok)
        i = np.argmin((rows - rc[0]) ** 2 + (cols - rc[1]) ** 2)
        return int(rows[i]), int(cols[i])

    def random_free_point(self, rng: np.random.Generator, min_clearance: float = 0.5) -> np.ndarray:
        rows, cols = np.nonzero(self.clearance > min_clearance)
        i = rng.integers(len(rows))
        return self.point((rows[i], cols[i]))

    def plan(self, start, goal) -> np.ndarray | None:
        """(K, 2) world points from start to goal, or None if unreachable."""
        s, g = self.nearest_ok(self.cell(start)), self.nearest_ok(self.cell(goal))
        cost = 1.0 + 0.5 / np.maximum(self.clearance, 0.05)
        h, w = self.ok.shape
        dist = {s: 0.0}
        prev = {}
        pq = [(0.0, s)]
        steps = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0),
                 (-1, -1, 1.414), (-1, 1, 1.414), (1, -1, 1.414), (1, 1, 1.414)]
        while pq:
            _, u = heapq.heappop(pq)
            if u == g:
                break
            du = dist[u]
            for dr, dc, l in steps:
                v = (u[0] + dr, u[1] + dc)
                if not (0 <= v[0] < h and 0 <= v[1] < w and self.ok[v]):
                    continue
                nd = du + l * cost[v]
                if nd < dist.get(v, math.inf):
                    dist[v], prev[v] = nd, u
                    heapq.heappush(pq, (nd + math.hypot(v[0] - g[0], v[1] - g[1]), v))
        if g not in dist:
            return None
        path = [g]
        while path[-1] != s:
            path.append(prev[path[-1]])
        pts = np.array([self.point(c) for c in reversed(path)])
        return np.concatenate([np.asarray(start, float)[None], pts[1:-1:3], np.asarray(goal, float)[None]])

    def path_length(self, start, goal) -> float:
        p = self.plan(start, goal)
        return math.inf if p is None else float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


@dataclasses.dataclass
class PathFollower:
    """Pure pursuit: steer toward the path point `lookahead` ahead; slow down for sharp turns.

    min_v (m/s): the forward speed kept however sharp the turn. 0 turns in place when the path is behind;
    above 0 the follower arcs round, so that the positions alone (NoMaD's actions carry no heading) show
    which way it turns.
    """

    path: np.ndarray
    max_v: float = PROFILES["sim"].max_v  # m/s, the simulator robot's limits
    max_omega: float = PROFILES["sim"].max_w
    min_v: float = 0.0
    lookahead: float = 0.3
    noise: float = 0.0
    rng: np.random.Generator | None = None
    _i: int = 0

    def done(self, pose: Pose, tol: float = 0.2) -> bool:
        return bool(np.linalg.norm(self.path[-1] - pose.xy) < tol)

    def command(self, pose: Pose) -> tuple[float, float]:
        d = np.linalg.norm(self.path - pose.xy, axis=1)
        self._i = max(self._i, int(np.argmin(d[self._i:]) + self._i))
        j = self._i
        while j < len(self.path) - 1 and np.linalg.norm(self.path[j] - pose.xy) < self.lookahead:
            j += 1
        target = self.path[j]
        err = math.atan2(target[1] - pose.y, target[0] - pose.x) - pose.yaw
        err = (err + math.pi) % (2 * math.pi) - math.pi
        omega = 2.5 * err + (self.rng.normal(0, self.noise) if self.rng is not None and self.noise else 0.0)
        v = max(self.min_v, self.max_v * max(0.0, math.cos(err)) ** 2)
        if j == len(self.path) - 1:
            v = min(v, 1.5 * float(np.linalg.norm(target - pose.xy)) + 0.05)
        return float(v), float(np.clip(omega, -self.max_omega, self.max_omega))

    def rollout(self, pose: Pose, ticks: int, dt: float) -> np.ndarray:
        """(ticks, 2) world positions this follower would reach from `pose`, one per control period of dt s,
        without noise or walls (kinematics only); the follower itself does not advance."""
        f = dataclasses.replace(self, noise=0.0, rng=None)
        out = []
        for _ in range(ticks):
            v, w = f.command(pose)
            for _ in range(SUBSTEPS):
                pose = advance(pose, v, w, dt / SUBSTEPS)
            out.append(pose.xy)
        return np.array(out)
