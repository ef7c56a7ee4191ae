#!/usr/bin/env bash
# Merges the shards of a cluster run (shard.sh) into one: `uavnav report` refuses a missing or
# repeated shard by name, so a merge of an unfinished run fails instead of scoring part of it.
#
#   RUN=/shared/runs/mine bash benchmark/cluster/merge.sh     # writes RUN/report
set -euo pipefail
: "${RUN:?set RUN to the shared run folder}"
uavnav=${UAVNAV:-uavnav}
shopt -s nullglob
shards=("$RUN"/shard-*)
if [ "${#shards[@]}" -eq 0 ]; then
    echo "merge.sh: no shard-* folder in $RUN" >&2
    exit 2
fi
exec "$uavnav" report "${shards[@]}" --out "$RUN/report" --overwrite
