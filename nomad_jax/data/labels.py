"""Training labels and the reference sampler's index, as pure NumPy functions.

Shared by the tf.data pipeline, the evaluators and the robot tools, so a label means the same thing
everywhere (reference `ViNT_Dataset`, reference-nomad.md section 4.3).
"""

from __future__ import annotations

import numpy as np

from nomad_jax.actions import positions_to_normalized, to_robot_frame
from nomad_jax.config import ActionStats


def compute_labels(positions, yaws, time: int, goal_time: int, goal_is_negative: bool, *,
                   metric_waypoint_spacing: float, waypoint_spacing: int = 1, len_traj_pred: int = 8,
                   max_goal_distance: int = 20, action_distance_range: tuple[int, int] = (3, 20),
                   action_stats: ActionStats | None = None, stop_at_goal: bool = False) -> dict[str, np.ndarray]:
    """Labels of one sample at `time` of a trajectory with world poses `positions` (N, 2) m, `yaws` (N,) rad.

    Returns
      actions (len_traj_pred, 2) float32: the next waypoints in the robot frame at `time` (x forward,
        y left), in dataset units (metres / (metric_waypoint_spacing * waypoint_spacing));
      normalized_deltas (len_traj_pred, 2) float32: their per-step deltas min-max scaled to [-1, 1];
      distance int: (goal_time - time) // waypoint_spacing, or max_goal_distance for a negative goal;
      action_mask bool: action_distance_range[0] < distance < action_distance_range[1] and not negative;
      goal_pos (2,) float32: the goal's position in the robot frame, dataset units (visualisation only;
        for negatives it is, as in the reference, the current trajectory's pose at that time, meaningless);
      goal_actions, goal_normalized_deltas, goal_action_mask: what a sample learns with its goal *shown*.
        The reference's (`stop_at_goal=False`): the same as above. With `stop_at_goal`, a positive goal
        d < len_traj_pred steps ahead holds its position from waypoint d on (the robot stops at the goal,
        where the trajectory's own future drives past it), and the mask drops the lower bound of
        `action_distance_range` (which exists because those near goals' actions ran past them); see
        docs/deviations.md. A goal-hidden sample always learns the trajectory's own future.
    """
    positions = np.asarray(positions, np.float64)
    yaws = np.asarray(yaws, np.float64).reshape(-1)
    n, w = len(positions), waypoint_spacing
    pos = positions[time: time + len_traj_pred * w + 1: w]
    yaw = yaws[time: time + len_traj_pred * w + 1: w]
    if len(pos) < len_traj_pred + 1:  # repeat the last pose (the index bounds make this rare)
        pad = len_traj_pred + 1 - len(pos)
        pos = np.concatenate([pos, np.repeat(pos[-1:], pad, axis=0)])
        yaw = np.concatenate([yaw, np.repeat(yaw[-1:], pad)])
    scale = metric_waypoint_spacing * w
    actions = to_robot_frame(pos, pos[0], yaw[0])[1:] / scale
    goal_pos = to_robot_frame(positions[min(goal_time, n - 1)], pos[0], yaw[0]) / scale
    distance = max_goal_distance if goal_is_negative else (goal_time - time) // w
    lo, hi = action_distance_range
    mask = lo < distance < hi and not goal_is_negative
    goal_actions, shown_mask = actions, mask  # what a goal-shown sample learns
    if stop_at_goal and not goal_is_negative:
        if 1 <= distance < len_traj_pred:
            goal_actions = actions.copy()
            goal_actions[distance:] = actions[distance - 1]  # waypoint `distance` is the goal
        shown_mask = 0 < distance < hi
    stats = action_stats or ActionStats()
    return {
        "actions": actions.astype(np.float32),
        "normalized_deltas": positions_to_normalized(actions, stats).astype(np.float32),
        "distance": int(distance),
        "action_mask": bool(mask),
        "goal_pos": goal_pos.astype(np.float32),
        "goal_actions": goal_actions.astype(np.float32),
        "goal_normalized_deltas": positions_to_normalized(goal_actions, stats).astype(np.float32),
        "goal_action_mask": bool(shown_mask),
    }


def sample_times(num_frames: int, *, context_size: int = 3, waypoint_spacing: int = 1,
                 len_traj_pred: int = 8, end_slack: int = 0) -> np.ndarray:
    """Current times a trajectory of `num_frames` offers: [ctx * w, N - end_slack - len_traj_pred * w)."""
    w = waypoint_spacing
    return np.arange(context_size * w, num_frames - end_slack - len_traj_pred * w, dtype=np.int64)


def max_goal_offset(num_frames: int, time: int, *, waypoint_spacing: int = 1, max_goal_distance: int = 20) -> int:
    """Largest goal offset in waypoint steps: min(max_goal_distance, (N - 1 - time) // w).

    At w = 1 this is the reference's min(20, N - t - 1). (The reference mixes frames and steps for w > 1,
    overshooting the trajectory; see docs/deviations.md.)
    """
    return int(min(max_goal_distance, (num_frames - 1 - time) // waypoint_spacing))


def sample_goal_offsets(rng: np.random.Generator, num_frames: int, times: np.ndarray, *,
                        waypoint_spacing: int = 1, max_goal_distance: int = 20) -> np.ndarray:
    """Per time, an offset uniform over {0, ..., max_goal_offset}; 0 means "use a negative goal"."""
    hi = np.array([max_goal_offset(num_frames, int(t), waypoint_spacing=waypoint_spacing,
                                   max_goal_distance=max_goal_distance) for t in times], np.int64)
    return rng.integers(0, hi + 1)


def context_times(time: int, *, context_size: int = 3, waypoint_spacing: int = 1) -> np.ndarray:
    """Frame indices of the observation, oldest first: time - ctx * w, ..., time."""
    return time - waypoint_spacing * np.arange(context_size, -1, -1)
