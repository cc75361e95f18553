#!/usr/bin/env bash
# The demo preset trained on CPU with the accelerators' compute dtype (bfloat16) and with float32, same
# seed and steps, two seeds: the test metrics of each run's last evaluation (research/dtype_ab.py).
#   bash research/dtype_ab.sh OUTDIR
set -euo pipefail
out=${1:?OUTDIR}
for seed in 0 1; do
  for dt in float32 bfloat16; do
    dir=$out/${dt}_seed$seed
    python3 -m nomad_jax.train --config demo --workdir "$dir" --resume seed=$seed compute_dtype=$dt \
      > "$out/${dt}_seed$seed.log" 2>&1
  done
done
python3 research/dtype_ab.py "$out"
