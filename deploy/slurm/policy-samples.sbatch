#!/usr/bin/env bash
# The policy samples of the retrieval manifest, before one training run: one unit per frames
# file the manifest names. Keep the sample flags (--image-side, --flow-side, --chunk, --camera,
# --target-share) equal to train-policy.sbatch's: the training run then finds every unit done.
# A job array: task i runs the units at positions i, i + n, ... (flowret reads
# SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT and SLURM_ARRAY_TASK_MIN). A requeued or rerun
# task redoes only its unfinished units. Submit: sbatch deploy/slurm/policy-samples.sbatch
#SBATCH --job-name=flowret-policy-samples
#SBATCH --array=0-63
#SBATCH --cpus-per-task=2
#SBATCH --mem=2G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --output=flowret-policy-samples-%A_%a.out
set -euo pipefail
# sbatch runs a spooled copy of this script: common.sh is found from the submit folder.
source "${FLOWRET_DEPLOY:-${SLURM_SUBMIT_DIR:-.}/deploy/slurm}/common.sh"
srun "$FLOWRET" policy-samples --root "$FLOWRET_ROOT" --manifest "$FLOWRET_MANIFEST" \
    --threads "$SLURM_CPUS_PER_TASK" --json
