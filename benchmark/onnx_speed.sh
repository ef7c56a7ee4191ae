#!/usr/bin/env bash
# The cost of ONNX submissions on this machine, in one run: MobileNetV2-224 batch 1 through
# `onnx:` with ONNX Runtime (ort) and tract, beside uavnav's own kernels and stock candle
# (benchmark/onnx_speed.rs), and ONNX Runtime's own time in Python on the same file with the
# same thread count; then the onnx: backend's overhead per step beyond the model's bare run.
# Needs setup (weights, the ONNX Runtime library) and the fixtures (SHARED, default ../shared).
# Publishes docs/results/onnx-speed.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
publish_command="bash benchmark/onnx_speed.sh"
threads=${THREADS:-2}
fixtures=${SHARED:-../shared}/fixtures/onnx
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cargo build --release --quiet --example onnx_speed
if ! python3 -c "import onnxruntime, sys; sys.exit(onnxruntime.__version__ != '1.32.0')" 2>/dev/null; then
    echo "onnx_speed: installing onnxruntime==1.32.0 for Python (the reference timing)"
    python3 -m pip install -q --disable-pip-version-check onnxruntime==1.32.0 2>&1 | grep -v "as the 'root' user" || true
fi
python_ort() {
    python3 - "$work/mobilenet_v2_224.onnx" "$threads" <<'PY'
import sys, time
import numpy as np
import onnxruntime as ort
options = ort.SessionOptions()
options.intra_op_num_threads = int(sys.argv[2])
session = ort.InferenceSession(sys.argv[1], options, providers=["CPUExecutionProvider"])
x = (np.arange(3 * 224 * 224, dtype=np.float32).reshape(1, 3, 224, 224) % 251)
for _ in range(2):
    session.run(None, {"image": x})
times = []
for _ in range(50):
    t = time.perf_counter()
    session.run(None, {"image": x})
    times.append(1e3 * (time.perf_counter() - t))
times.sort()
print(f"{times[len(times) // 2]:.2f}")
PY
}
# The example writes the 224x224 model first; Python runs before and after it, and the mean of
# its two medians is the reference, so that a drift of the machine during the run is shared.
./target/release/examples/onnx_speed "$fixtures" "$work" "$threads" >/dev/null
before=$(python_ort)
rust=$(./target/release/examples/onnx_speed "$fixtures" "$work" "$threads")
after=$(python_ort)
python=$(python3 -c "print(f'{($before + $after) / 2:.2f}')")
ort_ms=$(echo "$rust" | sed -n 's/^| onnx: with ort[^|]*| \([0-9.]*\) |$/\1/p')
table=$(echo "$rust" | sed "s/^| onnx: with tract/| ONNX Runtime 1.32.0 in Python (onnxruntime.InferenceSession) | $python |\n&/")
ratio=$(python3 -c "print(f'{float(\"$ort_ms\") / float(\"$python\"):.2f}')" 2>/dev/null || echo "n/a")
{
    echo "$table"
    echo
    echo "onnx: with ort takes ${ratio}x ONNX Runtime's own time in Python (${ort_ms} ms against ${python} ms, the mean of ${before} ms before and ${after} ms after the Rust side)."
} | tee /dev/stderr | publish onnx-speed "ONNX submissions: inference speed and the backend's overhead"
