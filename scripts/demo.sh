#!/usr/bin/env bash
# The main job on the default map: build the quick dataset and validate it, train the
# angle-robust navigator on it by DAgger (MobileNetV2 features frozen; the recipe of
# docs/models.md at quick's size), then fly the quick benchmark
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
# DAgger: iteration 0 trains on the dataset and one noisy-expert flight per train route (DART,
# flying past the end and back); each next iteration flies the earlier iterations' navigators over
# the train routes, labels the views they visit with the oracle's heading and trains one more
# epoch on all of it. The iteration whose own flights reached the end most often is kept
# (`uavnav rollouts` chooses, without the test routes).
models=out/models/navigator
rm -rf "$models"
expert=(--rollouts 1 --overshoot-steps 4)
$uavnav train --dataset out/quick --model angle-robust --out "$models/i0" --epochs "${DEMO_EPOCHS:-4}" --t0 "${DEMO_EPOCHS:-4}" \
    "${expert[@]}" | tail -n 1
pilots=(--dagger "$models/i0")
for i in $(seq "${DEMO_ITERATIONS:-3}"); do
    $uavnav train --dataset out/quick --model angle-robust --out "$models/i$i" --init "$models/i$((i - 1))" --epochs 1 --t0 1 \
        --lr 5e-4 "${expert[@]}" "${pilots[@]}" | tail -n 1
    pilots+=(--dagger "$models/i$i")
done
$uavnav rollouts --dataset out/quick "${expert[@]}" "${pilots[@]}" --out "$models/rollouts.json" | tee "$models/rollouts.md"
navigator=$(sed -n 's/^chosen: \([^ ]*\) .*/\1/p' "$models/rollouts.md")
[ -n "$navigator" ] || { echo "demo: uavnav rollouts chose no navigator" >&2; exit 1; }
$uavnav bench --dataset out/quick --model "candle:$navigator" --scenario quick --flights-together 8 \
    --out out/bench/angle-robust --overwrite | sed -n '/^benched/,$p'
$uavnav bench --dataset out/quick --model "candle:$navigator" --homing --scenario quick --flights-together 8 \
    --out out/bench/angle-robust+homing --overwrite | sed -n '/^benched/,$p'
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
