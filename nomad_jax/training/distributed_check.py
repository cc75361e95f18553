"""python -m nomad_jax.training.distributed_check [--coordinator-address H:P --num-processes N --process-id I]
       [--preset tiny] [--steps 2] [--fsdp F] [--cpu-devices D] [--out FILE] [KEY=VALUE ...]

A cluster smoke test: every process contributes its rows of one fixed synthetic global batch, and the
job runs real train steps on the global mesh. The losses must equal a single-process run's, which is
what `tests/test_training.py` checks with two CPU processes over loopback (`launch/local.py`), and with
parameters sharded over an FSDP axis of simulated CPU devices (`--cpu-devices 8 --fsdp 2`).
"""

from __future__ import annotations

import argparse
import json

import jax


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
    ap.add_argument("overrides", nargs="*", help="dotted key=value on the preset, e.g. fsdp_min_size=4096")
    return ap.parse_args(argv)


def run_check(cfg, steps: int) -> dict:
    """`steps` train steps on this process's rows of the fixed global batch; losses and gradient norms."""
    import jax.numpy as jnp

    from nomad_jax.training.batches import synthetic_batch, to_global
    from nomad_jax.training.mesh import batch_sharding, make_mesh
    from nomad_jax.training.processes import process_barrier
    from nomad_jax.training.state import create_state, lr_schedule
    from nomad_jax.training.step import compile_train_step

    mesh = make_mesh(cfg.fsdp)
    state, shardings = create_state(cfg, mesh)
    n, i = jax.process_count(), jax.process_index()
    rows = cfg.batch_size // n
    local = {k: v[i * rows:(i + 1) * rows] for k, v in synthetic_batch(cfg, cfg.batch_size).items()}
    batch = to_global(local, batch_sharding(mesh))
    sched = lr_schedule(cfg)
    step = compile_train_step(cfg, mesh, shardings, state, batch)
    process_barrier("distributed_check_compiled")
    layout = state.params.layout  # parameter leaves in the buffers split over fsdp
    sharded = sum(layout.groups[slot.group].sharded for slot in layout.slots)
    out = {"processes": n, "devices": jax.device_count(), "fsdp": cfg.fsdp, "sharded_param_leaves": sharded,
           "loss": [], "grad_norm": []}
    for k in range(steps):
        state, m = step(state, batch, jnp.float32(sched(k)))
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
    from nomad_jax.cli import parse_overrides
    from nomad_jax.training.config import apply_overrides, get_train_config
    from nomad_jax.training.processes import init_distributed

    init_distributed(args.coordinator_address, args.num_processes, args.process_id)
    over = parse_overrides(args.overrides) | ({} if args.fsdp is None else {"fsdp": args.fsdp})
    cfg = apply_overrides(get_train_config(args.preset), over)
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
