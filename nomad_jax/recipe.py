"""The recipe around training: the default simulator data made on first use (`ensure_default_data`),
and a run with DAgger rounds after its schedule (`TrainConfig.dagger`): one command, resumable stage by
stage. The training library (`nomad_jax.training`) imports neither this nor the simulator.

    WORKDIR/base/            the schedule from scratch (cfg as given, without the rounds)
    WORKDIR/dagger<r>/data   round r's expert branches from the previous stage's policy (`sim.dagger`)
    WORKDIR/dagger<r>/run    round r's fine-tune, for r < rounds
    WORKDIR/                 the last round's fine-tune: the finished policy, what eval and export read

A stage already at its last step is skipped and a dataset already written is reused, so `--resume`
after an interruption continues inside the stage it stopped in. Round r collects with seed r, in the
camera and expert turn speed of the run's first (simulator) dataset, labels in the policy's units.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax

from nomad_jax.data.registry import CONVERSION_FILE, read_conversion, resolve
from nomad_jax.paths import absolute, check_writable
from nomad_jax.training.config import TrainConfig
from nomad_jax.training.processes import process_barrier


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    cfg: TrainConfig
    workdir: Path
    data: Path | None = None  # the round's branches, collected from `cfg.init_from` before training


def final_steps(cfg: TrainConfig) -> int:
    """The step count of the stage that trains in WORKDIR itself."""
    return cfg.dagger.steps if cfg.dagger.rounds else cfg.steps


def stages(cfg: TrainConfig, workdir: str | Path) -> list[Stage]:
    """The base schedule, then one fine-tune per round on the run's data and the rounds' branches so far,
    under `workdir` (absolute: the stages' configs name these paths)."""
    d = cfg.dagger
    if not d.rounds:
        return [Stage("train", cfg, workdir)]
    base = dataclasses.replace(cfg, dagger=dataclasses.replace(d, rounds=0))
    out, prev, branches = [Stage("base", base, workdir / "base")], workdir / "base", []
    expert = cfg.data.datasets
    own = cfg.data.weights or (1.0,) * len(expert)
    for r in range(1, d.rounds + 1):
        data = workdir / f"dagger{r}" / "data"
        branches.append(str(data))
        weights = tuple(d.expert_weight * w / sum(own) for w in own) + ((1 - d.expert_weight) / r,) * r
        run = workdir if r == d.rounds else workdir / f"dagger{r}" / "run"
        out.append(Stage(f"dagger{r}", dataclasses.replace(
            base, init_from=str(prev), steps=d.steps, lr=d.lr, warmup_steps=d.warmup_steps, warmup_fraction=None,
            sim_eval=dataclasses.replace(base.sim_eval, every=0),
            data=dataclasses.replace(cfg.data, datasets=expert + tuple(branches), weights=weights)), run, data))
        prev = run
    return out


def simulator_setting(cfg: TrainConfig) -> dict:
    """Camera size and expert turn speed of the run's first dataset (a generated simulator set), so the
    branches look and drive like the data they are mixed with."""
    path = resolve(cfg.data.datasets[0]).path
    m = read_conversion(path)
    if m is None or "image_size" not in m:
        raise ValueError(f"dagger.rounds={cfg.dagger.rounds}: the first dataset {cfg.data.datasets[0]!r} is not a "
                         f"generated simulator dataset ({Path(path) / CONVERSION_FILE} records no camera size); "
                         "DAgger drives in the simulator")
    return {"image_size": tuple(m["image_size"]), "turn_speed": float(m.get("expert_turn_speed", 0.0))}


def collect(stage: Stage, round_: int, setting: dict) -> None:
    """The round's branches from the previous stage's policy, unless a finished dataset is there."""
    if (stage.data / CONVERSION_FILE).is_file():
        return
    from nomad_jax.sim.benchmark import load_policy
    from nomad_jax.sim.dagger import collect_corrections, policy_spacing

    d = stage.cfg.dagger  # the run's round settings (only `rounds` is 0 inside a stage)
    policy = load_policy(stage.cfg.init_from)
    print(f"{stage.name}: the policy of {stage.cfg.init_from} drives {d.tasks} tasks with expert branches "
          f"into {stage.data} ...", file=sys.stderr, flush=True)
    collect_corrections(stage.data, policy, d, seed=round_, turn_speed=setting["turn_speed"],
                        image_size=setting["image_size"], metric_waypoint_spacing=policy_spacing(policy),
                        inputs=(stage.cfg.init_from,))


def run_recipe(cfg: TrainConfig, workdir: str | Path, resume: bool, use_wandb: bool = False,
               stop_at: int | None = None) -> dict:
    """Every stage in turn (`training.loop.train` for each); returns the last stage's last metrics.
    `stop_at` stops the stage that trains in WORKDIR at that step (as a preemption there)."""
    from nomad_jax.artifacts import saved_steps
    from nomad_jax.training.loop import train

    workdir = absolute(workdir, "--workdir")
    plan = stages(cfg, workdir)
    if len(plan) > 1 and jax.process_count() > 1:
        raise ValueError(f"dagger.rounds={cfg.dagger.rounds}: the simulator drives in one process; run the "
                         "rounds single-process (or set dagger.rounds=0)")
    setting = simulator_setting(cfg) if len(plan) > 1 else None
    last = {}
    def finished(stage: Stage) -> bool:
        return (saved_steps(stage.workdir) or [0])[-1] >= stage.cfg.steps

    for r, stage in enumerate(plan):
        final = stage.workdir == workdir
        if not final and finished(stage):
            continue  # an earlier stage already finished
        if stage.data is not None:
            collect(stage, r, setting)
        last = train(stage.cfg, stage.workdir, resume or not final, use_wandb, stop_at=stop_at if final else None)
        if not finished(stage):
            break  # stopped inside the stage (preempted): `--resume` continues it, the later stages wait
    return last


def ensure_default_data(cfg: TrainConfig) -> None:
    """Simulator datasets of the registry (`"format": "sim"`, with their `collect` settings) are generated
    on first use (in `$NOMAD_DATA_DIR`, else the user cache: `data.registry.generation_path`) unless
    found where `data.registry.locate` looks, so a fresh machine trains
    with no download. One already there that another camera rendered (its `nomad_conversion.json` says
    which) is refused by name rather than trained on or overwritten."""
    from nomad_jax.data.registry import check_camera, generation_path, load_registry, locate

    for name, entry in load_registry().items():
        if entry.get("format") != "sim" or name not in cfg.data.datasets:
            continue
        found = locate(name, entry)[0]
        if found is not None:
            check_camera(name, found)
            continue
        path = generation_path(name, entry)
        check_writable(path, f"the simulator dataset {name!r}, generated on first use at")
        if jax.process_index() == 0:
            from nomad_jax.sim.collect import collect, held_out_episodes

            settings = {"episodes": 40, "seed": 0, **entry.get("collect", {})}
            n = settings["episodes"] + held_out_episodes(settings["episodes"], settings.get("test_episodes"))
            # ~0.85 s an episode on a quiet 2-core machine (1 200 in 17 min), ~1.05 s with the other core busy
            print(f"generating the simulator dataset {name!r} at {path} ({n} episodes with the test split, about "
                  f"{max(1, round(n * 0.85 / 60))} min)...", file=sys.stderr, flush=True)
            collect(path, **settings)
    process_barrier("default_data_ready")  # the others read what process 0 wrote (a shared filesystem)
