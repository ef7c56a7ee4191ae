#!/usr/bin/env bash
# Issue 40: a navigator for routes no one flew. One part per run, each published as its own
# page with its commit, so that parts can be flown in different sessions on one pinned commit:
#
#   PART=gallery-nav SEED=0 bash benchmark/navigator_generalize.sh
#   PART=gallery-nav-nd SEED=0 bash benchmark/navigator_generalize.sh
#   PART=references SEED=0 bash benchmark/navigator_generalize.sh
#   PART=summary bash benchmark/navigator_generalize.sh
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
#
# PART=references flies the reference models on the same flights as gallery-nav's part of
# that seed (flying that part too unless REUSE=1 finds it): the paper's angle-robust navigator,
# the classifier (both trained here with training seed SEED) and the matcher alone on the
# `paper` track, and `gallery-fix` with homing on the `full` track as the ceiling; the page
# has gallery-nav minus each of them, paired flight by flight.
#
# Publishes docs/results/navigator-generalize-$PART-s$SEED.md. REUSE=1 keeps a finished run or
# training, and finishes one killed with its session (bench --resume, train --resume).
# PART=summary flies nothing: it makes docs/results/navigator-generalize.md from the parts'
# pages of one commit (benchmark/navigator_generalize_summary.py).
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
if [ "$PART" = summary ]; then
    # Only pages, no flights: the parts of one commit (the newest page's, or COMMIT=).
    publish_command="PART=summary${COMMIT:+ COMMIT=$COMMIT} bash benchmark/navigator_generalize.sh"
    page=$(python3 benchmark/navigator_generalize_summary.py docs/results ${COMMIT:+--commit "$COMMIT"})
    publish navigator-generalize "Navigator on unseen routes: the summary of its parts" <<<"$page"
    exit 0
fi
uavnav=./target/release/uavnav
cargo build --release --quiet --bin uavnav
if [ ! -f "$DATA/manifest.json" ]; then
    $uavnav build --preset generalize --out "$DATA" >/dev/null
fi
run="$OUT/$PART-s$SEED"
mkdir -p "$OUT"
bench_run() {  # bench_run DIR ARGS...: one bench run with scenario seed SEED, unless REUSE=1 finds it done
    local dir=$1
    shift
    if [ "$REUSE" = 1 ] && [ -f "$dir/results.json" ]; then
        echo "== reusing $dir" >&2
        return
    fi
    # A run killed with its session (the machine's jobs end with it) left its journal: finish it.
    local staging
    staging="$(dirname "$dir")/.$(basename "$dir").staging/journal.jsonl"
    if [ "$REUSE" = 1 ] && [ -f "$staging" ]; then
        echo "== resuming $dir" >&2
        $uavnav bench --seed "$SEED" --out "$dir" --resume "$@" >/dev/null
        return
    fi
    echo "== $dir" >&2
    $uavnav bench --seed "$SEED" --out "$dir" --overwrite "$@" >/dev/null
}
fly() {  # fly DIR ARGS...: gallery-nav on the paper track
    local dir=$1
    shift
    bench_run "$dir" --model gallery-nav --track paper "$@"
}
trainings=()
train_once() {  # train_once DIR EPOCHS ARGS...: trains into DIR unless a finished training is there
    local dir=$1 epochs=$2 start=$SECONDS before=0 resume=()
    shift 2
    if [ -f "$dir/log.csv" ] && [ "$(tail -n +2 "$dir/log.csv" | wc -l)" -ge "$epochs" ]; then
        trainings+=("$dir")
        return
    fi
    if [ "$REUSE" = 1 ] && [ -f "$dir/resume.safetensors" ]; then
        # A training killed with its session continues exactly from its last resume point
        # (train leaves one every 10 minutes); its earlier time is in training_wall_s.
        echo "== resuming the training $dir" >&2
        before=$(cat "$dir/training_wall_s" 2>/dev/null || echo 0)
        resume=(--resume)
    else
        rm -rf "$dir"
        echo "== training $dir" >&2
        mkdir -p "$dir"
    fi
    # The wall time so far, every minute, so that a killed training leaves it.
    (while sleep 60 && kill -0 $$ 2>/dev/null; do echo "$((before + SECONDS - start))" >"$dir/training_wall_s"; done) &
    local ticker=$!
    $uavnav train --dataset "$DATA" --out "$dir" --epochs "$epochs" --seed "$SEED" "${resume[@]}" "$@" >/dev/null
    kill "$ticker" 2>/dev/null || true
    echo "$((before + SECONDS - start))" >"$dir/training_wall_s"
    trainings+=("$dir")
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
    references)
        EPOCHS=${EPOCHS:-3}
        T0=${T0:-3}
        CLASSIFIER_EPOCHS=${CLASSIFIER_EPOCHS:-10}
        CANDIDATES=${CANDIDATES:-9}
        publish_command="PART=$PART SEED=$SEED EPOCHS=$EPOCHS T0=$T0 CLASSIFIER_EPOCHS=$CLASSIFIER_EPOCHS CANDIDATES=$CANDIDATES REUSE=$REUSE bash benchmark/navigator_generalize.sh"
        navigator="out/models/generalize-angle-robust-e$EPOCHS-t$T0-s$SEED"
        classifier="out/models/generalize-classifier-e$CLASSIFIER_EPOCHS-s$SEED"
        train_once "$navigator" "$EPOCHS" --model angle-robust --t0 "$T0"
        train_once "$classifier" "$CLASSIFIER_EPOCHS" --model classifier
        # The same scenario seed as gallery-nav's part of this seed: the same flights, paired.
        fly "$OUT/gallery-nav-s$SEED" --dataset "$DATA" --scenario "$SCENARIO"
        bench_run "$run-angle-robust" --dataset "$DATA" --scenario "$SCENARIO" --model "candle:$navigator"
        bench_run "$run-classifier" --dataset "$DATA" --scenario "$SCENARIO" --model "candle:$classifier"
        bench_run "$run-matcher" --dataset "$DATA" --scenario "$SCENARIO" --model matcher --candidates "$CANDIDATES"
        bench_run "$run-gallery-fix" --dataset "$DATA" --scenario "$SCENARIO" --model gallery-fix --track full --homing
        reports=("$OUT/gallery-nav-s$SEED" "$run-angle-robust" "$run-classifier" "$run-matcher" "$run-gallery-fix")
        ;;
    *)
        echo "PART=$PART: expected gallery-nav, gallery-nav-nd or references" >&2
        exit 2
        ;;
