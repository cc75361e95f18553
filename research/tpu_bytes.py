"""Where the train step's bytes go on a TPU: compile the step for a slice (no TPU needed), write the
compile-only report, each program's HLO text and its fusions by bytes, for reading which passes move most.

    python research/tpu_bytes.py OUTDIR --config nomad --compile-only --topology v5e:2x2 batch_size=128
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv):
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    from nomad_jax import train
    from nomad_jax.training.batches import batch_spec
    from nomad_jax.training.compile_check import compile_check, summarize_hlo
    from nomad_jax.training.mesh import batch_sharding, make_mesh
    from nomad_jax.training.state import abstract_train_state
    from nomad_jax.training.step import compile_train_step
    from nomad_jax.training.topology import target

    args = train.parse_args(argv[1:])
    cfg = train.build_config(args)
    report = compile_check(cfg, args.topology)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    mesh = make_mesh(cfg.fsdp, target(args.topology).devices)
    state, shardings = abstract_train_state(cfg, mesh)
    compiled = compile_train_step(cfg, mesh, shardings, state, batch_spec(cfg, batch_sharding(mesh)))  # memoised
    for name, program in (("gradients", compiled.grads), ("update", compiled.update)):
        text = program.as_text()
        (out / f"{name}.hlo.txt").write_text(text)
        fusions = summarize_hlo(text, top=100000).fusions
        (out / f"{name}.fusions.tsv").write_text("".join(f"{b}\t{n}\t{k}\n" for b, n, k in fusions))
    per = report["per_step_per_chip"]
    print(json.dumps({"bytes_accessed": per["bytes_accessed"], "per_sample": per["bytes_accessed"] / report["batch"]["per_chip"],
                      "programs": {k: p["bytes_accessed"] for k, p in report["programs"].items()},
                      "parameters": report["parameters"], "estimate": report["estimate"]["samples_per_s_per_chip"],
                      "compile_s": report["compile_s"]}))


if __name__ == "__main__":
    main(sys.argv[1:])
