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
# The example writes the 224x224 model first. Batch-1 timings on a shared machine drift by tens
# of per cent within a minute, so the ort-to-Python ratio comes from five rounds that
# alternate the two (50 runs each): best round to best round (the least disturbed), and
# median to median.
./target/release/examples/onnx_speed "$fixtures" "$work" "$threads" ort-only >/dev/null
py_rounds=()
ort_rounds=()
for _ in 1 2 3 4 5; do
    py_rounds+=("$(python_ort)")
    ort_rounds+=("$(./target/release/examples/onnx_speed "$fixtures" "$work" "$threads" ort-only)")
done
median() { printf '%s\n' "$@" | sort -g | sed -n 3p; }
best() { printf '%s\n' "$@" | sort -g | head -n 1; }
python=$(median "${py_rounds[@]}")
ort_median=$(median "${ort_rounds[@]}")
python_best=$(best "${py_rounds[@]}")
ort_best=$(best "${ort_rounds[@]}")
rust=$(./target/release/examples/onnx_speed "$fixtures" "$work" "$threads")
table=$(echo "$rust" | sed "s/^| onnx: with tract/| ONNX Runtime 1.32.0 in Python (onnxruntime.InferenceSession) | $python |\n&/")
ratio=$(python3 -c "print(f'{$ort_median / $python:.2f}')")
ratio_best=$(python3 -c "print(f'{$ort_best / $python_best:.2f}')")
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "$table"
    echo
    echo "Five alternated rounds of 50 runs, MobileNetV2-224: ONNX Runtime in Python ${py_rounds[*]} ms; onnx: with ort ${ort_rounds[*]} ms."
    echo "onnx: with ort takes ${ratio_best}x ONNX Runtime's own time in Python in the least disturbed round of each (${ort_best} ms against ${python_best} ms), ${ratio}x median round to median round (${ort_median} ms against ${python} ms)."
} | tee /dev/stderr)
publish onnx-speed "ONNX submissions: inference speed and the backend's overhead" <<<"$page"
