"""The simulator's policy interface (`nomad_jax.sim.policies.Policy`: `reset(task)`, `act(frame, pose)`)
over `RobotLoop`, the loop the ROS 2 node runs, with the checkpoint's recorded deployment.

`localize="oracle"` is a diagnostic that splits a navigation failure in two: the robot localises to the
window's map node nearest to its true position (the simulator's privileged node positions) and heads for
the node `subgoal_ahead` after it, so only the action head is the model's.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nomad_jax.deployment import DeploymentConfig, resolve
from nomad_jax.runtime.loop import RobotLoop
from nomad_jax.runtime.policy import Policy

LOCALIZERS = ("model", "oracle")


class NoMaDSimPolicy:
    def __init__(self, policy: Policy, deployment: DeploymentConfig | None = None, localize: str = "model",
                 **fields):
        """`deployment` (default: the policy's) with single `fields` replaced; the sampler's own fields
        (guidance, resample_noise) are set where the `Policy` is built (`from_checkpoint`)."""
        if localize not in LOCALIZERS:
            raise ValueError(f"localize must be one of {LOCALIZERS}, got {localize!r}")
        d = resolve(policy.deployment if deployment is None else deployment, **fields)
        sampler = {k: getattr(d, k) for k in ("guidance", "resample_noise")}
        if sampler != {k: getattr(policy.deployment, k) for k in sampler}:
            raise ValueError(f"{sampler}: the sampler's settings are the Policy's; build it with them")
        self.policy, self.localize = policy, localize
        self.loop = RobotLoop(policy, d, self._true_node if localize == "oracle" else None)
        self.task = self.pose = None

    @property
    def deployment(self) -> DeploymentConfig:
        return self.loop.deployment

    @classmethod
    def from_checkpoint(cls, path, *, seed: int = 0, localize: str = "model", deployment: str | None = None,
                        **fields) -> "NoMaDSimPolicy":
        """The checkpoint's recorded deployment, or the preset `deployment`, with single `fields` replaced."""
        policy = Policy.from_checkpoint(path, seed=seed, overrides={"deployment": deployment, **fields})
        return cls(policy, localize=localize)

    def settings(self) -> dict:
        """The deployment this policy runs with (recorded in benchmark reports)."""
        return {**dataclasses.asdict(self.deployment), "localize": self.localize, "seed": self.policy.seed}

    def reset(self, task) -> None:
        if self.localize == "oracle" and task.map_images and task.map_xy is None:
            raise ValueError("localize='oracle' needs the task's map node positions (Task.map_xy)")
        self.task, self.tick = task, 0
        self.loop.start(task.map_images or None, task.goal_image, episode=task.seed)  # exploration: no map

    @property
    def localised_node(self) -> int | None:
        """Drawn in the benchmark's episode pictures."""
        return self.loop.localised_node

    def episode_stats(self) -> dict:
        return self.loop.stats()

    def act(self, frame: np.ndarray, pose) -> tuple[float, float]:
        self.tick += 1
        self.pose = pose  # the pose's displacement stands in for the base's odometry
        self.loop.observe(frame, self.tick * self.task.dt)
        cmd = self.loop.tick(pose.xy)
        return cmd.v, cmd.w

    def _true_node(self, nodes: range) -> int:
        near = np.linalg.norm(self.task.map_xy[nodes.start:nodes.stop] - np.asarray(self.pose.xy), axis=1)
        return nodes.start + int(np.argmin(near))
