#!/usr/bin/env bash
# One shard of a benchmark run spread over a cluster: `uavnav bench --shard INDEX/SHARDS` into
# RUN/shard-INDEX on storage every task sees. Kubernetes (k8s-job.yaml) and Slurm (slurm.sh)
# both run this script; `merge.sh` puts the shards together.
#
#   RUN=/shared/runs/mine SHARDS=8 INDEX=3 DATASET=/shared/data/default MODEL=matcher \
#     EXTRA="--candidates 9" bash benchmark/cluster/shard.sh
#
# INDEX falls back to JOB_COMPLETION_INDEX (Kubernetes Indexed Job) or SLURM_ARRAY_TASK_ID.
# A task that is retried after being killed (preemption, node loss) resumes its shard's
# journal instead of starting over; a shard already finished is left as it is.
# Other settings: SCENARIO (default `default`), THREADS (default: all cores of the task),
# UAVNAV (the binary, default `uavnav` on PATH), EXTRA (more `bench` arguments, split on spaces).
set -euo pipefail
index=${INDEX:-${JOB_COMPLETION_INDEX:-${SLURM_ARRAY_TASK_ID:-}}}
: "${RUN:?set RUN to the shared run folder}" "${SHARDS:?set SHARDS to the number of shards}"
: "${DATASET:?set DATASET to the dataset folder}" "${MODEL:?set MODEL to the model to score}"
if [ -z "$index" ]; then
    echo "shard.sh: no shard index: set INDEX, or run as a Kubernetes Indexed Job or a Slurm array task" >&2
    exit 2
fi
uavnav=${UAVNAV:-uavnav}
out="$RUN/shard-$index"
if [ -f "$out/results.json" ]; then
    echo "shard $index/$SHARDS: already finished in $out"
    exit 0
fi
mkdir -p "$RUN"
args=(bench --dataset "$DATASET" --model "$MODEL" --scenario "${SCENARIO:-default}" --shard "$index/$SHARDS" --out "$out")
if [ -n "${THREADS:-}" ]; then
    args+=(--threads "$THREADS")
fi
if [ -f "$RUN/.shard-$index.staging/journal.jsonl" ]; then
    args+=(--resume)
fi
# shellcheck disable=SC2206 # EXTRA is a list of arguments, split on purpose
extra=(${EXTRA:-})
exec "$uavnav" "${args[@]}" "${extra[@]}"
