#!/usr/bin/env bash
# Issue 40: a navigator for routes no one flew. One part per run, each published as its own
# page with its commit, so that parts can be flown in different sessions on one pinned commit:
#
#   PART=gallery-nav SEED=0 bash benchmark/navigator_generalize.sh
#   PART=gallery-nav-nd SEED=0 bash benchmark/navigator_generalize.sh
#
# PART=gallery-nav flies `gallery-nav` alone (no homing wrapper: it homes on the end frame by
# itself) on the `paper` track over `generalize` (each route its own start/end pair), the
# `default` scenario with scenario seed SEED. gallery-nav has no trained weights, so its seeds
# are the scenario's: start jitter, wind, altitude and image effects drawn anew. The page has
# the report's tables and what the failed flights did: how they ended (arrived, step limit,
# left the map) and how close they came to the end.
#
# PART=gallery-nav-nd flies it over another year's imagery: its gallery is the `nd` dataset's
# train split (built from the 2010 NAIP quad), and the `temporal` scenario is flown over the
# 2010 map and again over the 2015 one (`--flight-map`); the page has the drop, paired flight
# by flight, beside the angle-robust model's of docs/results/temporal-nd.md.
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
fly() {  # fly DIR ARGS...: one run of gallery-nav on the paper track, unless REUSE=1 finds it done
    local dir=$1
    shift
    if [ "$REUSE" = 1 ] && [ -f "$dir/results.json" ]; then
        echo "== reusing $dir" >&2
        return
    fi
    $uavnav bench --model gallery-nav --track paper --seed "$SEED" --out "$dir" --overwrite "$@" >/dev/null
}
case "$PART" in
    gallery-nav)
        fly "$run" --dataset "$DATA" --scenario "$SCENARIO"
        reports=("$run")
        ;;
    gallery-nav-nd)
        ND=${ND:-out/nd}
        MAPS=../shared/maps/nd
        if [ ! -f "$ND/manifest.json" ]; then
            $uavnav build --map "$MAPS/naip_nd_2010-06-29.tif" --preset nd --out "$ND" >/dev/null
        fi
        fly "$run-2010" --dataset "$ND" --scenario temporal
        fly "$run-2015" --dataset "$ND" --scenario temporal --flight-map "$MAPS/naip_nd_2015-09-26.tif"
        reports=("$run-2010" "$run-2015")
        run="$run-2015"
        ;;
    *)
        echo "PART=$PART: expected gallery-nav or gallery-nav-nd" >&2
        exit 2
        ;;
esac
wall=$((SECONDS - start))
$uavnav report "${reports[@]}" --out "$run-report" --overwrite >/dev/null
drop=""
if [ "$PART" = gallery-nav-nd ]; then
    drop=$(python3 - "$run-report/comparisons.csv" <<'PY'
"""gallery-nav over 2015 minus gallery-nav over 2010, SR@25, per set, from the report's pairs."""
import csv, sys

sys.path.insert(0, "benchmark")
from paired import oriented

A, B = "gallery-nav over naip_nd_2015-09-26.tif", "gallery-nav"
print("| Set | Flights | SR@25 2010 | SR@25 2015 | 2015 - 2010 | 95% interval | p (Holm) |")
print("|---|---|---|---|---|---|---|")
found = 0
for r in csv.DictReader(open(sys.argv[1])):
    o = oriented(r, A, B) if r["rate"] == "SR@25" else None
    if o is None:
        continue
    found += 1
    lo, hi = o["interval"] or (float("nan"),) * 2
    print(f"| {r['set']} | {r['flights']} | {100 * o['second']:.1f} % | {100 * o['first']:.1f} % | "
          f"{100 * o['difference']:+.1f} | [{100 * lo:+.1f}, {100 * hi:+.1f}] | {r['p_holm']} |")
if not found:
    sys.exit(f"{sys.argv[1]}: no SR@25 pair of {A!r} and {B!r}")
PY
)
fi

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
    if [ "$PART" = gallery-nav ]; then
        echo "\`gallery-nav\` alone on the \`paper\` track (no start, end or route coordinates), \`$SCENARIO\` scenario"
        echo "with seed $SEED, over \`$DATA\` (each test route its own start/end pair)."
    else
        echo "\`gallery-nav\` alone on the \`paper\` track, \`temporal\` scenario with seed $SEED, over \`$ND\` (built from"
        echo "the 2010 NAIP quad; its gallery is that dataset's train split), flown over the 2010 map and again"
        echo "over the 2015 one (\`--flight-map\`). SR@25 paired flight by flight (95 % interval of the difference:"
        echo "bootstrap over test routes; p Holm-adjusted over the report's comparisons):"
        echo
        echo "$drop"
        echo
        echo "The angle-robust model's drop on the same scenario, dataset and maps (with homing, on the \`full\`"
        echo "track) is in [temporal-nd.md](temporal-nd.md). The failed flights below are the 2015 run's."
    fi
    echo
    echo "It has no trained weights: its map is the train split's frames, and the seed is the scenario's."
    echo "Wall time on 2 threads: $wall s (the first run over a dataset also describes its gallery, cached after)."
    echo
    cat "$run-report/table.md"
    echo
    echo "## Failed flights"
    echo
    echo "$failures"
})
publish "navigator-generalize-$PART-s$SEED" "Navigator on unseen routes: $PART, scenario seed $SEED" <<<"$page"
