#!/bin/bash
# Train on every worker of a Cloud TPU VM pod slice:
#   launch/tpu_pod.sh TPU_NAME ZONE --config nomad --workdir gs://bucket/runs/nomad --data berkeley_gnm_recon
# The repository must be on each worker (same path); jax.distributed.initialize() is automatic on TPU.
# The run directory is in the bucket (checkpoints, config, metrics, TensorBoard), shared by the workers.
# Check the configuration first, on any host: python -m nomad_jax.train --config nomad --compile-only
#   --topology v5e:16x16 batch_size=8192 (docs/scaling.md).
set -euo pipefail
TPU=$1; ZONE=$2; shift 2
ARGS=$(printf '%q ' "$@")
gcloud compute tpus tpu-vm ssh "$TPU" --zone "$ZONE" --worker=all --command \
  "cd ~/nomad_jax && python3 -m pip install -q -e '.[tpu]' && python3 -m nomad_jax.train --resume $ARGS"
