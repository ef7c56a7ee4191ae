#!/usr/bin/env bash
# The participant's afternoon, end to end: a dataset, a policy trained with PyTorch and exported
# to ONNX (train.py), `uavnav check` on the file, a closed-loop run of it, and the leaderboard
# page beside the built-in baselines.
#   bash python/starter/run.sh                      # train (PyTorch in out/venv-torch, from PyPI)
#   MODEL=policy.onnx bash python/starter/run.sh    # skip training: check and fly this file
# DATASET (default out/quick) is built if missing; OUT (default out/starter) holds the model,
# the runs and the page (OUT/site/index.html).
set -euo pipefail
cd "$(dirname "$0")/../.."
DATASET=${DATASET:-out/quick}
OUT=${OUT:-out/starter}
SCENARIO=${SCENARIO:-quick}
EPOCHS=${EPOCHS:-4}
venv=${VENV:-out/venv-torch}
cargo build --release --quiet
uavnav=./target/release/uavnav
[ -f "$DATASET/manifest.json" ] || $uavnav build --preset quick --out "$DATASET"
mkdir -p "$OUT"
model=${MODEL:-}
if [ -z "$model" ]; then
    if ! "$venv/bin/python" -c "import torch, onnx" 2>/dev/null; then
        echo "starter: installing torch and onnx (its exporter's writer) into $venv, from PyPI" >&2
        python3 -m venv --system-site-packages "$venv"
        "$venv/bin/pip" install -q --disable-pip-version-check "torch==${TORCH_VERSION:-2.16.0}" onnx
    fi
    model="$OUT/policy.onnx"
    "$venv/bin/python" python/starter/train.py "$DATASET" "$model" --epochs "$EPOCHS" | tee "$OUT/train.log"
fi
$uavnav check "onnx:$model" --dataset "$DATASET" | tee "$OUT/check.txt"
$uavnav bench --dataset "$DATASET" --model "onnx:$model" --scenario "$SCENARIO" --out "$OUT/bench/mine" --overwrite \
    | sed -n '/^benched/,$p'
for baseline in oracle dead-reckoning; do
    $uavnav bench --dataset "$DATASET" --model "$baseline" --scenario "$SCENARIO" --out "$OUT/bench/$baseline" --overwrite \
        | sed -n '/^benched/,$p'
done
$uavnav report "$OUT/bench/mine" "$OUT/bench/oracle" "$OUT/bench/dead-reckoning" --html "$OUT/site" --overwrite | tail -n 1
echo "starter: model $model, runs in $OUT/bench, leaderboard $OUT/site/index.html"
