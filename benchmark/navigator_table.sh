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
# the dataset is built if missing. Training prints its time; each bench prints ms per step.
set -euo pipefail
cd "$(dirname "$0")/.."
PRESET=${PRESET:-quick}
SCENARIO=${SCENARIO:-quick}
EPOCHS=${EPOCHS:-4}
T0=${T0:-5}   # first cosine period; set it to EPOCHS for a short run that anneals
MODELS=${MODELS:-angle-robust backbone backbone-fc no-cph no-nph no-heads}
DATA=${DATA:-out/$PRESET}
OUT=${OUT:-out/navigator_table/$PRESET-$SCENARIO}
uavnav=./target/release/uavnav
cargo build --release --quiet
if [ ! -f "$DATA/manifest.json" ]; then
    $uavnav build --preset "$PRESET" --out "$DATA"
fi
mkdir -p "$OUT"
runs=()
for model in $MODELS; do
    dir="out/models/$PRESET-$model-e$EPOCHS-t$T0"
    if [ ! -f "$dir/log.csv" ] || [ "$(tail -n +2 "$dir/log.csv" | wc -l)" -lt "$EPOCHS" ]; then
        rm -rf "$dir"
        echo "== training $model on $DATA ($EPOCHS epochs)"
        /usr/bin/time -f "  training wall %e s" $uavnav train --dataset "$DATA" --model "$model" --out "$dir" --epochs "$EPOCHS" --t0 "$T0" | tail -n 2
    fi
    for homing in "" "--homing"; do
        name="$model${homing:++homing}"
        echo "== $name, $SCENARIO scenario"
        $uavnav bench --dataset "$DATA" --model "candle:$dir" $homing --scenario "$SCENARIO" --out "$OUT/$name" --overwrite \
            | sed -n '/^benched/,/per step/p'
        runs+=("$OUT/$name")
    done
done
for model in oracle dead-reckoning; do
    $uavnav bench --dataset "$DATA" --model "$model" --scenario "$SCENARIO" --out "$OUT/$model" --overwrite >/dev/null
    runs+=("$OUT/$model")
done
$uavnav bench --dataset "$DATA" --model dead-reckoning --homing --scenario "$SCENARIO" --out "$OUT/dead-reckoning+homing" --overwrite >/dev/null
runs+=("$OUT/dead-reckoning+homing")
$uavnav report "${runs[@]}" --out "$OUT/report" --overwrite
