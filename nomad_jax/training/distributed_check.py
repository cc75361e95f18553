"""python -m nomad_jax.training.distributed_check [--coordinator-address H:P --num-processes N --process-id I]
       [--preset tiny] [--steps 2] [--fsdp F] [--cpu-devices D] [--out FILE]

A cluster smoke test: every process contributes its rows of one fixed synthetic global batch, and the
job runs real train steps on the global mesh. The losses must equal a single-process run's, which is
what `tests/test_training.py` checks with two CPU processes over loopback (`launch/local.py`), and with
parameters sharded over an FSDP axis of simulated CPU devices (`--cpu-devices 8 --fsdp 2`).
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np


def synthetic_batch(cfg, batch_size: int, seed: int = 0) -> dict:
    h, w = cfg.model.image_size
    rng = np.random.default_rng(seed)
    return {"obs": rng.integers(0, 255, (batch_size, cfg.model.num_frames, h, w, 3), np.uint8),
            "goal": rng.integers(0, 255, (batch_size, h, w, 3), np.uint8),
            "normalized_deltas": rng.uniform(-1, 1, (batch_size, cfg.model.len_traj_pred, 2)).astype(np.float32),
            "action_mask": rng.random(batch_size) < 0.8,
            "distance": rng.integers(1, 21, batch_size).astype(np.int32)}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.training.distributed_check", description=__doc__)
    ap.add_argument("--coordinator-address")
    ap.add_argument("--num-processes", type=int)
    ap.add_argument("--process-id", type=int)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--fsdp", type=int, help="devices per parameter shard (default: the preset's)")
    ap.add_argument("--cpu-devices", type=int, help="simulate this many CPU devices in each process")
    ap.add_argument("--out")
    ap.add_argument("--watchdog", type=float, default=0,
                    help="seconds after which every thread's stack is dumped to stderr and the process exits (status 1)")
    return ap.parse_args(argv)


def run_check(cfg, steps: int) -> dict:
    """`steps` train steps on this process's rows of the fixed global batch; losses and gradient norms."""
    from nomad_jax.train import create_state, to_global
    from nomad_jax.training.mesh import batch_sharding, make_mesh, replicated
    from nomad_jax.training.processes import process_barrier
    from nomad_jax.training.state import make_optimizer
    from nomad_jax.training.step import train_step

    mesh, tx = make_mesh(cfg.fsdp), make_optimizer(cfg)
    state, shardings = create_state(cfg, mesh, tx)
    n, i = jax.process_count(), jax.process_index()
    rows = cfg.batch_size // n
    local = {k: v[i * rows:(i + 1) * rows] for k, v in synthetic_batch(cfg, cfg.batch_size).items()}
    step = jax.jit(lambda s, b: train_step(s, b, cfg, tx), donate_argnums=0,
                   in_shardings=(shardings, batch_sharding(mesh)), out_shardings=(shardings, replicated(mesh)))
    step = step.lower(state, to_global(local, batch_sharding(mesh))).compile()
    process_barrier("distributed_check_compiled")
    sharded = sum(not s.is_fully_replicated for s in jax.tree.leaves(shardings.params))
    out = {"processes": n, "devices": jax.device_count(), "fsdp": cfg.fsdp, "sharded_param_leaves": sharded,
           "loss": [], "grad_norm": []}
    for _ in range(steps):
        state, m = step(state, to_global(local, batch_sharding(mesh)))
        out["loss"].append(float(m["loss"]))
        out["grad_norm"].append(float(m["grad_norm"]))
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.watchdog:  # a stuck collective otherwise just hangs silently; this says where
        import faulthandler

        faulthandler.dump_traceback_later(args.watchdog, exit=True)
    if args.cpu_devices:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    from nomad_jax.training.config import get_train_config
    from nomad_jax.training.processes import init_distributed

    init_distributed(args.coordinator_address, args.num_processes, args.process_id)
    cfg = get_train_config(args.preset, **({} if args.fsdp is None else {"fsdp": args.fsdp}))
    out = run_check(cfg, args.steps)
    if jax.process_index() == 0:
        text = json.dumps(out)
        print(text)
        if args.out:
            with open(args.out, "w") as f:
                f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
