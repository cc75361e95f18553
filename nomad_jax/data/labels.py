"""Training labels and the reference sampler's index, as pure NumPy functions.

Shared by the tf.data pipeline, the dataset statistics, the evaluators and the robot tools, so a label
means the same thing everywhere (reference `ViNT_Dataset`, reference-nomad.md section 4.3). What a label
depends on is a `LabelSpec`, built once per dataset from the run's configs (`LabelSpec.of`): no function
here has a default of its own.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from nomad_jax.actions import positions_to_normalized, to_robot_frame
from nomad_jax.config import ActionStats, ModelConfig

if TYPE_CHECKING:
    from nomad_jax.data.pipeline import DataConfig
    from nomad_jax.data.registry import DatasetSpec


@dataclasses.dataclass(frozen=True)
class LabelSpec:
    """What one dataset's samples and labels depend on: the dataset's units, the model's context and
    horizon and action range, the sampler's settings."""

    metric_waypoint_spacing: float  # metres per frame step of the dataset (its registry entry)
    end_slack: int  # last frames of a trajectory that are never a sample's current time (the dataset's)
    context_size: int  # the model's
    len_traj_pred: int  # the model's
    action_stats: ActionStats  # the model's
    waypoint_spacing: int  # frames per waypoint step (data.waypoint_spacing)
    max_goal_distance: int  # data.max_goal_distance: the distance label of a negative goal, the farthest goal
    action_distance_range: tuple[int, int]  # data.action_distance_range: goal distances whose actions are learnt
    stop_at_goal: bool  # data.stop_at_goal_labels

    @classmethod
    def of(cls, data: DataConfig, model: ModelConfig, dataset: DatasetSpec) -> LabelSpec:
        return cls(metric_waypoint_spacing=dataset.metric_waypoint_spacing, end_slack=dataset.end_slack,
                   context_size=model.context_size, len_traj_pred=model.len_traj_pred,
                   action_stats=model.action_stats, waypoint_spacing=data.waypoint_spacing,
                   max_goal_distance=data.max_goal_distance, action_distance_range=tuple(data.action_distance_range),
                   stop_at_goal=data.stop_at_goal_labels)

    @property
    def unit_m(self) -> float:
        """Metres per dataset unit of an action label."""
        return self.metric_waypoint_spacing * self.waypoint_spacing


def future_positions(positions, yaws, time: int, spec: LabelSpec) -> np.ndarray:
    """(len_traj_pred, 2) float64: the next waypoints in the robot frame at `time`, in dataset units."""
    positions = np.asarray(positions, np.float64)
    yaws = np.asarray(yaws, np.float64).reshape(-1)
    L, w = spec.len_traj_pred, spec.waypoint_spacing
    pos = positions[time: time + L * w + 1: w]
    yaw = yaws[time: time + L * w + 1: w]
    if len(pos) < L + 1:  # repeat the last pose (the index bounds make this rare)
        pad = L + 1 - len(pos)
        pos = np.concatenate([pos, np.repeat(pos[-1:], pad, axis=0)])
        yaw = np.concatenate([yaw, np.repeat(yaw[-1:], pad)])
    return to_robot_frame(pos, pos[0], yaw[0])[1:] / spec.unit_m


def compute_labels(positions, yaws, time: int, goal_time: int, goal_is_negative: bool,
                   spec: LabelSpec) -> dict[str, np.ndarray]:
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
    n, w, L = len(positions), spec.waypoint_spacing, spec.len_traj_pred
    actions = future_positions(positions, yaws, time, spec)
    goal_pos = to_robot_frame(positions[min(goal_time, n - 1)], positions[time], yaws[time]) / spec.unit_m
    distance = spec.max_goal_distance if goal_is_negative else (goal_time - time) // w
    lo, hi = spec.action_distance_range
    mask = lo < distance < hi and not goal_is_negative
    goal_actions, shown_mask = actions, mask  # what a goal-shown sample learns
    if spec.stop_at_goal and not goal_is_negative:
        if 1 <= distance < L:
            goal_actions = actions.copy()
            goal_actions[distance:] = actions[distance - 1]  # waypoint `distance` is the goal
        shown_mask = 0 < distance < hi
    return {
        "actions": actions.astype(np.float32),
        "normalized_deltas": positions_to_normalized(actions, spec.action_stats).astype(np.float32),
        "distance": int(distance),
        "action_mask": bool(mask),
        "goal_pos": goal_pos.astype(np.float32),
        "goal_actions": goal_actions.astype(np.float32),
        "goal_normalized_deltas": positions_to_normalized(goal_actions, spec.action_stats).astype(np.float32),
        "goal_action_mask": bool(shown_mask),
    }


def sample_times(num_frames: int, spec: LabelSpec) -> np.ndarray:
    """Current times a trajectory of `num_frames` offers: [ctx * w, N - end_slack - len_traj_pred * w)."""
    w = spec.waypoint_spacing
    return np.arange(spec.context_size * w, num_frames - spec.end_slack - spec.len_traj_pred * w, dtype=np.int64)


def min_frames(spec: LabelSpec) -> int:
    """The fewest frames a trajectory needs to offer one sample."""
    return (spec.context_size + spec.len_traj_pred) * spec.waypoint_spacing + spec.end_slack + 1


def max_goal_offset(num_frames: int, time: int, spec: LabelSpec) -> int:
    """Largest goal offset in waypoint steps: min(max_goal_distance, (N - 1 - time) // w).

    At w = 1 this is the reference's min(20, N - t - 1). (The reference mixes frames and steps for w > 1,
    overshooting the trajectory; see docs/deviations.md.)
    """
    return int(min(spec.max_goal_distance, (num_frames - 1 - time) // spec.waypoint_spacing))


def sample_goal_offsets(rng: np.random.Generator, num_frames: int, times: np.ndarray, spec: LabelSpec) -> np.ndarray:
    """Per time, an offset uniform over {0, ..., max_goal_offset}; 0 means "use a negative goal"."""
    hi = np.array([max_goal_offset(num_frames, int(t), spec) for t in times], np.int64)
    return rng.integers(0, hi + 1)


def context_times(time: int, spec: LabelSpec) -> np.ndarray:
    """Frame indices of the observation, oldest first: time - ctx * w, ..., time."""
    return time - spec.waypoint_spacing * np.arange(spec.context_size, -1, -1)
