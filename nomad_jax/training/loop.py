"""The training loop, top to bottom: mesh -> state (eval_shape -> shard -> jit(init)) -> restore ->
compiled step -> data -> steps, with logging, periodic evaluation and checkpoints.

Host syncs happen only where the host needs a value: at log, eval and checkpoint steps. There the loss
is checked, so a NaN stops the run before it is logged or saved (big_vision does the same); a NaN in
between is caught by a flag kept on the device, never by a per-step read that would stall the input
pipeline behind the step.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import sys
import time
from typing import Callable, Iterator

import jax
import jax.numpy as jnp

from nomad_jax.artifacts import (
    RUN_CONFIG,
    RUN_FORMAT,
    RUN_METRICS,
    complete_lines,
    restore_numpy,
    saved_steps,
)
from nomad_jax.config import ModelConfig, Normalization
from nomad_jax.paths import absolute, as_path, is_remote
from nomad_jax.staging import check_apart
from nomad_jax.training import evals
from nomad_jax.training.batches import batch_spec, make_batches, on_device
from nomad_jax.training.checkpoints import Checkpointer
from nomad_jax.training.config import TrainConfig
from nomad_jax.training.mesh import batch_sharding, make_mesh
from nomad_jax.training.processes import Preemption, process_barrier
from nomad_jax.training.state import (
    check_same_model,
    create_state,
    lr_schedule,
    packed,
    resume_changes,
    saved_form,
    unpacked,
)
from nomad_jax.training.step import compile_train_step

log = logging.getLogger(__name__)


def run_meta(cfg: TrainConfig) -> dict:
    """What every checkpoint of the run carries: the configs and the units of its data."""
    from nomad_jax.data.registry import resolve

    spec = resolve(cfg.data.datasets[0])
    norm = Normalization(metric_waypoint_spacing=spec.metric_waypoint_spacing,
                         waypoint_spacing=cfg.data.waypoint_spacing,
                         context_spacing_s=spec.frame_period_s * cfg.data.waypoint_spacing)
    return {"format": RUN_FORMAT, "model": cfg.model.to_dict(), "normalization": norm.to_dict(),
            "deployment": cfg.deployment.to_dict(),
            "train_config": json.loads(json.dumps(cfg.to_dict(), default=list)),
            "datasets": list(cfg.data.datasets)}


def say_units(init_from, norm: Normalization) -> None:
    """A fine-tune whose data has another metres-per-unit than its initial weights changes the scale of
    every trajectory the model outputs: said once, with both values, when the run starts."""
    from nomad_jax.artifacts import load_normalization

    old, new = load_normalization(init_from), norm
    a, b = old.metric_waypoint_spacing * old.waypoint_spacing, new.metric_waypoint_spacing * new.waypoint_spacing
    if abs(a - b) > 1e-6 * max(a, b):
        print(f"units: {init_from} outputs {a:.4g} m per unit; this run's data has {b:.4g} m per unit (measured "
              f"from its poses), so the fine-tuned model's trajectories are in those ({b / a:.2f}x the initial "
              "weights' scale); its checkpoints record them for deployment", file=sys.stderr, flush=True)


class Logger:
    """metrics.jsonl (one object per logged step), TensorBoard scalars, optional W&B; process 0 only."""

    def __init__(self, workdir, cfg: TrainConfig, use_wandb: bool):
        self.on = jax.process_index() == 0
        self.path = as_path(workdir) / RUN_METRICS
        # Object storage has no append: there the file is rewritten whole at every log (thousands of lines
        # at most); a local one is appended to.
        self.remote = is_remote(self.path)
        # A resumed run continues the file; a record a killed writer cut short is dropped first, so the
        # next one starts on a line of its own.
        kept = complete_lines(self.path.read_text(), self.path) if self.on and self.path.exists() else ""
        self.lines = kept if self.remote else ""
        if self.on and not self.remote and self.path.exists() and len(kept.encode()) != self.path.stat().st_size:
            with open(self.path, "r+") as f:
                f.truncate(len(kept.encode()))
        self.file = open(self.path, "a") if self.on and not self.remote else None
        self.tb = self.wandb = None
        if self.on:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(self.path.parent / "tensorboard"))
            if use_wandb:
                import wandb

                self.wandb = wandb.init(project="nomad_jax", config=cfg.to_dict(), dir=str(workdir))

    def log(self, step: int, metrics: dict) -> None:
        if not self.on:
            return
        line = json.dumps({"step": step, **metrics}) + "\n"
        if self.remote:
            self.lines += line
            self.path.write_text(self.lines)
        else:
            self.file.write(line)
            self.file.flush()
        for k, v in metrics.items():
            self.tb.add_scalar(k, v, step)
        self.tb.flush()
        if self.wandb:
            self.wandb.log(metrics, step=step)

    def close(self) -> None:
        if self.file:
            self.file.close()
        if self.tb:
            self.tb.close()
        if self.wandb:
            self.wandb.finish()


@dataclasses.dataclass
class Run:
    """What the loop needs besides the state: the compiled step and everything it reports to."""

    cfg: TrainConfig
    step_fn: Callable  # (state, global batch, lr) -> (state, metrics)
    batches: Iterator[dict]  # global batches
    ckpt: Checkpointer
    meta: dict
    logger: Logger
    preemption: Preemption
    evaluators: tuple = ()  # (every, unpacked state -> metrics): run every `every` steps and at the last step
    progress: object = None  # tqdm-like: update(n), set_postfix(**kw)


def loop(run: Run, state, start: int, end: int) -> dict:
    """Steps start..end. Logs every `log_every`, runs each evaluator every its own `every` steps and at
    the last step, checkpoints every `checkpoint_every` and at `end`; stops cleanly on preemption, loudly
    on NaN. Returns the last logged record."""
    cfg, last = run.cfg, {}
    sched = lr_schedule(cfg)
    nonfinite = jnp.zeros((), bool)
    timed_s, timed_steps, t0 = 0.0, 0, time.perf_counter()
    for step in range(start, end):
        state, metrics = run.step_fn(state, next(run.batches), jnp.float32(sched(step)))
        done = step + 1
        nonfinite = nonfinite | ~jnp.isfinite(metrics["loss"])
        logging_ = done % cfg.log_every == 0 or done == cfg.steps
        due = [fn for every, fn in run.evaluators if done % every == 0 or done == cfg.steps]
        evaluating = bool(due)
        preempted = run.preemption.reached(done)
        saving = run.ckpt.should_save(done) or done == end or preempted
        timed_steps += 1
        if logging_ or evaluating or saving:
            if bool(nonfinite):  # the one host sync of this step
                run.ckpt.wait()
                raise FloatingPointError(
                    f"loss is {float(metrics['loss'])} at step {done} (non-finite since the last check); stopped "
                    f"without saving. The last good checkpoint is step {run.ckpt.latest_step()} in {run.ckpt.dir}")
            timed_s += time.perf_counter() - t0
        trees = unpacked(state) if saving or due else None  # the state as checkpoints and evaluators take it
        if saving:  # before the evaluators: a failing evaluation does not cost the step's checkpoint
            run.ckpt.save(done, trees, run.meta, force=done == end or preempted)
        if logging_ or evaluating:
            rec = {k: float(v) for k, v in metrics.items()} | {"lr": float(sched(step))}
            rec["samples_per_s"] = cfg.batch_size * timed_steps / max(timed_s, 1e-9)
            timed_s, timed_steps = 0.0, 0
            for fn in due:
                rec |= fn(trees)
            run.logger.log(done, rec)
            last = rec
            if run.progress is not None:
                run.progress.set_postfix(loss=f"{rec['loss']:.4f}", diff=f"{rec['diffusion_loss']:.4f}",
                                         dist=f"{rec['dist_loss']:.2f}", sps=f"{rec['samples_per_s']:.1f}")
        if logging_ or evaluating or saving:
            t0 = time.perf_counter()
        if run.progress is not None:
            run.progress.update(1)
        if preempted:
            print(f"\npreempted ({run.preemption.notice or 'SIGTERM'}): saved step {done}, exiting", file=sys.stderr)
            break
    return last


def _set_aside_unreadable(ckpt: Checkpointer, restored: int) -> None:
    """Steps newer than the one restored could not be read: move them aside (never delete them), so the
    resumed run can save those step numbers again."""
    for s in [s for s in ckpt.manager.all_steps() if s > restored]:
        src = ckpt.dir / str(s)
        dst = ckpt.dir / f"unreadable-{s}-{int(time.time())}"
        if jax.process_index() == 0 and src.exists():
            src.rename(dst)
            log.warning("moved the unreadable checkpoint %s aside to %s", src, dst)
    process_barrier("unreadable_checkpoints_moved")
    ckpt.manager.reload()


def train(cfg: TrainConfig, workdir, resume: bool, use_wandb: bool = False,
          stop_at: int | None = None) -> dict:
    """Runs (or continues) the run in `workdir` to cfg.steps (or stops after step `stop_at`, as if
    preempted there). Returns the last logged metrics."""
    from tqdm import tqdm

    workdir = absolute(workdir, "--workdir")
    from nomad_jax.data.registry import resolve

    # A dataset may lie inside the workdir (a recipe's stages write their data there), never around it.
    check_apart(workdir, flag="--workdir", inputs=tuple(resolve(d).path for d in cfg.data.datasets),
                inputs_inside_ok=True)
    resume = resume and bool(saved_steps(workdir))
    changes = []
    if resume:
        saved_meta = restore_numpy(workdir, state=False)[1]
        check_same_model(ModelConfig.from_dict(saved_meta["model"]), cfg.model, f"--resume {workdir}")
        changes = resume_changes(saved_meta.get("train_config", {}), cfg, f"--resume {workdir}")
    mesh = make_mesh(cfg.fsdp)
    state, shardings = create_state(cfg, mesh)
    ckpt = None
    if resume:
        ckpt = Checkpointer(workdir, cfg.keep_checkpoints, cfg.checkpoint_every)
        if ckpt.latest_step() is not None:
            restored, tree, _ = ckpt.restore(saved_form(state, mesh, cfg.fsdp_min_size))
            state = packed(tree, state, shardings)
            _set_aside_unreadable(ckpt, restored)
    start = int(state.step)
    sharding = batch_sharding(mesh)
    # Compiled before the input pipeline starts: its buffers would otherwise sit full for the whole
    # compile, and a failing compile never has to tear a running pipeline down.
    compiled = compile_train_step(cfg, mesh, shardings, state, batch_spec(cfg, sharding))
    process_barrier("train_step_compiled")  # compile everywhere first, then line up (see process_barrier)
    local = make_batches(cfg, "train", train=True, skip=start)
    logger = stop = bar = None
    try:
        first = next(local)
        # Only now that state, step and data exist does the run write anything: a failed start leaves no
        # half-made run behind to refuse the retry.
        ckpt = ckpt or Checkpointer(workdir, cfg.keep_checkpoints, cfg.checkpoint_every)
        if jax.process_index() == 0:
            workdir.mkdir(parents=True, exist_ok=True)
            if changes and (workdir / RUN_CONFIG).exists():  # the config the earlier steps ran with is kept
                (workdir / f"config.before-step-{start}.json").write_text((workdir / RUN_CONFIG).read_text())
                log.warning("resuming %s at step %d with %s (config.json is this run's; the earlier one is "
                            "config.before-step-%d.json)", workdir, start, "; ".join(changes), start)
            (workdir / RUN_CONFIG).write_text(json.dumps(cfg.to_dict(), indent=2, default=list))

        stop = Preemption()
        logger = Logger(workdir, cfg, use_wandb)
        meta = run_meta(cfg)
        if cfg.init_from and start == 0 and jax.process_index() == 0:
            say_units(cfg.init_from, Normalization.from_dict(meta["normalization"]))
        bar = tqdm(total=cfg.steps, initial=start, desc="train", unit="step", disable=jax.process_index() != 0)
        evaluators = evals.evaluators(evals.Trainer(cfg, sharding, meta, workdir))
        batches = on_device(itertools.chain([first], local), sharding)  # two batches in flight
        run = Run(cfg, compiled, batches, ckpt, meta, logger, stop, evaluators, bar)
        return loop(run, state, start, min(stop_at or cfg.steps, cfg.steps))
    finally:  # every exit path, error or not: the input pipeline is shut down before anything else
        local.close()
        for closer in (bar, ckpt, logger, stop):
            if closer is not None:
                closer.close()
