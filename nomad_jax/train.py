"""python -m nomad_jax.train --config PRESET --workdir DIR [--steps N] [--resume] [--data NAME|PATH]
                            [--init-from MODEL_DIR] [key=value overrides...]

The same code on a laptop CPU, a GPU box, SLURM and TPU pods: one mesh over all devices, a jit-compiled
step with explicit shardings and donated state, host-local batches assembled into global arrays, orbax
checkpoints with exact resume. Reads top to bottom: parse -> distributed -> data -> state -> loop.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.checkpoint import Normalization
from nomad_jax.training.checkpoints import META_FORMAT, Checkpointer
from nomad_jax.training.config import TrainConfig, apply_overrides, get_train_config
from nomad_jax.training.mesh import batch_sharding, make_mesh, param_sharding, replicated
from nomad_jax.training.processes import Preemption, all_processes, init_distributed, process_barrier
from nomad_jax.training.state import TrainState, lr_schedule, make_optimizer
from nomad_jax.training.step import train_step

MODEL_KEYS = ("obs", "goal", "normalized_deltas", "action_mask", "distance")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="demo", help="preset: nomad | demo | tiny")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--resume", action="store_true", help="continue the run in WORKDIR")
    ap.add_argument("--data", action="append", help="registry name or TFDS dir (repeat for a mixture)")
    ap.add_argument("--init-from", help="model directory to fine-tune from (e.g. a converted nomad.pth)")
    ap.add_argument("--coordinator-address")
    ap.add_argument("--num-processes", type=int)
    ap.add_argument("--process-id", type=int)
    ap.add_argument("--wandb", action="store_true", help="also log to Weights & Biases")
    ap.add_argument("overrides", nargs="*", help="dotted key=value, e.g. lr=3e-4 data.shuffle_buffer=100")
    return ap.parse_args(argv)


def build_config(args) -> TrainConfig:
    over = {}
    for kv in args.overrides:
        k, _, v = kv.partition("=")
        try:
            over[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            over[k] = v
    if args.steps is not None:
        over["steps"] = args.steps
    if args.data:
        over["data.datasets"] = tuple(args.data)
    if args.init_from:
        over["init_from"] = args.init_from
    return apply_overrides(get_train_config(args.config), over)


def check_workdir(workdir: Path, resume: bool) -> None:
    if resume or not workdir.exists() or not any(workdir.iterdir()):
        return
    raise SystemExit(f"error: {workdir} is not empty; pass --resume to continue that run or choose another workdir")


def ensure_default_data(cfg: TrainConfig) -> None:
    """The bundled dataset is generated on first use, so a fresh machine trains with no download."""
    from nomad_jax.data.registry import load_registry

    entry = load_registry().get("minisim", {})
    path = Path(entry.get("path", ""))
    if "minisim" in cfg.data.datasets and not (path / "dataset_info.json").is_file() and jax.process_index() == 0:
        from nomad_jax.sim.collect import collect

        print(f"generating the bundled simulator dataset at {path} (about half a minute)...", flush=True)
        collect(path, episodes=40, seed=0)
    process_barrier("default_data_ready")  # the others read what process 0 wrote (a shared filesystem)


def initial_params(cfg: TrainConfig) -> dict:
    from nomad_jax.models.nomad import init_variables

    if not cfg.init_from:
        return init_variables(cfg.model, cfg.seed)
    from nomad_jax.checkpoint import load_model

    model_cfg, variables, _ = load_model(cfg.init_from)
    if dataclasses.replace(model_cfg, depthwise_impl=cfg.model.depthwise_impl) != cfg.model:
        raise SystemExit(f"error: --init-from {cfg.init_from} has model config {model_cfg}, the run wants {cfg.model}")
    return variables


def create_state(cfg: TrainConfig, mesh, tx):
    """Parameters drawn on the host, placed shard by shard; the rest created sharded by jit(init)."""
    host = initial_params(cfg)
    p_shard = param_sharding(mesh, host)
    params = jax.tree.map(lambda x, s: jax.make_array_from_callback(x.shape, s, lambda i: x[i]), host, p_shard)
    key = jax.random.key_data(jax.random.key(cfg.seed))

    def init(p):
        return TrainState(jnp.zeros((), jnp.int32), p, jax.tree.map(jnp.copy, p), tx.init(p), key)

    abstract = jax.eval_shape(init, params)
    shardings = state_shardings(abstract, mesh)
    return jax.jit(init, out_shardings=shardings)(params), shardings


def state_shardings(abstract, mesh):
    p = param_sharding(mesh, abstract.params)
    opt = jax.tree.map(lambda x: param_sharding(mesh, x) if x.ndim else replicated(mesh), abstract.opt_state)
    return TrainState(replicated(mesh), p, p, opt, replicated(mesh))


def restore_state(ckpt: Checkpointer, like: TrainState, shardings) -> TrainState:
    """The latest checkpoint placed on this run's shardings, whatever device count or mesh saved it."""
    abstract = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), like, shardings)
    return ckpt.restore(abstract)[0]


