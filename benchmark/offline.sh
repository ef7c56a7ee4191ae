#!/usr/bin/env bash
# The offline localisation track (`bench --offline`) of the reference models: every test frame
# of the `default` dataset, and every frame of an ingested flight, scored where it was taken.
#   classification  candle:classifier    (the same model directory as benchmark/table1.sh's)
#   matching        matcher, onnx:matcher_mnv2_imagenet (each route's gallery), retrieval
#   angle-robust    candle:angle-robust  (heading error against the bearing to the route's end)
#   bound           oracle
# The flight: a DJI-style H.264 clip with its SRT track (benchmark/video_clip.rs) along the
# straight line from the first test route's start to its end, over the dataset's map, taken
# in by `uavnav ingest --video` (one frame every EVERY_S s) as a test route of its own.
# It is scored by the models trained on `default`; retrieval searches `default`'s train frames
# (--gallery).
#
#   bash benchmark/offline.sh
#   REUSE=1 bash benchmark/offline.sh        # keep finished runs and models
#
# Trains what is missing, builds the dataset if missing, and publishes
# docs/results/offline-$PRESET.md with the wall time of every step.
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
PRESET=${PRESET:-default}
SCENARIO=${SCENARIO:-default}
EPOCHS=${EPOCHS:-3}
T0=${T0:-3}
CLASSIFIER_EPOCHS=${CLASSIFIER_EPOCHS:-10}
CANDIDATES=${CANDIDATES:-9}
EVERY_S=${EVERY_S:-2}
REUSE=${REUSE:-0}
FIXTURES=${SHARED:-../shared}/fixtures/onnx
DATA=out/$PRESET
OUT=out/offline/$PRESET-$SCENARIO
publish_command="PRESET=$PRESET SCENARIO=$SCENARIO EPOCHS=$EPOCHS T0=$T0 CLASSIFIER_EPOCHS=$CLASSIFIER_EPOCHS EVERY_S=$EVERY_S REUSE=$REUSE bash benchmark/offline.sh"
uavnav=./target/release/uavnav
cargo build --release --quiet
cargo build --release --quiet --example video_clip
runtime=tract
[ -f data/onnxruntime/libonnxruntime.so.1.32.0 ] && runtime=ort
steps=()
timed() {  # timed LABEL COMMAND...: runs it, records its wall time
    local label=$1 start=$SECONDS
    shift
    echo "== $label" >&2
    "$@"
    steps+=("$label|$((SECONDS - start))")
}
if [ ! -f "$DATA/manifest.json" ]; then
    timed "build the $PRESET dataset" $uavnav build --preset "$PRESET" --out "$DATA" >/dev/null
fi
classifier="out/models/$PRESET-classifier-e$CLASSIFIER_EPOCHS"
if [ ! -f "$classifier/log.csv" ] || [ "$(tail -n +2 "$classifier/log.csv" | wc -l)" -lt "$CLASSIFIER_EPOCHS" ]; then
    rm -rf "$classifier"
    timed "train classifier ($CLASSIFIER_EPOCHS epochs)" $uavnav train --dataset "$DATA" --model classifier \
        --out "$classifier" --epochs "$CLASSIFIER_EPOCHS" >/dev/null
fi
navigator="out/models/$PRESET-angle-robust-e$EPOCHS-t$T0"
if [ ! -f "$navigator/log.csv" ] || [ "$(tail -n +2 "$navigator/log.csv" | wc -l)" -lt "$EPOCHS" ]; then
    rm -rf "$navigator"
    timed "train angle-robust ($EPOCHS epochs)" $uavnav train --dataset "$DATA" --model angle-robust --out "$navigator" \
        --epochs "$EPOCHS" --t0 "$T0" >/dev/null
fi
mkdir -p "$OUT"
score() {  # score GROUP NAME DATASET ARGS...
    local group=$1 name=$2 dataset=$3
    shift 3
    if [ "$REUSE" = 1 ] && [ -f "$OUT/$group-$name/results.json" ]; then
        steps+=("score $group $name|reused")
    else
        timed "score $group $name" $uavnav bench --offline --dataset "$dataset" --scenario "$SCENARIO" \
            --out "$OUT/$group-$name" --overwrite "$@" >/dev/null
    fi
}
score dataset classifier "$DATA" --model "candle:$classifier"
score dataset matcher "$DATA" --model matcher --candidates "$CANDIDATES"
score dataset onnx-matcher "$DATA" --model "onnx:$FIXTURES/matcher_mnv2_imagenet.onnx" --candidates "$CANDIDATES" --runtime "$runtime"
score dataset retrieval "$DATA" --model retrieval
score dataset angle-robust "$DATA" --model "candle:$navigator"
score dataset oracle "$DATA" --model oracle

