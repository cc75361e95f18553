"""The evaluators a run makes from its config: each evaluation entry of the `TrainConfig` (a field whose
type is in `BUILDERS`: `test_eval`, `sim_eval`) becomes `(every, state -> metrics)`, built from what the
trainer hands over (`Trainer`), so the loop runs whatever the config names without knowing what it is.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Callable

import jax

from nomad_jax.config import Normalization
from nomad_jax.training.batches import make_batches, to_global
from nomad_jax.training.config import ClosedLoopEval, OfflineEval, TrainConfig
from nomad_jax.training.processes import all_processes
from nomad_jax.training.step import Objective

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Trainer:
    """What the trainer hands its evaluators: the run's config, the global batches' sharding (its mesh
    is the step's), the run's meta (normalisation) and its workdir."""

    cfg: TrainConfig
    sharding: jax.sharding.NamedSharding
    meta: dict
    workdir: Path


def test_split(entry: OfflineEval, trainer: Trainer) -> Callable[..., dict]:
    """state -> test-split metrics with the reference's names, on the EMA weights."""
    from nomad_jax.evaluation.evaluators import DiffusionEvalLosses, SamplingMetrics

    cfg, sharding = trainer.cfg, trainer.sharding

    def evaluate(state) -> dict:
        losses = DiffusionEvalLosses(Objective.of(cfg, sharding.mesh))
        sampling = SamplingMetrics(cfg.model) if entry.sampling and jax.process_count() == 1 else None
        with make_batches(cfg, "test", train=False) as batches:
            for _ in range(entry.batches):
                batch = next(batches, None)
                if not all_processes(batch is not None):
                    break
                losses.update(state.ema_params, to_global(batch, sharding))
                if sampling is not None:
                    sampling.update(state.ema_params, batch)
        out = {**losses.result(), **(sampling.result() if sampling is not None else {})}
        return {f"{k} (test)": v for k, v in out.items() if k != "num_samples"}

    return evaluate


def closed_loop(entry: ClosedLoopEval, trainer: Trainer) -> Callable[..., dict]:
    """state -> short closed-loop benchmark metrics on the EMA weights (`evaluation.closed_loop`); the
    episode pictures go to WORKDIR/sim_eval/<step>/<benchmark>/. Single-process runs only."""
    from nomad_jax.evaluation.closed_loop import ClosedLoop

    if jax.process_count() > 1:
        log.warning("sim_eval.every is ignored in multi-process runs (the benchmark runs in one process)")
        return lambda state: {}
    cfg = trainer.cfg
    ev = ClosedLoop(cfg.model, Normalization.from_dict(trainer.meta["normalization"]), entry.benchmarks,
                    entry.episodes, entry.worlds, cfg.deployment)
    return lambda state: ev(jax.device_get(state.ema_params), trainer.workdir / "sim_eval" / str(int(state.step)))


BUILDERS = {OfflineEval: test_split, ClosedLoopEval: closed_loop}


def evaluators(trainer: Trainer) -> tuple[tuple[int, Callable[..., dict]], ...]:
    """(every, unpacked state -> metrics) of every evaluation entry of the run's config that runs."""
    cfg = trainer.cfg
    entries = [getattr(cfg, f.name) for f in dataclasses.fields(cfg)]
    return tuple((e.every, BUILDERS[type(e)](e, trainer)) for e in entries if type(e) in BUILDERS and e.every)
