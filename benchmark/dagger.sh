#!/usr/bin/env bash
# DAgger for the angle-robust navigator (issue 19, item 1): a navigator that arrives without
# homing, on the `paper` track. Iteration 0 is the navigator of benchmark/navigator_table.sh
# (EPOCHS0 epochs on the dataset, MobileNetV2 features frozen). Iteration i flies every model of
# the iterations before it over the train routes (`train --dagger`, ROLLOUTS flights per route
# each, wind, altitude and weather drawn per flight), labels every view they visit with the
# oracle's heading (views past the end included, labelled back toward it), and trains on the
# dataset plus those views, starting from iteration i-1's weights (`--init`) for EPOCHS more
# epochs. Every iteration is flown alone (no homing) through SCENARIO; per training seed,
# `uavnav report` puts its iterations side by side with 95 % intervals over routes and paired
# differences, and the table, the per-set rows and the training logs are published to
# docs/results/dagger-$PRESET-$SCENARIO-s$SEED.md. Then benchmark/dagger_seeds.py reads every
# seed's page there (whichever day or machine it came from) and publishes the mean and range over
# the seeds to docs/results/dagger-$PRESET-$SCENARIO.md.
#
#   PRESET=default SCENARIO=default ITERATIONS=3 bash benchmark/dagger.sh
#   SEEDS="1 2" ... bash benchmark/dagger.sh          # one chain of iterations per training seed
#   SUMMARY_ONLY=1 PRESET=default SCENARIO=default bash benchmark/dagger.sh   # the summary alone
#
# A model directory with a finished training is reused (delete it to retrain; a model trained
# again loses its runs too). An interrupted training continues exactly from its resume point
# (`train --resume`, which refuses one of another recipe or inputs). REUSE=1 keeps the bench
# runs that finished and finishes an interrupted one (`bench --resume`). On 2 cores and
# `default`: iteration 0 trains about 40 min; iteration i flies its rollouts (the earlier
# iterations' flights come back from the feature cache) and trains one epoch over the dataset
# and every rollout frame so far, 20 to 40 min as the frames add up; each run of the scenario
# takes 15 to 25 min.
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
PRESET=${PRESET:-quick}
SCENARIO=${SCENARIO:-quick}
ITERATIONS=${ITERATIONS:-3}  # on `default`, two met the targets on seed 0, seed 1 needed three
SEEDS=${SEEDS:-0}
EPOCHS0=${EPOCHS0:-3}
T0=${T0:-3}
EPOCHS=${EPOCHS:-1}
LR=${LR:-5e-4}
ROLLOUTS=${ROLLOUTS:-1}
REUSE=${REUSE:-0}
SUMMARY_ONLY=${SUMMARY_ONLY:-0}
DATA=${DATA:-out/$PRESET}
OUT=${OUT:-out/dagger/$PRESET-$SCENARIO}
summary() {  # the mean over every seed's page of this preset and scenario
    publish_command="SUMMARY_ONLY=1 PRESET=$PRESET SCENARIO=$SCENARIO bash benchmark/dagger.sh"
    local table  # read first, so that a failure publishes nothing
    table=$(python3 benchmark/dagger_seeds.py "docs/results/dagger-$PRESET-$SCENARIO")
    echo "$table" | publish "dagger-$PRESET-$SCENARIO" "DAgger iterations over training seeds: \`$PRESET\` dataset, \`$SCENARIO\` scenario"
}
if [ "$SUMMARY_ONLY" = 1 ]; then
    summary
    exit
fi
uavnav=./target/release/uavnav
cargo build --release --quiet --bin uavnav
if [ ! -f "$DATA/manifest.json" ]; then
    $uavnav build --preset "$PRESET" --out "$DATA" >/dev/null
