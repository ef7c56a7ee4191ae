#!/usr/bin/env bash
# The `hard` scenario (issue 19, item 4): the methods without learned vision on the `full`
# track, where dead reckoning drifts past what end-frame homing trusts. Flies `oracle`,
# `dead-reckoning` and `dead-reckoning --homing` over the default dataset's test routes and
# publishes their per-set table with 95 % route-bootstrap intervals and paired differences
# (docs/results/hard-$PRESET.md), with the target: dead-reckoning+homing at most 30 % SR@25.
#   bash benchmark/hard.sh              # default dataset (built if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
PRESET=${PRESET:-default}
DATA=out/$PRESET
OUT=out/hard/$PRESET
publish_command="PRESET=$PRESET bash benchmark/hard.sh"
uavnav=./target/release/uavnav
cargo build --release --quiet --bin uavnav
if [ ! -f "$DATA/manifest.json" ]; then
    $uavnav build --preset "$PRESET" --out "$DATA" >/dev/null
fi
mkdir -p "$OUT"
walls=()
fly() {  # fly NAME ARGS...: one run of the hard scenario on the full track
    local name=$1 start=$SECONDS
    shift
    echo "== $name" >&2
    $uavnav bench --dataset "$DATA" --scenario hard --track full --out "$OUT/$name" --overwrite "$@" >/dev/null
    walls+=("$name: $((SECONDS - start)) s")
}
fly oracle --model oracle
fly dead-reckoning --model dead-reckoning
fly dead-reckoning+homing --model dead-reckoning --homing
$uavnav report "$OUT/oracle" "$OUT/dead-reckoning" "$OUT/dead-reckoning+homing" --out "$OUT/report" --overwrite >/dev/null

# Every set of `hard` is disturbed: the pooled row is `w/`.
sr25=$(python3 - "$OUT/report/summary.csv" <<'PY'
import csv, sys
rows = [r for r in csv.DictReader(open(sys.argv[1])) if r["model"] == "dead-reckoning+homing" and r["set"] == "w/"]
print(" ".join(rows[0][k] for k in ("sr25", "sr25_lo", "sr25_hi", "flights")) if rows else "")
PY
)
table=$(cat "$OUT/report/table.md")
echo "$table"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    frames=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["counts"]["frames"])' "$DATA/manifest.json")
    echo "Dataset \`$DATA\` (preset \`$PRESET\`, $frames frames), scenario \`hard\` (benchmark/scenarios/hard.toml) on"
    echo "the \`full\` track. Wall time of each run on 2 threads: $(IFS=';'; echo "${walls[*]}" | sed 's/;/, /g')."
    echo
    echo "$table"
    echo
    python3 - $sr25 <<'PY'
import sys
if len(sys.argv) < 5:
    sys.exit("dead-reckoning+homing: no pooled row in summary.csv")
rate, lo, hi, flights = (float(v) for v in sys.argv[1:5])
print(f"dead-reckoning+homing: SR@25 {100 * rate:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] over {flights:.0f} flights "
      f"(target: at most 30 %: {'met' if rate <= 0.30 else 'MISSED'}).")
PY
})
publish "hard-$PRESET" "The \`hard\` scenario: what dead reckoning and homing reach without learned vision" <<<"$page"
