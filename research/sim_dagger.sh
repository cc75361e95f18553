#!/bin/bash
# DAgger rounds on top of a trained closed-loop run (issue 14; docs/results.md, "Corrections from the
# policy's own states"): each round lets the latest policy drive tasks in training worlds with expert
# branches (`python -m nomad_jax.sim.dagger`), fine-tunes it on the expert data plus every round's
# branches so far (aggregated, as DAgger does), and benchmarks it on both held-out blocks.
#   launch/sim_dagger.sh BASE_RUN [ROUNDS] [TASKS] [STEPS]
# BASE_RUN: a training workdir (e.g. runs/sim). Round r writes ${BASE_RUN}_dagger$r/{data,run,bench0,bench1}.
# Rerunning skips what is already there (each step's output is written only when complete). Round r
# collects with seed (earlier rounds in BASE_RUN's data) + r, so a recipe's own round 1 is not repeated.
# Ends with ${BASE_RUN}_dagger_rounds.png / .json: the base run (where its benchmarks are in
# ${BASE_RUN}_bench0/1 or ${BASE_RUN}/bench0/1) and every round side by side (`python -m research.compare`).
# On 2 CPU cores one round (66 drives, 2000 steps, both blocks) takes about 50 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
BASE=${1:?usage: launch/sim_dagger.sh BASE_RUN [ROUNDS] [TASKS] [STEPS]}
ROUNDS=${2:-2}; TASKS=${3:-60}; STEPS=${4:-2000}
# The base run's first dataset is the expert data; any others are earlier rounds' branches (a `train
# --config sim` workdir already holds its round 1), which stay in the aggregate.
read -r -a DATASETS <<< "$(python3 -c "import json, sys; print(' '.join(json.load(open(sys.argv[1]))['data']['datasets']))" "$BASE/config.json")"
EXPERT=${DATASETS[0]}; PRIOR=("${DATASETS[@]:1}")
TURN=$(python3 -c "import json, sys; from nomad_jax.data.registry import resolve; \
from pathlib import Path; p = Path(resolve(sys.argv[1]).path) / 'nomad_conversion.json'; \
print(json.loads(p.read_text()).get('expert_turn_speed', 0.0) if p.is_file() else 0.0)" "$EXPERT")
PREV=$BASE; SETS=("${PRIOR[@]}")
for R in $(seq 1 "$ROUNDS"); do
  OUT=${BASE}_dagger$R
  mkdir -p "$OUT"
  [ -f "$OUT/data/nomad_conversion.json" ] || python3 -m nomad_jax.sim.dagger "$OUT/data" --policy "$PREV" \
      --tasks "$TASKS" --seed $((${#SETS[@]} + 1)) --turn-speed "$TURN"
  SETS+=("$OUT/data")
  DATA="('$EXPERT',$(printf "'%s'," "${SETS[@]}"))"
  W=$(python3 -c "import sys; n = int(sys.argv[1]); print('(0.5,' + ','.join([str(0.5 / n)] * n) + ')')" ${#SETS[@]})
  # one fine-tune per round (dagger.rounds=0: the preset's own DAgger stage would collect a second round)
  python3 -m nomad_jax.train --config sim --workdir "$OUT/run" --resume --init-from "$PREV" --steps "$STEPS" \
      "data.datasets=$DATA" "data.weights=$W" lr=0.0001 warmup_steps=50 sim_eval.every=0 dagger.rounds=0
  PIDS=()
  for B in 0 1; do  # the two blocks side by side: each benchmark keeps about one core busy
    ( for K in navigation exploration; do
        [ -f "$OUT/bench$B/$K/report.json" ] || python3 -m nomad_jax.sim.benchmark "$K" --policy "$OUT/run" \
            --worlds "$B" --out "$OUT/bench$B/$K" > /dev/null
      done ) &
    PIDS+=($!)
  done
  for P in "${PIDS[@]}"; do wait "$P"; done
  PREV=$OUT/run
done
LABELS=("base=$BASE"); [ -d "${BASE}_bench0" ] && LABELS=("base=${BASE}_bench{block}")
for R in $(seq 1 "$ROUNDS"); do LABELS+=("round $R=${BASE}_dagger$R"); done
[ -d "${BASE}_bench0" ] || [ -d "$BASE/bench0" ] || LABELS=("${LABELS[@]:1}")
python3 -m research.compare "${BASE}_dagger_rounds.png" "${LABELS[@]}" > "${BASE}_dagger_rounds.json"