esac
# The runs' own wall times (a reused or resumed run's are not this invocation's).
wall=$(python3 - "${reports[@]}" <<'PY'
"""Each run's wall time from its results, and the flights it took from an interrupted run."""
import json, os, sys

parts = []
for run in sys.argv[1:]:
    timing = json.load(open(os.path.join(run, "results.json")))["timing"]
    note = f"{os.path.basename(run)}: {timing['wall_s']:.0f} s"
    if timing.get("resumed_flights"):
        note += f" (resumed: {timing['resumed_flights']} flights from an interrupted run, whose time is not counted)"
    parts.append(note)
print("; ".join(parts))
PY
)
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

pairs=""
if [ "$PART" = references ]; then
    pairs=$(python3 - "$run-report/comparisons.csv" <<'PY'
"""gallery-nav minus each reference, SR@25, per set, from the report's pairs."""
import csv, sys

sys.path.insert(0, "benchmark")
from paired import oriented

rows = list(csv.DictReader(open(sys.argv[1])))
others = sorted({name for r in rows for name in (r["a"], r["b"])} - {"gallery-nav"})
print("| gallery-nav minus | Set | Flights | SR@25 gallery-nav | SR@25 other | difference | 95% interval | p (Holm) |")
print("|---|---|---|---|---|---|---|---|")
for other in others:
    for r in rows:
        o = oriented(r, "gallery-nav", other) if r["rate"] == "SR@25" else None
        if o is None:
            continue
        lo, hi = o["interval"] or (float("nan"),) * 2
        print(f"| {other} | {r['set']} | {r['flights']} | {100 * o['first']:.1f} % | {100 * o['second']:.1f} % | "
              f"{100 * o['difference']:+.1f} | [{100 * lo:+.1f}, {100 * hi:+.1f}] | {r['p_holm']} |")
PY
)
    training=$(for dir in "${trainings[@]}"; do
        echo
        echo "\`$dir\`, training wall time $(cat "$dir/training_wall_s" 2>/dev/null || echo "?") s:"
        echo
        training_log_table "$dir"
    done)
    failed_run="$OUT/gallery-nav-s$SEED"
else
    failed_run="$run"
fi

failures=$(python3 - "$failed_run/results.json" <<'PY'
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
    elif [ "$PART" = references ]; then
        echo "The references beside \`gallery-nav\` on \`$DATA\` (each test route its own start/end pair), the"
        echo "\`$SCENARIO\` scenario with seed $SEED, so that every run flies the same flights and is paired with"
        echo "gallery-nav's flight by flight. Alone on the \`paper\` track: the paper's angle-robust navigator"
        echo "(\`uavnav train --model angle-robust --epochs $EPOCHS --t0 $T0 --seed $SEED\`, MobileNetV2 frozen), the"
        echo "classifier (\`--model classifier --epochs $CLASSIFIER_EPOCHS --seed $SEED\`) and the matcher ($CANDIDATES"
        echo "candidates per step). \`gallery-fix\` with homing on the \`full\` track (it is given the start, the end"
        echo "and the route) is the ceiling. gallery-nav minus each of them (95 % interval of the difference:"
        echo "bootstrap over test routes; p Holm-adjusted over the report's comparisons):"
        echo
        echo "$pairs"
        echo
        echo "The failed flights below are gallery-nav's."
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
    echo "gallery-nav has no trained weights: its map is the train split's frames, and the seed is the scenario's."
    echo "Wall time on 2 threads: $wall. The first run over a dataset also describes its gallery, cached after."
    echo
    cat "$run-report/table.md"
    echo
    if [ "$PART" = references ]; then
        echo "## Training"
        echo "$training"
        echo
    fi
    echo "## Failed flights"
    echo
    echo "$failures"
})
publish "navigator-generalize-$PART-s$SEED" "Navigator on unseen routes: $PART, scenario seed $SEED" <<<"$page"