fi
mkdir -p "$OUT"
finished() {  # finished DIR N: DIR holds a training of N epochs
    [ -f "$1/log.csv" ] && [ "$(tail -n +2 "$1/log.csv" | wc -l)" -ge "$2" ]
}
fly() {  # fly MODEL_DIR: the scenario flown by the model alone, unless REUSE=1 finds it done
    local dir=$1 name mode=--overwrite
    name=$(basename "$dir")
    runs+=("$OUT/$name")
    if [ "$REUSE" = 1 ] && [ -f "$OUT/$name/results.json" ]; then
        echo "== $name: reusing $OUT/$name" >&2
        return
    fi
    if [ "$REUSE" = 1 ] && [ -f "$OUT/.$name.staging/journal.jsonl" ]; then
        # An interrupted run: bench finishes it, and refuses a journal of other weights.
        mode=--resume
    fi
    echo "== flying $name through $SCENARIO ($mode)" >&2
    $uavnav bench --dataset "$DATA" --model "candle:$dir" --scenario "$SCENARIO" --out "$OUT/$name" $mode \
        | sed -n '/^benched/p' >&2
}
train_model() {  # train_model DIR EPOCHS TRAIN_ARGS...: DIR trained, unless it is already
    local dir=$1 epochs=$2 start output resume=()
    shift 2
    finished "$dir" "$epochs" && return
    if [ -f "$dir/resume.safetensors" ]; then
        resume=(--resume)
        echo "== training $dir: continuing from its resume point" >&2
    else
        forget "$dir"
        echo "== training $dir" >&2
    fi
    start=$SECONDS
    output=$($uavnav train --dataset "$DATA" --model angle-robust --out "$dir" --epochs "$epochs" "${resume[@]}" "$@")
    echo "$output" | tail -n 1 >&2
    echo "$((SECONDS - start))" >"$dir/training_wall_s"
    # The wall time is then the last session's; the page says where that session began.
    echo "$output" | sed -n 's/^\(resumed exactly at epoch [0-9]*, batch [0-9]* of [0-9]*\).*/\1/p' >"$dir/training_resumed"
}
forget() {  # forget MODEL_DIR: the model and its runs, before it is trained again
    rm -rf "$1" "$OUT/$(basename "$1")" "$OUT/.$(basename "$1").staging"
}
run_walls() {  # run_walls RUN_DIR...: each bench run's wall time and threads, from its results.json
    python3 -c '
import json, os, sys
parts = []
for path in sys.argv[1:]:
    timing = json.load(open(os.path.join(path, "results.json")))["timing"]
    part = "%s: %.0f s on %d threads" % (os.path.basename(path), timing["wall_s"], timing["threads"])
    if timing.get("resumed_flights"):  # the wall time of a resumed run is its last session only
        part += " (after resuming %d journaled flights)" % timing["resumed_flights"]
    parts.append(part)
print(", ".join(parts))' "$@"
}
seed_page() {  # seed_page SEED: the report of that seed's chain, and its trainings
    local seed=$1 frames walls note i s dir wall
    frames=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["counts"]["frames"])' "$DATA/manifest.json")
    walls=$(run_walls "${runs[@]}")
    echo "Dataset \`$DATA\` (preset \`$PRESET\`, $frames frames), scenario \`$SCENARIO\`, every model flown alone (no"
    echo "homing, the \`paper\` track's inputs). Iteration 0: \`train --model angle-robust --epochs $EPOCHS0 --t0 $T0\`"
    echo "(MobileNetV2 features frozen). Iteration i: \`train --init <iteration i-1> --dagger <iteration 0> ..."
    echo "--dagger <iteration i-1> --dagger-rollouts $ROLLOUTS --epochs $EPOCHS --t0 $EPOCHS --lr $LR\`, on the dataset plus"
    echo "the views the earlier iterations' models visited, labelled with the oracle's heading. Wall time of each"
    echo "run, as its results.json records it (reused runs included): $walls."
    echo
    cat "$OUT/report-s$seed/table.md"
    echo
    echo "## Training"
    for note in "${training[@]}"; do
        IFS='|' read -r i s dir <<<"$note"
        wall="$(cat "$dir/training_wall_s" 2>/dev/null || echo "?") s"
        if [ -s "$dir/training_resumed" ]; then
            wall="$wall in its last session (it $(cat "$dir/training_resumed"))"
        fi
        frames=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1])).get("rollout_frames", 0))' "$dir/config.json")
        echo
        echo "Iteration $i, seed $s (\`$dir\`): $frames rollout frames, training wall time $wall:"
        echo
        training_log_table "$dir"
    done
}
for seed in $SEEDS; do
    runs=()
    training=()
    suffix=""
    [ "$seed" = 0 ] || suffix="-s$seed"
    previous=("out/models/$PRESET-angle-robust-e$EPOCHS0-t$T0$suffix")
    train_model "${previous[0]}" "$EPOCHS0" --t0 "$T0" --seed "$seed"
    training+=("0|$seed|${previous[0]}")
    fly "${previous[0]}"
    for i in $(seq 1 "$ITERATIONS"); do
        dir="out/models/$PRESET-dagger-s$seed-i$i"
        dagger=()
        for p in "${previous[@]}"; do dagger+=(--dagger "$p"); done
        train_model "$dir" "$EPOCHS" --t0 "$EPOCHS" --lr "$LR" --seed "$seed" --init "${previous[-1]}" "${dagger[@]}" \
            --dagger-rollouts "$ROLLOUTS"
        training+=("$i|$seed|$dir")
        fly "$dir"
        previous+=("$dir")
    done
    $uavnav report "${runs[@]}" --out "$OUT/report-s$seed" --overwrite >/dev/null
    page=$(set -e; seed_page "$seed")  # built first, so that a failing step publishes nothing
    publish_command="PRESET=$PRESET SCENARIO=$SCENARIO ITERATIONS=$ITERATIONS SEEDS='$seed' EPOCHS0=$EPOCHS0 T0=$T0 EPOCHS=$EPOCHS LR=$LR ROLLOUTS=$ROLLOUTS REUSE=$REUSE bash benchmark/dagger.sh"
    echo "$page" | publish "dagger-$PRESET-$SCENARIO-s$seed" "DAgger iterations: \`$PRESET\` dataset, \`$SCENARIO\` scenario"
done
summary
