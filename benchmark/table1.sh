#!/usr/bin/env bash
# The paper's Table 1, regenerated: a reference model of each policy family side by side on
# one dataset and scenario, with the ONNX fixture that is worth flying (the ImageNet matcher;
# the other fixtures have random weights) and the two built-in bounds.
#   classification  candle:classifier   (uavnav train --model classifier)
#   matching        matcher, retrieval, onnx:matcher_mnv2_imagenet (with --candidates)
#   angle-robust    candle:angle-robust (uavnav train; the same directory as
#                   benchmark/navigator_table.sh's, so either script reuses the other's training)
#   bounds          dead-reckoning, oracle
#
#   bash benchmark/table1.sh                                   # default dataset and scenario
#   PRESET=quick SCENARIO=quick EPOCHS=4 T0=5 bash benchmark/table1.sh
#   SKIP="retrieval" REUSE=1 bash benchmark/table1.sh          # leave a model out; keep finished flights
#
# Trains what is missing (a finished training is reused), builds the dataset if missing, and
# publishes docs/results/table1-$PRESET-$SCENARIO.md with the wall time of every step. SKIP
# names models not flown (the file says so); with REUSE=1 a model whose results.json is there
# from an earlier run of the same settings is not flown again (its wall time reads "reused").
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
PRESET=${PRESET:-default}
SCENARIO=${SCENARIO:-default}
EPOCHS=${EPOCHS:-3}
T0=${T0:-3}
CLASSIFIER_EPOCHS=${CLASSIFIER_EPOCHS:-10}
CANDIDATES=${CANDIDATES:-9}
SKIP=${SKIP:-}
REUSE=${REUSE:-0}
FIXTURES=${SHARED:-../shared}/fixtures/onnx
DATA=out/$PRESET
OUT=out/table1/$PRESET-$SCENARIO
publish_command="PRESET=$PRESET SCENARIO=$SCENARIO EPOCHS=$EPOCHS T0=$T0 CLASSIFIER_EPOCHS=$CLASSIFIER_EPOCHS CANDIDATES=$CANDIDATES SKIP=\"$SKIP\" REUSE=$REUSE bash benchmark/table1.sh"
uavnav=./target/release/uavnav
cargo build --release --quiet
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
navigator="out/models/$PRESET-angle-robust-e$EPOCHS-t$T0"
if [ ! -f "$navigator/log.csv" ] || [ "$(tail -n +2 "$navigator/log.csv" | wc -l)" -lt "$EPOCHS" ]; then
    rm -rf "$navigator"
    timed "train angle-robust ($EPOCHS epochs)" $uavnav train --dataset "$DATA" --model angle-robust --out "$navigator" \
        --epochs "$EPOCHS" --t0 "$T0" >/dev/null
fi
classifier="out/models/$PRESET-classifier-e$CLASSIFIER_EPOCHS"
if [ ! -f "$classifier/log.csv" ] || [ "$(tail -n +2 "$classifier/log.csv" | wc -l)" -lt "$CLASSIFIER_EPOCHS" ]; then
    rm -rf "$classifier"
    timed "train classifier ($CLASSIFIER_EPOCHS epochs)" $uavnav train --dataset "$DATA" --model classifier \
        --out "$classifier" --epochs "$CLASSIFIER_EPOCHS" >/dev/null
fi
mkdir -p "$OUT"
runs=()
fly() {  # fly NAME ARGS...
    local name=$1
    shift
    if [[ " $SKIP " == *" $name "* ]]; then
        steps+=("fly $name|skipped (SKIP)")
        return
    fi
    if [ "$REUSE" = 1 ] && [ -f "$OUT/$name/results.json" ]; then
        steps+=("fly $name|reused")
        runs+=("$OUT/$name")
        return
    fi
    timed "fly $name" $uavnav bench --dataset "$DATA" --scenario "$SCENARIO" --out "$OUT/$name" --overwrite "$@" >/dev/null
    runs+=("$OUT/$name")
}
fly classifier --model "candle:$classifier"
fly matcher --model matcher --candidates "$CANDIDATES"
fly retrieval --model retrieval
fly onnx-matcher --model "onnx:$FIXTURES/matcher_mnv2_imagenet.onnx" --candidates "$CANDIDATES" --runtime "$runtime"
fly angle-robust --model "candle:$navigator"
fly dead-reckoning --model dead-reckoning
fly oracle --model oracle
$uavnav report "${runs[@]}" --out "$OUT/report" --overwrite >/dev/null

table=$(python3 - "$OUT/report/table.md" "${runs[@]}" <<'PY'
import json, sys
table_md, runs = sys.argv[1], sys.argv[2:]
info = {}
for run in runs:
    r = json.load(open(f"{run}/results.json"))
    model = r["model"]
    family = ("classification" if "classifier" in model else
              "matching" if r["needs"].get("candidates") or model == "retrieval" else
              "bound" if model in ("oracle", "dead-reckoning") else "angle-robust")
    info[model] = (family, r.get("runtime") or ("candle (uavnav kernels)" if model not in ("oracle", "dead-reckoning") else "-"))
text = open(table_md).read()
blocks = text.split("\n\n")
note = next(b for b in blocks if b.startswith("Rates in brackets"))
lines = next(b for b in blocks if b.startswith("| Model | SR@25 w/o")).strip().splitlines()
print(note.strip())
print()
header = lines[0].rstrip("|").rstrip() + " | Runtime |"
print("| Family " + header)
print("|---" + lines[1].rstrip("|") + "|---|")
for line in lines[2:]:
    model = line.split("|")[1].strip()
    family, runtime = info.get(model, ("?", "?"))
    print(f"| {family} " + line.rstrip("|").rstrip() + f" | {runtime} |")
paired = text.find("Paired differences")
if paired >= 0:
    print()
    print(text[paired:].strip())
PY
)
page=$(set -e  # built first, so that a failing step publishes nothing
{
    frames=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["counts"]["frames"])' "$DATA/manifest.json")
    echo "Dataset \`$DATA\` (preset \`$PRESET\`, $frames frames), scenario \`$SCENARIO\`, matching with $CANDIDATES candidates"
    echo "per step. Every model reads the frozen ImageNet MobileNetV2 (the only ImageNet weights here);"
    echo "w/o = the ideal set, w/ = all disturbed sets; ms/step is the median policy latency."
    echo
    echo "$table"
    echo
    echo "| step | wall time (s) |"
    echo "|---|---|"
    for step in "${steps[@]}"; do echo "| ${step%%|*} | ${step#*|} |"; done
})
publish "table1-$PRESET-$SCENARIO" "The paper's Table 1: \`$PRESET\` dataset, \`$SCENARIO\` scenario" <<<"$page"
cat "docs/results/table1-$PRESET-$SCENARIO.md"
