#!/usr/bin/env bash
# Issue 44's load test as figures: 10 teams send 50 small ONNX models at once to a fresh
# `uavnav serve` on loopback (benchmark/serve_load.py), every one scored or refused, none lost,
# the database's integrity checked at the end (docs/results/serve-load.md).
#   bash benchmark/serve_load.sh                     # CLIENTS=10 PER_CLIENT=5 WORKERS=2
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
CLIENTS=${CLIENTS:-10}
PER_CLIENT=${PER_CLIENT:-5}
WORKERS=${WORKERS:-2}
DATA=${DATA:-out/quick}
MODEL=${MODEL:-../shared/fixtures/onnx/angle_tiny.onnx}
publish_command="CLIENTS=$CLIENTS PER_CLIENT=$PER_CLIENT WORKERS=$WORKERS bash benchmark/serve_load.sh"
cargo build --release --quiet --bin uavnav
if [ ! -f "$DATA/manifest.json" ]; then
    ./target/release/uavnav build --preset quick --out "$DATA" >/dev/null
fi
page=$(python3 benchmark/serve_load.py ./target/release/uavnav "$DATA" "$MODEL" "$CLIENTS" "$PER_CLIENT" "$WORKERS")
echo "$page"
publish serve-load "The challenge server under load" <<<"$page"
