#!/usr/bin/env bash
# The main job on the default map: build the quick dataset, validate it, and show where its
# route plot is.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo build --release --quiet
./target/release/uavnav build --preset quick --out out/quick --overwrite
./target/release/uavnav validate out/quick
echo "demo: dataset in out/quick (route plot: out/quick/routes.png)"
