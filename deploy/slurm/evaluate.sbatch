#!/bin/bash
# A sharded `cbfd evaluate` as a Slurm array job (docs/scaling.md): task K runs shard
# K of N (`--shard auto/N` reads SLURM_ARRAY_TASK_ID) into $RESULTS. Then merge:
#
#   job=$(sbatch --parsable deploy/slurm/evaluate.sbatch)
#   sbatch --dependency=afterok:$job deploy/slurm/merge.sbatch
#
# --array and SHARDS must agree. tests/deploy.rs runs this script with bash, a tiny
# EPISODES and each SLURM_ARRAY_TASK_ID.
#SBATCH --job-name=cbfd-evaluate
#SBATCH --array=0-15
#SBATCH --cpus-per-task=2
#SBATCH --mem=512M
#SBATCH --time=02:00:00
set -euo pipefail
SHARDS=16
CBFD=${CBFD:-cbfd}
CONFIG=${CONFIG:-$HOME/cbfd/config/water_vehicle.toml}
EPISODES=${EPISODES:-625000}
RESULTS=${RESULTS:-$HOME/cbfd-results}
mkdir -p "$RESULTS"
"$CBFD" evaluate --config "$CONFIG" --episodes "$EPISODES" --seed 1 \
  --shard "auto/$SHARDS" --out "$RESULTS"
