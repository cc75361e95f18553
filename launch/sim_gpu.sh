#!/bin/bash
# The closed-loop recipe on one GPU (docs/results.md), then the closed-loop report on both
# held-out blocks of worlds:
#   launch/sim_gpu.sh [WORKDIR] [extra key=value overrides...]
# Resumable: run it again after an interruption. Needs `pip install -e . "jax[cuda12]"` and the simulator's
# system libraries (README). The 1000-episode dataset is generated on first use (~15 min).
set -euo pipefail
cd "$(dirname "$0")/.."
WORKDIR=${1:-runs/sim_large}; shift || true
python3 -m nomad_jax.train --config sim_large --workdir "$WORKDIR" --resume "$@"
for BLOCK in 0 1; do
  python3 -m nomad_jax.eval --checkpoint "$WORKDIR" --sim navigation --sim exploration --worlds "$BLOCK" \
    --num-batches 8 --out "$WORKDIR/eval_worlds$BLOCK"
done
