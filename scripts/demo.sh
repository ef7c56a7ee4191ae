#!/usr/bin/env bash
# The main job on the default map: build the quick dataset and validate it, train the
# angle-robust navigator on it (MobileNetV2 features frozen), then fly the quick benchmark
# scenario with it (alone, and with end-frame homing), the built-in oracle and dead-reckoning
# policies, the example external policy and an ONNX model file, and put the six side by side
# on a leaderboard page (out/bench/site/index.html: tables with intervals, paired differences,
# plots). Plots: out/quick/routes.png (the routes), out/bench/*/tracks_*.svg and
# route_error.svg (the flights). Also writes the participants' release of the dataset.
#
# The binary is built without the `tract` feature (the pure-Rust ONNX runtime, most of a cold
# build's time); the ONNX file is scored with ONNX Runtime, which setup fetches. `cargo build
# --release` builds the full binary.
set -euo pipefail
cd "$(dirname "$0")/.."

started=$SECONDS
cargo build --release --quiet --no-default-features
built=$SECONDS
uavnav=./target/release/uavnav
$uavnav build --preset quick --out out/quick --overwrite
$uavnav validate out/quick
$uavnav release out/quick --out out/quick-public --overwrite
$uavnav validate out/quick-public | tail -n 1
rm -rf out/models/angle-robust
$uavnav train --dataset out/quick --model angle-robust --out out/models/angle-robust --epochs "${DEMO_EPOCHS:-4}"
$uavnav bench --dataset out/quick --model candle:out/models/angle-robust --scenario quick --flights-together 8 \
    --out out/bench/angle-robust --overwrite | sed -n '/^benched/,$p'
$uavnav bench --dataset out/quick --model candle:out/models/angle-robust --homing --scenario quick --out out/bench/angle-robust+homing --overwrite | sed -n '/^benched/,$p'
for model in oracle dead-reckoning; do
    $uavnav bench --dataset out/quick --model "$model" --scenario quick --out "out/bench/$model" --overwrite | sed -n '/^benched/,$p'
done
$uavnav bench --dataset out/quick --model 'process:python3 benchmark/policies/example_policy.py' \
    --scenario quick --out out/bench/example --overwrite | sed -n '/^benched/,$p'
# A model file as a participant hands it in (PyTorch export, ../shared/fixtures/onnx), scored by
# ONNX Runtime (fetched by setup). Its weights are random: it shows the path, not a score.
$uavnav bench --dataset out/quick --model "onnx:${SHARED:-../shared}/fixtures/onnx/angle_tiny.onnx" --runtime ort \
    --scenario quick --out out/bench/onnx-angle-tiny --overwrite | sed -n '/^benched/,$p'
$uavnav report out/bench/angle-robust out/bench/angle-robust+homing out/bench/oracle out/bench/dead-reckoning out/bench/example \
    out/bench/onnx-angle-tiny --html out/bench/site --overwrite
echo "demo: dataset in out/quick (route plot: out/quick/routes.png), its release in out/quick-public;" \
    "benchmark in out/bench (tracks_*.svg, route_error.svg), leaderboard out/bench/site/index.html"
echo "demo: $((SECONDS - started)) s, of which the build $((built - started)) s"
