#!/usr/bin/env bash
# Retrieval: one SQL run over the target and prior embeddings into retrievals/<run>/.
# Submit: sbatch deploy/slurm/retrieve.sbatch
#SBATCH --job-name=flowret-retrieve
#SBATCH --cpus-per-task=8
#SBATCH --mem=8G
#SBATCH --time=04:00:00
#SBATCH --output=flowret-retrieve-%j.out
set -euo pipefail
# sbatch runs a spooled copy of this script: common.sh is found from the submit folder.
source "${FLOWRET_DEPLOY:-${SLURM_SUBMIT_DIR:-.}/deploy/slurm}/common.sh"
srun "$FLOWRET" retrieve --root "$FLOWRET_ROOT" --target target --prior "$FLOWRET_DATASET" \
    --run "$FLOWRET_MANIFEST" --delta 0.1 --method flow --threads "$SLURM_CPUS_PER_TASK" --json
