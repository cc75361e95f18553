#!/bin/bash
# Speed on one GPU (docs/performance.md): the `nomad` train step at batch 256 in float32 and
# bfloat16 activations (samples/s, step time, compile time, XLA's FLOP rate and its fraction of the card's
# peak), then the robot's ticks on JAX. One JSON object per line in OUT:
#   launch/bench_gpu.sh [OUT]          (default runs/bench_gpu.jsonl; appends)
# Needs `pip install -e . "jax[cuda12]"`. The PyTorch reference on the same card is measured beside it by
# ../shared/refbench/side_by_side.sh where that harness is available; compare only numbers of one run.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/bench_gpu.jsonl}
mkdir -p "$(dirname "$OUT")"
one_line() { python3 -c "import json, sys; print(json.dumps(json.load(sys.stdin)))"; }
for DTYPE in float32 bfloat16; do
  python3 -m nomad_jax.bench train --preset nomad --batch-size 256 --steps 20 --compute-dtype "$DTYPE" | one_line >> "$OUT"
done
python3 -m nomad_jax.bench inference --preset nomad --onnx none --runs 50 | one_line >> "$OUT"
cat "$OUT"
