#!/bin/bash
# Multi-node training on SLURM: one task per node, all GPUs of a node per task.
#   sbatch --nodes=4 launch/slurm.sbatch --config nomad --workdir /shared/runs/nomad --data recon
# jax.distributed.initialize() reads the SLURM environment (coordinator = first node).
#SBATCH --job-name=nomad_jax
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=48:00:00
#SBATCH --signal=TERM@120
set -euo pipefail
# SIGTERM 120 s before the time limit: the trainer saves a checkpoint and exits; requeue with --resume.
srun python -m nomad_jax.train --resume "$@"
