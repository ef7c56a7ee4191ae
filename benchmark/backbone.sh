#!/usr/bin/env bash
# The backbone's cost on this machine: MobileNetV2-224 inference with uavnav's kernels against
# ONNX Runtime on the same network and stock candle on the same weights, in one run (2 threads,
# benchmark/backbone_speed.rs), then one fine-tuning step of each backbone on 8 frames of
# 320x180, forward and backward timed apart (1 thread, benchmark/backbone_training.rs). Needs
# setup (the weights, ONNX Runtime's library) and the ONNX fixtures (SHARED, default
# ../shared). Publishes docs/results/backbone.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
publish_command="bash benchmark/backbone.sh"
cargo build --release --quiet --example backbone_speed --example backbone_training
inference=$(RAYON_NUM_THREADS=2 ./target/release/examples/backbone_speed "${SHARED:-../shared}/fixtures/onnx")
echo "$inference"
training=$(RAYON_NUM_THREADS=1 ./target/release/examples/backbone_training 8)
echo "$training"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "## Inference"
    echo
    echo "$inference"
    echo
    echo "## One fine-tuning step"
    echo
    echo '```'
    echo "$training"
    echo '```'
})
publish backbone "Backbone speed: inference and one fine-tuning step on CPU" <<<"$page"
