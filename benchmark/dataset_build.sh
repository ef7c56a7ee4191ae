#!/usr/bin/env bash
# Dataset build throughput (issue 2): `uavnav build --preset default` on 2 threads against the
# Python/PIL reference pipeline cutting the same frames on this machine, in one run, with the
# ratio; then the PNG-encoding floor of the image crate. Needs scripts/setup.sh first.
#   benchmark/dataset_build.sh [OUT_DIR]   (default: a temporary directory, removed after)
# Publishes docs/results/dataset-build.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
publish_command="bash benchmark/dataset_build.sh"
cargo build --release --quiet --bin uavnav --example png_encode
if [ -n "${1:-}" ]; then out=$1; mkdir -p "$out"; else out=$(mktemp -d); trap 'rm -rf "$out"' EXIT; fi
rm -rf "$out/default"

echo "== uavnav build --preset default --augmented-copies 0 --threads 2 (the 184 base routes)"
./target/release/uavnav build --preset default --augmented-copies 0 --threads 2 --out "$out/default" | tee "$out/build.txt"
ours=$(sed -n 's/^ *\([0-9.]*\) frames\/s.*/\1/p' "$out/build.txt")

echo "== Python/PIL reference, same frames, 1 core"
taskset -c 0 python3 benchmark/pil_reference.py "$out/default" data/maps/DC_rgb.tif 500 | tee "$out/pil.txt"
ref=$(sed -n 's/.*= \([0-9.]*\) frames\/s.*/\1/p' "$out/pil.txt")

echo "== image crate PNG encoding alone (1 core)"
taskset -c 0 ./target/release/examples/png_encode data/maps/DC_rgb.tif 400 | tee "$out/png.txt"

python3 - "$ours" "$ref" <<'PY' | tee "$out/summary.txt"
import sys
ours, ref = float(sys.argv[1]), float(sys.argv[2])
print(f"\nsummary: uavnav {ours:.0f} frames/s on 2 threads vs PIL {ref:.1f} frames/s on 1 core: {ours / ref:.1f}x "
      f"({ours / (2 * ref):.1f}x per core); target 1500 frames/s: {'met' if ours >= 1500 else 'MISSED'}")
PY
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "\`uavnav build --preset default --augmented-copies 0 --threads 2\` (the 184 base routes):"
    echo
    echo '```'
    cat "$out/build.txt"
    echo '```'
    echo
    echo "Python/PIL reference (crop, rotate, resize, PNG) on the same frames, 1 core:"
    echo
    echo '```'
    cat "$out/pil.txt"
    echo '```'
    echo
    echo "PNG encoding alone with the image crate, 1 core:"
    echo
    cat "$out/png.txt"
    echo
    sed -n 's/^summary: //p' "$out/summary.txt"
})
publish dataset-build "Dataset build throughput: \`default\` preset against Python/PIL" <<<"$page"
