#!/usr/bin/env bash
# Multi-node GPU training under SLURM: one process per node, each driving all of its GPUs.
# jax.distributed.initialize() finds the coordinator, process count and rank from SLURM's variables.
#   sbatch launch/slurm_gpu.sbatch rae_nwm_b /shared/runs/rae_nwm_b --set data.token_cache=/shared/tokens
#SBATCH --job-name=rae-nwm
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=48:00:00
#SBATCH --signal=TERM@120
#SBATCH --requeue
#SBATCH --output=%x-%j.out
set -euo pipefail
CONFIG="${1:?config name, e.g. rae_nwm_b}"; WORKDIR="${2:?shared workdir}"; shift 2
cd "${SLURM_SUBMIT_DIR}"
# --signal=TERM@120 sends SIGTERM two minutes before the time limit: the loop saves and exits 0, and
# --requeue restarts the job, which resumes from that checkpoint (same workdir).
srun --kill-on-bad-exit=1 .venv/bin/python -m rae_nwm_jax.cli train --config "$CONFIG" --workdir "$WORKDIR" \
  --set mesh.data=-1 "$@"