def make_batches(cfg: TrainConfig, split: str, train: bool, skip: int = 0):
    from nomad_jax.data.pipeline import iterate

    n = jax.process_count()
    if cfg.batch_size % n:
        raise SystemExit(f"error: batch_size {cfg.batch_size} is not divisible by {n} processes")
    return iterate(dataclasses.replace(cfg.data, image_size=cfg.model.image_size), split, cfg.batch_size // n,
                   seed=cfg.seed, train=train, process_index=jax.process_index(), process_count=n,
                   skip_batches=skip)


def to_global(batch: dict, sharding) -> dict:
    return {k: jax.make_array_from_process_local_data(sharding, batch[k]) for k in MODEL_KEYS}


def run_meta(cfg: TrainConfig) -> dict:
    from nomad_jax.data.registry import resolve

    spec = resolve(cfg.data.datasets[0])
    norm = Normalization(metric_waypoint_spacing=spec.metric_waypoint_spacing,
                         waypoint_spacing=cfg.data.waypoint_spacing)
    return {"format": META_FORMAT, "model": cfg.model.to_dict(), "normalization": norm.to_dict(),
            "train_config": json.loads(json.dumps(cfg.to_dict(), default=list)),
            "datasets": list(cfg.data.datasets)}


class Logger:
    """metrics.jsonl (one object per logged step), TensorBoard scalars, optional W&B; process 0 only."""

    def __init__(self, workdir: Path, cfg: TrainConfig, use_wandb: bool):
        self.on = jax.process_index() == 0
        self.file = open(workdir / "metrics.jsonl", "a") if self.on else None
        self.tb = self.wandb = None
        if self.on:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tensorboard"))
            if use_wandb:
                import wandb

                self.wandb = wandb.init(project="nomad_jax", config=cfg.to_dict(), dir=str(workdir))

    def log(self, step: int, metrics: dict) -> None:
        if not self.on:
            return
        self.file.write(json.dumps({"step": step, **metrics}) + "\n")
        self.file.flush()
        for k, v in metrics.items():
            self.tb.add_scalar(k, v, step)
        self.tb.flush()
        if self.wandb:
            self.wandb.log(metrics, step=step)

    def close(self) -> None:
        if self.file:
            self.file.close()
            self.tb.close()
        if self.wandb:
            self.wandb.finish()


def evaluate(cfg: TrainConfig, params, sharding) -> dict:
    """Test-split metrics with the reference's names, on the EMA weights."""
    from nomad_jax.evaluation.evaluators import DiffusionEvalLosses, SamplingMetrics

    losses_ev = DiffusionEvalLosses(cfg)
    sampling = SamplingMetrics(cfg) if cfg.eval_sampling and jax.process_count() == 1 else None
    batches = make_batches(cfg, "test", train=False)
    for _ in range(cfg.eval_batches):
        batch = next(batches, None)
        if not all_processes(batch is not None):
            break
        losses_ev.update(params, to_global(batch, sharding))
        if sampling is not None:
            sampling.update(params, batch)
    out = {**losses_ev.result(), **(sampling.result() if sampling is not None else {})}
    return {f"{k} (test)": v for k, v in out.items() if k != "num_samples"}


