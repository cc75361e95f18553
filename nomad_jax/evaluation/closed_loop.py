"""Closed-loop evaluation of weights in training: a few episodes of the simulator benchmarks, driven by
the robot runtime (`runtime.sim_policy`) with the run's deployment, on a block of unseen worlds of their own."""

from __future__ import annotations

from pathlib import Path

from nomad_jax.config import ModelConfig, Normalization
from nomad_jax.deployment import DeploymentConfig


class ClosedLoop:
    """`ev(params, out_dir)` -> {"sim <benchmark> success_rate": ..., "... spl", "... collisions"}."""

    def __init__(self, model: ModelConfig, normalization: Normalization, benchmarks: tuple[str, ...],
                 episodes: int, worlds: int, deployment: DeploymentConfig):
        from nomad_jax.sim.benchmark import benchmark_spec

        for name in benchmarks:
            benchmark_spec(name, worlds)  # an unknown benchmark or block is refused before training starts
        self.model, self.norm, self.deployment = model, normalization, deployment
        self.benchmarks, self.episodes, self.worlds = tuple(benchmarks), episodes, worlds
        self.policy = None

    def __call__(self, params, out_dir: Path | None = None) -> dict[str, float]:
        from nomad_jax.runtime.policy import Policy
        from nomad_jax.runtime.sim_policy import NoMaDSimPolicy
        from nomad_jax.sim.benchmark import run_benchmark

        variables = {"params": params["params"]}
        if self.policy is None:
            self.policy = NoMaDSimPolicy(Policy.from_variables(self.model, variables, self.norm,
                                                                deployment=self.deployment))
        else:  # the same compiled graphs, new weights
            self.policy.policy.graphs.update(variables)
        policy = self.policy
        out = {}
        for name in self.benchmarks:
            rep = run_benchmark(name, policy, None if out_dir is None else Path(out_dir) / name, self.episodes,
                                progress=False, worlds=self.worlds)
            s = rep["summary"]
            out |= {f"sim {name} success_rate": s["success_rate"], f"sim {name} spl": s["spl"],
                    f"sim {name} collisions_per_episode": s["collisions_per_episode"]}
        return out
