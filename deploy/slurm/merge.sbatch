#!/bin/bash
# Merges the shards of deploy/slurm/evaluate.sbatch (submit with
# --dependency=afterok on the array job); fails on a missing, doubled or foreign shard.
#SBATCH --job-name=cbfd-merge
#SBATCH --cpus-per-task=1
#SBATCH --time=00:10:00
set -euo pipefail
CBFD=${CBFD:-cbfd}
RESULTS=${RESULTS:-$HOME/cbfd-results}
"$CBFD" merge "$RESULTS" --out "$RESULTS/merged"