def train(cfg: TrainConfig, workdir: Path, resume: bool, use_wandb: bool = False,
          stop_at: int | None = None) -> dict:
    """Runs (or continues) a run to cfg.steps (or stops early after step `stop_at`, as if preempted
    there). Returns the last logged metrics."""
    from tqdm import tqdm

    mesh = make_mesh(cfg.fsdp)
    tx = make_optimizer(cfg)
    state, shardings = create_state(cfg, mesh, tx)
    ckpt = Checkpointer(workdir, cfg.keep_checkpoints, cfg.checkpoint_every)
    meta = run_meta(cfg)
    if resume and ckpt.latest_step() is not None:
        state = restore_state(ckpt, state, shardings)
    start = int(state.step)
    step_fn = jax.jit(lambda s, b: train_step(s, b, cfg, tx), donate_argnums=0,
                      in_shardings=(shardings, batch_sharding(mesh)), out_shardings=(shardings, replicated(mesh)))
    stop = Preemption()
    logger, sched = Logger(workdir, cfg, use_wandb), lr_schedule(cfg)
    batches = make_batches(cfg, "train", train=True, skip=start)
    if jax.process_count() > 1:  # compile everywhere first, then line up (see process_barrier)
        first = next(batches)
        step_fn = step_fn.lower(state, to_global(first, batch_sharding(mesh))).compile()
        process_barrier("train_step_compiled")
        batches = itertools.chain([first], batches)
    bar = tqdm(total=cfg.steps, initial=start, desc="train", unit="step", disable=jax.process_index() != 0)
    try:
        last = _loop(cfg, state, step_fn, batches, mesh, ckpt, meta, logger, sched, bar, stop, start,
                     min(stop_at or cfg.steps, cfg.steps))
    finally:
        bar.close()
        ckpt.close()
        logger.close()
    return last


def _loop(cfg, state, step_fn, batches, mesh, ckpt, meta, logger, sched, bar, stop, start, end) -> dict:
    """Steps start..end: log, evaluate, checkpoint; stop cleanly on preemption, loudly on NaN."""
    last, t_log = {}, time.perf_counter()
    for step in range(start, end):
        state, metrics = step_fn(state, to_global(next(batches), batch_sharding(mesh)))
        done = step + 1
        loss = float(metrics["loss"])
        if not np.isfinite(loss):
            ckpt.wait()
            raise FloatingPointError(f"loss is {loss} at step {done}; stopped without saving. The last good "
                                     f"checkpoint is step {ckpt.latest_step()} in {ckpt.dir}")
        if done % cfg.log_every == 0 or done == cfg.steps:
            dt, t_log = time.perf_counter() - t_log, time.perf_counter()
            last = {k: float(v) for k, v in metrics.items()} | {"lr": float(sched(step)),
                                                                 "samples_per_s": cfg.batch_size * cfg.log_every / dt}
            if done % cfg.eval_every == 0 or done == cfg.steps:
                last |= evaluate(cfg, state.ema_params, batch_sharding(mesh))
            logger.log(done, last)
            bar.set_postfix(loss=f"{loss:.4f}", diff=f"{last['diffusion_loss']:.4f}",
                            dist=f"{last['dist_loss']:.2f}", sps=f"{last['samples_per_s']:.1f}")
        bar.update(1)
        preempted = stop.reached(done)
        ckpt.save(done, state, meta, force=done == end or preempted)
        if preempted:
            print(f"\npreempted (SIGTERM): saved step {done}, exiting", file=sys.stderr)
            break
    return last


def main(argv=None) -> int:
    args = parse_args(argv)
    init_distributed(args.coordinator_address, args.num_processes, args.process_id)
    cfg = build_config(args)
    workdir = Path(args.workdir)
    check_workdir(workdir, args.resume)
    workdir.mkdir(parents=True, exist_ok=True)
    ensure_default_data(cfg)
    if jax.process_index() == 0:
        (workdir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2, default=list))
    last = train(cfg, workdir, args.resume, args.wandb)
    if jax.process_index() == 0:
        print(json.dumps({"workdir": str(workdir), **last}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
