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
    from nomad_jax.training import step
    from nomad_jax.training.compile_check import compile_check, summarize_hlo

    args = train.parse_args(argv[1:])
    report = compile_check(train.build_config(args), args.topology)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (compiled,) = step._COMPILED.values()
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
