#!/usr/bin/env bash
# Submits the whole pipeline from the repository root, each stage after the one before it
# has finished:
#   bash deploy/slurm/submit-all.sh
set -euo pipefail
dir="$(dirname "${BASH_SOURCE[0]}")"
ingest=$(sbatch --parsable "$dir/ingest.sbatch")
flow=$(sbatch --parsable --dependency=afterok:"$ingest" "$dir/flow.sbatch")
train=$(sbatch --parsable --dependency=afterok:"$flow" "$dir/train-vae.sbatch")
embed=$(sbatch --parsable --dependency=afterok:"$train" "$dir/embed.sbatch")
retrieve=$(sbatch --parsable --dependency=afterok:"$embed" "$dir/retrieve.sbatch")
samples=$(sbatch --parsable --dependency=afterok:"$retrieve" "$dir/policy-samples.sbatch")
policy=$(sbatch --parsable --dependency=afterok:"$samples" "$dir/train-policy.sbatch")
echo "submitted: ingest $ingest, flow $flow, train-vae $train, embed $embed, retrieve $retrieve, policy-samples $samples, train-policy $policy"
