#!/usr/bin/env bash
# Issue 40: a navigator for routes no one flew. One part per run, each published as its own
# page with its commit, so that parts can be flown in different sessions on one pinned commit:
#
#   PART=gallery-nav SEED=0 bash benchmark/navigator_generalize.sh
#
# PART=gallery-nav flies `gallery-nav` alone (no homing wrapper: it homes on the end frame by
# itself) on the `paper` track over `generalize` (each route its own start/end pair), the
# `default` scenario with scenario seed SEED. gallery-nav has no trained weights, so its seeds
# are the scenario's: start jitter, wind, altitude and image effects drawn anew. The page has
# the report's tables and what the failed flights did: how they ended (arrived, step limit,
# left the map) and how close they came to the end.
# Publishes docs/results/navigator-generalize-$PART-s$SEED.md. REUSE=1 keeps a finished run.
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
PART=${PART:-gallery-nav}
SEED=${SEED:-0}
SCENARIO=${SCENARIO:-default}
DATA=${DATA:-out/generalize}
REUSE=${REUSE:-0}
OUT=${OUT:-out/navigator_generalize}
publish_command="PART=$PART SEED=$SEED REUSE=$REUSE bash benchmark/navigator_generalize.sh"
uavnav=./target/release/uavnav
cargo build --release --quiet --bin uavnav
if [ ! -f "$DATA/manifest.json" ]; then
    $uavnav build --preset generalize --out "$DATA" >/dev/null
fi
run="$OUT/$PART-s$SEED"
mkdir -p "$OUT"
start=$SECONDS
case "$PART" in
    gallery-nav)
        if [ "$REUSE" = 1 ] && [ -f "$run/results.json" ]; then
            echo "== reusing $run" >&2
        else
            $uavnav bench --dataset "$DATA" --model gallery-nav --track paper --scenario "$SCENARIO" --seed "$SEED" \
                --out "$run" --overwrite >/dev/null
        fi
        ;;
    *)
        echo "PART=$PART: expected gallery-nav" >&2
        exit 2
        ;;
esac
wall=$((SECONDS - start))
$uavnav report "$run" --out "$run-report" --overwrite >/dev/null

failures=$(python3 - "$run/results.json" <<'PY'
"""How the flights ended, and how close the ones that did not arrive came to the end."""
import json, math, sys
from collections import Counter

flights = json.load(open(sys.argv[1]))["flights"]
ended = Counter(f["termination"]["kind"] for f in flights)
print("| ending | flights |")
print("|---|---|")
for kind, count in sorted(ended.items(), key=lambda kv: -kv[1]):
    print(f"| {kind} | {count} |")
missed = []
for f in flights:
    if f["termination"]["kind"] == "arrived":
        continue
    end = f["end"]
    closest = min(math.hypot(x - end[0], y - end[1]) for x, y in f["track_true"])
    missed.append((closest, f))
print()
if not missed:
    print("Every flight arrived.")
    sys.exit()
edges = [25, 100, 300, 1000, float("inf")]
print(f"Closest approach to the end of the {len(missed)} flights that did not arrive:")
print()
print("| closest approach | flights |")
print("|---|---|")
low = 0
for high in edges:
    count = sum(1 for c, _ in missed if low <= c < high)
    label = f"{low}-{high} m" if high != float("inf") else f"{low} m or more"
    print(f"| {label} | {count} |")
    low = high
routes = Counter(f["route_id"] for _, f in missed)
print()
print("Routes with flights that did not arrive (route: flights): "
      + ", ".join(f"{r}: {n}" for r, n in sorted(routes.items(), key=lambda kv: (-kv[1], kv[0]))) + ".")
PY
)
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "\`gallery-nav\` alone on the \`paper\` track (no start, end or route coordinates), \`$SCENARIO\` scenario"
    echo "with seed $SEED, over \`$DATA\` (each test route its own start/end pair). It has no trained weights:"
    echo "its map is the train split's frames, and the seed is the scenario's. Wall time of the run on 2"
    echo "threads: $wall s (the first run also describes the gallery, cached after)."
    echo
    cat "$run-report/table.md"
    echo
    echo "## Failed flights"
    echo
    echo "$failures"
})
publish "navigator-generalize-$PART-s$SEED" "Navigator on unseen routes: $PART, scenario seed $SEED" <<<"$page"
