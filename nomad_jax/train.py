"""python -m nomad_jax.train --config PRESET --workdir DIR [--steps N] [--resume] [--data NAME|PATH]
                            [--init-from MODEL_DIR] [key=value overrides...]
   python -m nomad_jax.train --config PRESET --compile-only --topology v5e:16x16 [--fsdp N] [key=value ...]

The same code on a laptop CPU, a GPU box, SLURM and TPU pods: one mesh over all devices, a jit-compiled
step with explicit shardings and donated state, host-local batches assembled into global arrays, orbax
checkpoints with exact resume (`nomad_jax.training.loop`). A preset with DAgger rounds (`sim`;
`dagger.rounds=N`) trains them as stages after its schedule (`nomad_jax.recipe`: WORKDIR/base,
WORKDIR/dagger<r>/, the finished policy in WORKDIR). This module only parses, checks the workdir and calls it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import jax

from nomad_jax.cli import parse_overrides, positive_ints, run
from nomad_jax.paths import absolute, check_writable
from nomad_jax.recipe import ensure_default_data, final_steps, run_recipe
from nomad_jax.training.batches import with_dataset_action_stats
from nomad_jax.training.config import PRESET_FLAGS, PRESETS, TrainConfig, apply_overrides, get_train_config
from nomad_jax.training.processes import init_distributed
from nomad_jax.training.run_lock import LOCK_FILE, RunLock


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="demo", help="preset: " + " | ".join(PRESETS))
    ap.add_argument("--workdir", help="the run directory (not with --compile-only)")
    ap.add_argument("--steps", type=int)
    ap.add_argument("--resume", action="store_true", help="continue the run in WORKDIR")
    ap.add_argument("--data", action="append", help="registry name or TFDS dir (repeat for a mixture)")
    ap.add_argument("--init-from", help="model directory to fine-tune from (e.g. a converted nomad.pth)")
    ap.add_argument("--coordinator-address")
    ap.add_argument("--num-processes", type=int)
    ap.add_argument("--process-id", type=int)
    ap.add_argument("--wandb", action="store_true", help="also log to Weights & Biases")
    ap.add_argument("--compile-only", action="store_true",
                    help="compile the step for --topology and print its per-chip memory, cost and a roofline "
                         "estimate as JSON; no devices, data or workdir needed (docs/scaling.md)")
    ap.add_argument("--topology", help="with --compile-only: v5e:16x16, v4:4x4x4, v5p:2x4x4, v6e:16x16, cpu:N, ...")
    ap.add_argument("--per-chip-batches", type=positive_ints, metavar="N,N,...",
                    help="with --compile-only: also compile the step at each of these per-chip batches and report "
                         "which fits and runs fastest by the estimate (a compile each)")
    ap.add_argument("--fsdp", type=int, help="devices per parameter shard (the fsdp key)")
    ap.add_argument("overrides", nargs="*", help="dotted key=value, e.g. lr=3e-4 data.shuffle_buffer=100")
    return ap.parse_args(argv)


def build_config(args) -> TrainConfig:
    missing = [f for f in PRESET_FLAGS.get(args.config, ()) if not getattr(args, f[2:].replace("-", "_"))]
    if missing:
        raise ValueError(f"--config {args.config} needs {' and '.join(missing)} (docs/data.md, your robot)")
    over = parse_overrides(args.overrides)
    if args.steps is not None:
        over["steps"] = args.steps
    if args.data:
        over["data.datasets"] = tuple(args.data)
    if args.init_from:
        over["init_from"] = args.init_from
    if args.fsdp is not None:
        over["fsdp"] = args.fsdp
    cfg = apply_overrides(get_train_config(args.config), over)
    # recorded as registry names or absolute paths, so the run reads the same from any directory
    data = tuple(portable(d, "--data") for d in cfg.data.datasets)
    init = None if cfg.init_from is None else str(absolute(cfg.init_from, "--init-from"))
    stats = None if cfg.action_stats_from is None else portable(cfg.action_stats_from, "action_stats_from")
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, datasets=data), init_from=init,
                               action_stats_from=stats)


def portable(dataset: str, flag: str) -> str:
    """A dataset as a run records it: a registry name as it is, a directory as its absolute path."""
    from nomad_jax.data.registry import load_registry

    return dataset if dataset in load_registry() or "://" in dataset else str(absolute(dataset, flag))


def check_workdir(workdir, resume: bool) -> None:
    if workdir.exists() and not workdir.is_dir():
        raise ValueError(f"--workdir {workdir} is a file, not a directory")
    if resume or not workdir.exists() or not any(p.name != LOCK_FILE for p in workdir.iterdir()):
        return
    raise ValueError(f"--workdir {workdir} is not empty; pass --resume to continue that run or choose another workdir")


def saved_step(workdir) -> int | None:
    from nomad_jax.artifacts import saved_steps

    steps = saved_steps(workdir)
    return steps[-1] if steps else None


def check_resume(cfg: TrainConfig, workdir) -> None:
    """A resumed run must not be asked for fewer steps than it has already made (with DAgger rounds, the
    last round's fine-tune is what trains in WORKDIR itself)."""
    step, steps = saved_step(workdir), final_steps(cfg)
    flag = "dagger.steps=" if cfg.dagger.rounds else "--steps "
    if step is not None and step > steps:
        raise ValueError(f"--resume: {workdir} is already at step {step}, past {flag}{steps}; pass {flag}N with N "
                         f"above {step} to train on")


def compile_only(args) -> int:
    """--compile-only: the step compiled for --topology, its report on stdout (training.compile_check)."""
    from nomad_jax.training.compile_check import batch_sweep, compile_check, fit_error
    from nomad_jax.training.topology import parse

    if not args.topology:
        raise ValueError("--compile-only needs --topology (e.g. v5e:16x16, or cpu:8 for this host's CPU)")
    if args.workdir or args.resume:
        raise ValueError("--compile-only writes nothing: drop --workdir / --resume")
    kind, dims = parse(args.topology)
    if kind == "cpu":  # before the CPU backend starts: it is made with its device count
        jax.config.update("jax_num_cpu_devices", dims[0])
    cfg = build_config(args)
    report = compile_check(cfg, args.topology)
    if args.per_chip_batches:
        report["batch_sweep"] = batch_sweep(cfg, args.topology, args.per_chip_batches)
    print(json.dumps(report, indent=2))
    refusal = fit_error(report)
    if refusal:
        print(f"error: {refusal}", file=sys.stderr)
        return 2
    return 0


@run
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.compile_only:
        return compile_only(args)
    if args.per_chip_batches:
        raise ValueError("--per-chip-batches goes with --compile-only (it compiles, it does not train)")
    if not args.workdir:
        raise ValueError("--workdir is required (the run directory)")
    # everything a user can get wrong is refused here, in one line, before anything is written
    workdir = absolute(args.workdir, "--workdir")
    cfg = build_config(args)
    check_workdir(workdir, args.resume)
    check_writable(workdir, "--workdir")
    if args.resume:
        check_resume(cfg, workdir)
    cfg.check_schedule()
    steps = final_steps(cfg)
    if args.resume and saved_step(workdir) == steps:
        print(f"{workdir} is already at step {steps} of {steps}: nothing to train (pass --steps above it to "
              "train on)", file=sys.stderr)
        return 0
    init_distributed(args.coordinator_address, args.num_processes, args.process_id)
    lock = RunLock(workdir) if jax.process_index() == 0 else None  # the coordinator's, on a shared workdir
    try:
        if lock is not None:  # a run directory in use is refused before the data is generated or read
            lock.check()
        ensure_default_data(cfg)
        cfg = with_dataset_action_stats(cfg)
        from nomad_jax.data.pipeline import check_datasets

        check_datasets(cfg.data, ("train", "test"), cfg.model)  # the test split is needed at the first evaluation
        if lock is not None:  # after the read-only checks: a start refused there leaves no workdir behind
            lock.acquire()
        last = run_recipe(cfg, workdir, args.resume, args.wandb)
    finally:
        if lock is not None:
            lock.release()
    if jax.process_index() == 0:
        print(json.dumps({"workdir": str(workdir), **last}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
