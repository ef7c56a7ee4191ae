#!/usr/bin/env bash
# End-frame homing's registration on a dataset's train-split routes (never the test split the
# benchmark flies): benchmark/homing_calibrate.rs on the `quick` dataset, built first if
# missing. Publishes docs/results/homing-calibrate.md (benchmark/publish.sh).
#   bash benchmark/homing_calibrate.sh [DATASET]
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
DATA=${1:-out/quick}
publish_command="bash benchmark/homing_calibrate.sh${1:+ $1}"
cargo build --release --quiet --bin uavnav --example homing_calibrate
if [ ! -f "$DATA/manifest.json" ]; then
    ./target/release/uavnav build --preset quick --out "$DATA"
fi
output=$(./target/release/examples/homing_calibrate "$DATA")
echo "$output"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "Views rendered around the ends of the train-split routes of \`$DATA\`:"
    echo
    echo '```'
    echo "$output"
    echo '```'
})
publish homing-calibrate "End-frame homing: registration on train-split views" <<<"$page"
