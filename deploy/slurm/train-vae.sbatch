#!/usr/bin/env bash
# The motion VAE: one training run, checkpointed every 100 steps (a requeued job resumes).
# Submit: sbatch deploy/slurm/train-vae.sbatch
#SBATCH --job-name=flowret-train-vae
#SBATCH --cpus-per-task=8
#SBATCH --mem=4G
#SBATCH --time=48:00:00
#SBATCH --requeue
#SBATCH --output=flowret-train-vae-%j.out
set -euo pipefail
# sbatch runs a spooled copy of this script: common.sh is found from the submit folder.
source "${FLOWRET_DEPLOY:-${SLURM_SUBMIT_DIR:-.}/deploy/slurm}/common.sh"
srun "$FLOWRET" train-vae --root "$FLOWRET_ROOT" --dataset "$FLOWRET_DATASET" --steps 20000 \
    --threads "$SLURM_CPUS_PER_TASK" --json
