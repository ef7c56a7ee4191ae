#!/usr/bin/env bash
# The navigator table: train each listed model on a dataset (MobileNetV2 features frozen),
# fly it through a scenario with and without end-frame homing (`--homing`), fly `oracle`,
# `dead-reckoning` and `dead-reckoning --homing` beside them, and print the merged table
# (`uavnav report`: Table 1 layout, then a row per disturbance set).
#
#   bash benchmark/navigator_table.sh                      # quick dataset and scenario, all six models
#   PRESET=default SCENARIO=default MODELS=angle-robust EPOCHS=3 T0=3 bash benchmark/navigator_table.sh
#
# A model directory that already holds a finished training is reused (delete it to retrain);
# the dataset is built if missing. REUSE=1 keeps the results of a bench that already finished
# (same flights; only the report is made again). Training prints its time; each bench prints ms per step.
# The merged table, each model's per-epoch training log and the wall times are published to
# docs/results/navigator-$PRESET-$SCENARIO.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
PRESET=${PRESET:-quick}
SCENARIO=${SCENARIO:-quick}
EPOCHS=${EPOCHS:-4}
T0=${T0:-5}   # first cosine period; set it to EPOCHS for a short run that anneals
MODELS=${MODELS:-angle-robust backbone backbone-fc no-cph no-nph no-heads}
REUSE=${REUSE:-0}
DATA=${DATA:-out/$PRESET}
OUT=${OUT:-out/navigator_table/$PRESET-$SCENARIO}
publish_command="PRESET=$PRESET SCENARIO=$SCENARIO MODELS='$MODELS' EPOCHS=$EPOCHS T0=$T0 REUSE=$REUSE bash benchmark/navigator_table.sh"
uavnav=./target/release/uavnav
cargo build --release --quiet
if [ ! -f "$DATA/manifest.json" ]; then
    $uavnav build --preset "$PRESET" --out "$DATA"
fi
mkdir -p "$OUT"
runs=()
training_notes=()
for model in $MODELS; do
    dir="out/models/$PRESET-$model-e$EPOCHS-t$T0"
    if [ ! -f "$dir/log.csv" ] || [ "$(tail -n +2 "$dir/log.csv" | wc -l)" -lt "$EPOCHS" ]; then
        rm -rf "$dir"
        echo "== training $model on $DATA ($EPOCHS epochs)"
        start=$SECONDS
        $uavnav train --dataset "$DATA" --model "$model" --out "$dir" --epochs "$EPOCHS" --t0 "$T0" | tail -n 2
        echo "$((SECONDS - start))" >"$dir/training_wall_s"
    fi
    training_notes+=("$model|$dir")
    for homing in "" "--homing"; do
        name="$model${homing:++homing}"
        runs+=("$OUT/$name")
        if [ "$REUSE" = 1 ] && [ -f "$OUT/$name/results.json" ]; then
            echo "== $name: reusing $OUT/$name"
            continue
        fi
        echo "== $name, $SCENARIO scenario"
        $uavnav bench --dataset "$DATA" --model "candle:$dir" $homing --scenario "$SCENARIO" --out "$OUT/$name" --overwrite \
            | sed -n '/^benched/,/per step/p'
    done
done
for name in oracle dead-reckoning dead-reckoning+homing; do
    runs+=("$OUT/$name")
    if [ "$REUSE" = 1 ] && [ -f "$OUT/$name/results.json" ]; then
        continue
    fi
    homing=""
    [ "$name" = dead-reckoning+homing ] && homing="--homing"
    $uavnav bench --dataset "$DATA" --model "${name%+homing}" $homing --scenario "$SCENARIO" --out "$OUT/$name" --overwrite >/dev/null
done
$uavnav report "${runs[@]}" --out "$OUT/report" --overwrite

page=$(set -e  # built first, so that a failing step publishes nothing
{
    frames=$(python3 -c 'import json,sys; c=json.load(open(sys.argv[1]))["counts"]; print(c.get("frames", "?"))' "$DATA/manifest.json" 2>/dev/null || echo "?")
    echo "Dataset \`$DATA\` (preset \`$PRESET\`, $frames frames), scenario \`$SCENARIO\`. Each model trained"
    echo "$EPOCHS epoch(s) with \`--t0 $T0\`, MobileNetV2 features frozen; w/o = the ideal set, w/ = all disturbed sets."
    echo
    cat "$OUT/report/table.md"
    echo
    echo "## Training"
    for note in "${training_notes[@]}"; do
        model=${note%%|*}; dir=${note#*|}
        wall=$(cat "$dir/training_wall_s" 2>/dev/null || echo "?")
        echo
        echo "\`$model\` (\`$dir\`), training wall time $wall s:"
        echo
        training_log_table "$dir"
    done
})
publish "navigator-$PRESET-$SCENARIO" "Navigator table: \`$PRESET\` dataset, \`$SCENARIO\` scenario" <<<"$page"
