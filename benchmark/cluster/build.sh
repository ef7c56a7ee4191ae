#!/usr/bin/env bash
# A dataset build spread over a Slurm job array, one task per shard (`uavnav build --shard`),
# then the merge (`uavnav build-merge`), which writes the dataset a one-machine build writes:
#
#   sbatch --array=0-7 --export=ALL,SHARDS=8,RUN=/shared/builds/county,BUILD="--preset default --map /shared/maps/county.vrt" benchmark/cluster/build.sh
#   sbatch --dependency=afterok:JOBID --export=ALL,RUN=/shared/builds/county,OUT=/shared/data/county benchmark/cluster/build.sh merge
#
# --array must be 0-(SHARDS-1); BUILD holds the `uavnav build` arguments (split on spaces), the
# same for every task. Each task writes RUN/part-INDEX, renamed into place once complete, so a
# task Slurm requeues (--requeue) renders its part again and a finished part is left alone.
# INDEX falls back to JOB_COMPLETION_INDEX (Kubernetes Indexed Job) or SLURM_ARRAY_TASK_ID.
# Other settings: THREADS (default: the task's cores), UAVNAV (the binary, default `uavnav` on
# PATH), OVERWRITE=1 (merge over an existing OUT).
#SBATCH --job-name=uavnav-build
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=04:00:00
#SBATCH --requeue
set -euo pipefail
: "${RUN:?set RUN to the shared folder of the parts}"
uavnav=${UAVNAV:-uavnav}
if [ "${1:-}" = merge ]; then
    : "${OUT:?set OUT to the dataset folder to write}"
    shopt -s nullglob
    parts=("$RUN"/part-*)
    if [ "${#parts[@]}" -eq 0 ]; then
        echo "build.sh merge: no part-* folder in $RUN" >&2
        exit 2
    fi
    overwrite=()
    [ "${OVERWRITE:-0}" = 1 ] && overwrite=(--overwrite)
    exec "$uavnav" build-merge "${parts[@]}" --out "$OUT" "${overwrite[@]}"
fi
: "${SHARDS:?set SHARDS to the number of shards}"
index=${INDEX:-${JOB_COMPLETION_INDEX:-${SLURM_ARRAY_TASK_ID:-}}}
if [ -z "$index" ]; then
    echo "build.sh: no shard index: set INDEX, or run as a Slurm array task or a Kubernetes Indexed Job" >&2
    exit 2
fi
out="$RUN/part-$index"
if [ -f "$out/part.json" ]; then
    echo "part $index/$SHARDS: already rendered in $out"
    exit 0
fi
mkdir -p "$RUN"
args=(build --shard "$index/$SHARDS" --out "$out")
threads=${THREADS:-${SLURM_CPUS_PER_TASK:-}}
if [ -n "$threads" ]; then
    args+=(--threads "$threads")
fi
# shellcheck disable=SC2206 # BUILD is a list of arguments, split on purpose
extra=(${BUILD:-})
exec "$uavnav" "${args[@]}" "${extra[@]}"
