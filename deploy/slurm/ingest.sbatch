#!/usr/bin/env bash
# Ingest: one unit per TFRecord shard.
# A job array: task i runs the units at positions i, i + n, ... (flowret reads
# SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT and SLURM_ARRAY_TASK_MIN). A requeued or rerun
# task redoes only its unfinished units. Submit: sbatch deploy/slurm/ingest.sbatch
#SBATCH --job-name=flowret-ingest
#SBATCH --array=0-63
#SBATCH --cpus-per-task=2
#SBATCH --mem=2G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --output=flowret-ingest-%A_%a.out
set -euo pipefail
# sbatch runs a spooled copy of this script: common.sh is found from the submit folder.
source "${FLOWRET_DEPLOY:-${SLURM_SUBMIT_DIR:-.}/deploy/slurm}/common.sh"
srun "$FLOWRET" ingest --root "$FLOWRET_ROOT" --dataset "$FLOWRET_DATASET" --format rlds \
    --threads "$SLURM_CPUS_PER_TASK" --json "$FLOWRET_SOURCE"
