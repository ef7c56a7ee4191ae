#!/usr/bin/env bash
# Dataset build throughput (issue 2): `uavnav build --preset default` on 2 threads against the
# Python/PIL reference pipeline cutting the same frames on this machine, in one run, with the
# ratio; then the PNG-encoding floor of the image crate. Needs scripts/setup.sh first.
#   benchmark/dataset_build.sh [OUT_DIR]   (default: a temporary directory, removed after)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet --bin uavnav --example png_encode
if [ -n "${1:-}" ]; then out=$1; mkdir -p "$out"; else out=$(mktemp -d); trap 'rm -rf "$out"' EXIT; fi
rm -rf "$out/default"

echo "== uavnav build --preset default --augmented-copies 0 --threads 2 (the 184 base routes)"
./target/release/uavnav build --preset default --augmented-copies 0 --threads 2 --out "$out/default" | tee "$out/build.txt"
ours=$(sed -n 's/^ *\([0-9.]*\) frames\/s.*/\1/p' "$out/build.txt")

echo "== Python/PIL reference, same frames, 1 core"
ref=$(taskset -c 0 python3 benchmark/pil_reference.py "$out/default" data/maps/DC_rgb.tif 500 | tee /dev/stderr | sed -n 's/.*= \([0-9.]*\) frames\/s.*/\1/p')

echo "== image crate PNG encoding alone (1 core)"
taskset -c 0 ./target/release/examples/png_encode data/maps/DC_rgb.tif 400

python3 - "$ours" "$ref" <<'PY'
import sys
ours, ref = float(sys.argv[1]), float(sys.argv[2])
print(f"\nsummary: uavnav {ours:.0f} frames/s on 2 threads vs PIL {ref:.1f} frames/s on 1 core: {ours / ref:.1f}x "
      f"({ours / (2 * ref):.1f}x per core); target 1500 frames/s: {'met' if ours >= 1500 else 'MISSED'}")
PY
