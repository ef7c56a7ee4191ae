#!/usr/bin/env bash
# A Slurm job array, one task per shard (see shard.sh for the settings):
#
#   sbatch --array=0-7 --export=ALL,SHARDS=8,RUN=/shared/runs/mine,DATASET=/shared/data/default,MODEL=matcher,EXTRA="--candidates 9" benchmark/cluster/slurm.sh
#   sbatch --dependency=afterok:JOBID --export=ALL,RUN=/shared/runs/mine benchmark/cluster/merge.sh
#
# --array must be 0-(SHARDS-1). A task Slurm requeues (--requeue) resumes its journal.
#SBATCH --job-name=uavnav-bench
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=02:00:00
#SBATCH --requeue
set -euo pipefail
: "${SLURM_ARRAY_TASK_ID:?run me as a job array: sbatch --array=0-N ...}"
export THREADS=${THREADS:-${SLURM_CPUS_PER_TASK:-}}
# sbatch runs a copy of this script from its spool folder: find the repository by the
# submit folder (sbatch from the repository root) or UAVNAV_REPO.
exec bash "${UAVNAV_REPO:-${SLURM_SUBMIT_DIR:-.}}/benchmark/cluster/shard.sh"
