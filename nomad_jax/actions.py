"""The action unit chain, in one place.

    positions (T, 2)  --deltas-->  deltas (T, 2)  --normalize-->  [-1, 1]   (diffusion space)
    [-1, 1]  --unnormalize-->  deltas  --cumsum-->  positions  --x spacing-->  metres

"Dataset units" are metres / (metric_waypoint_spacing * waypoint_spacing): one unit is the average travel
between two consecutive training waypoints. Positions are in the robot frame at the current pose:
x forward, y left. Works on NumPy arrays (robot path, data pipeline; no JAX import) and on jax.Arrays.
"""

from __future__ import annotations

import numpy as np

from nomad_jax.config import ActionStats

DEFAULT_ACTION_STATS = ActionStats()


def _xp(x):
    if type(x).__module__.startswith("jax"):
        import jax.numpy as jnp

        return jnp
    return np


def positions_to_deltas(positions):
    """(..., T, 2) waypoints -> (..., T, 2) per-step deltas with a zero origin prepended (reference get_delta)."""
    xp = _xp(positions)
    zero = xp.zeros_like(positions[..., :1, :])
    return xp.diff(xp.concatenate([zero, positions], axis=-2), axis=-2)


def deltas_to_positions(deltas):
    """Inverse of `positions_to_deltas`: cumulative sum over time."""
    return _xp(deltas).cumsum(deltas, axis=-2)


def normalize_deltas(deltas, stats: ActionStats = DEFAULT_ACTION_STATS):
    """Min-max to [-1, 1]: 2 (d - min) / (max - min) - 1."""
    xp = _xp(deltas)
    lo, hi = xp.asarray(stats.min, deltas.dtype), xp.asarray(stats.max, deltas.dtype)
    return 2 * (deltas - lo) / (hi - lo) - 1


def unnormalize_deltas(normalized, stats: ActionStats = DEFAULT_ACTION_STATS):
    xp = _xp(normalized)
    lo, hi = xp.asarray(stats.min, normalized.dtype), xp.asarray(stats.max, normalized.dtype)
    return (normalized + 1) / 2 * (hi - lo) + lo


def positions_to_normalized(positions, stats: ActionStats = DEFAULT_ACTION_STATS):
    """Dataset-unit waypoints -> the diffusion target (the reference's normalize_data(get_delta(a)))."""
    return normalize_deltas(positions_to_deltas(positions), stats)


def normalized_to_positions(normalized, stats: ActionStats = DEFAULT_ACTION_STATS):
    """Diffusion output -> waypoints in dataset units (the reference's get_action)."""
    return deltas_to_positions(unnormalize_deltas(normalized, stats))


def to_metres(positions, metric_waypoint_spacing: float, waypoint_spacing: int = 1):
    """Dataset units -> metres."""
    return positions * (metric_waypoint_spacing * waypoint_spacing)


def from_metres(positions_m, metric_waypoint_spacing: float, waypoint_spacing: int = 1):
    """Metres -> dataset units."""
    return positions_m / (metric_waypoint_spacing * waypoint_spacing)


def to_robot_frame(points_world, origin_xy, origin_yaw):
    """World-frame points (..., 2) -> the frame at (origin_xy, origin_yaw): x forward, y left.

    local x = dx cos(yaw) + dy sin(yaw), local y = -dx sin(yaw) + dy cos(yaw) (the reference's p @ R(yaw)).
    """
    xp = _xp(points_world)
    d = points_world - origin_xy
    c, s = xp.cos(origin_yaw), xp.sin(origin_yaw)
    return xp.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)
