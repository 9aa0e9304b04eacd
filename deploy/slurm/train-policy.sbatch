#!/usr/bin/env bash
# The policy: one training run on the retrieval manifest, checkpointed every 100 steps (a
# requeued job resumes), after policy-samples.sbatch prepared its samples with the same flags.
# Submit: sbatch deploy/slurm/train-policy.sbatch
#SBATCH --job-name=flowret-train-policy
#SBATCH --cpus-per-task=8
#SBATCH --mem=4G
#SBATCH --time=48:00:00
#SBATCH --requeue
#SBATCH --output=flowret-train-policy-%j.out
set -euo pipefail
# sbatch runs a spooled copy of this script: common.sh is found from the submit folder.
source "${FLOWRET_DEPLOY:-${SLURM_SUBMIT_DIR:-.}/deploy/slurm}/common.sh"
srun "$FLOWRET" train-policy --root "$FLOWRET_ROOT" --manifest "$FLOWRET_MANIFEST" --steps 20000 \
    --threads "$SLURM_CPUS_PER_TASK" --json