# The flight along the first test route, from its start to its end.
read -r x0 y0 x1 y1 seconds < <(python3 - "$DATA/routes.parquet" <<'PY'
import math, sys
import pyarrow.parquet as pq
t = pq.read_table(sys.argv[1]).to_pylist()
r = min((r for r in t if r["split"] == "test" and r["augmentation"] == "none"), key=lambda r: r["route_id"])
(x0, y0), (x1, y1) = (r["start_x_m"], r["start_y_m"]), (r["end_x_m"], r["end_y_m"])
print(x0, y0, x1, y1, math.hypot(x1 - x0, y1 - y0) / 15.0)
PY
)
map=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["source_map"]["path"])' "$DATA/manifest.json")
flight="$OUT/flight"
if [ "$REUSE" != 1 ] || [ ! -f "$flight/manifest.json" ]; then
    timed "render the clip (${seconds%.*} s at 15 m/s)" ./target/release/examples/video_clip "$OUT/clip" "$seconds" 1920 1080 30 \
        "$map" "$x0" "$y0" "$x1" "$y1" >/dev/null
    timed "ingest the clip" $uavnav ingest --video "$OUT/clip/DJI_0001.MP4" --every-s "$EVERY_S" --split test \
        --out "$flight" --overwrite >"$OUT/ingest.txt"
fi
score flight classifier "$flight" --model "candle:$classifier"
score flight matcher "$flight" --model matcher --candidates "$CANDIDATES"
score flight onnx-matcher "$flight" --model "onnx:$FIXTURES/matcher_mnv2_imagenet.onnx" --candidates "$CANDIDATES" --runtime "$runtime"
score flight retrieval "$flight" --model retrieval --gallery "$DATA"
score flight angle-robust "$flight" --model "candle:$navigator"
score flight oracle "$flight" --model oracle
for group in dataset flight; do
    $uavnav report "$OUT/$group"-* --out "$OUT/report-$group" --overwrite >/dev/null
done
page=$(set -e  # built first, so that a failing step publishes nothing
{
    frames=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["counts"]["frames"])' "$DATA/manifest.json")
    test_frames=$(python3 -c 'import json,sys; print(len(json.load(open(sys.argv[1]))["frames"]))' "$OUT/dataset-oracle/results.json")
    flight_frames=$(python3 -c 'import json,sys; print(len(json.load(open(sys.argv[1]))["frames"]))' "$OUT/flight-oracle/results.json")
    echo "## \`$DATA\`: its $test_frames test frames"
    echo
    echo "Dataset \`$DATA\` (preset \`$PRESET\`, $frames frames); the replay takes the track, step and history of"
    echo "scenario \`$SCENARIO\`. Matching models rank each route's gallery (a view every step of its plan);"
    echo "every model reads the frozen ImageNet MobileNetV2. Rows: the clean frames, then the augmented copies."
    echo
    sed -n '/^Offline localisation/,$p' "$OUT/report-dataset/table.md"
    echo
    echo "## An ingested flight: $flight_frames frames of a video"
    echo
    echo "A 1920x1080 H.264 clip at 30 fps with its DJI SRT track, rendered from the dataset's map along the straight"
    echo "line from test route's start ($x0, $y0) to its end ($x1, $y1) at 400 m and 15 m/s, taken in by"
    echo "\`uavnav ingest --video --every-s $EVERY_S --split test\` (the lens crop and the codec in between):"
    echo
    echo '```'
    cat "$OUT/ingest.txt"
    echo '```'
    echo
    echo "The same models, trained on \`$DATA\`; retrieval searches \`$DATA\`'s train frames (\`--gallery\`), the"
    echo "matchers the flight's own gallery rendered from the map."
    echo
    sed -n '/^Offline localisation/,$p' "$OUT/report-flight/table.md" | tail -n +3
    echo
    echo "| step | wall time (s) |"
    echo "|---|---|"
    for step in "${steps[@]}"; do echo "| ${step%%|*} | ${step#*|} |"; done
})
publish "offline-$PRESET" "The offline localisation track: \`$PRESET\` dataset and an ingested flight" <<<"$page"
cat "docs/results/offline-$PRESET.md"
