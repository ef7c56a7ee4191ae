#!/usr/bin/env bash
# The navigator's flights: what one step costs, part by part, beside ONNX Runtime's MobileNetV2
# on the same 320x180 frame (benchmark/flight_speed.rs), then whole runs of `bench` with it:
# the run's wall time per step (the issue's target: at most 1.5x ONNX Runtime's batch-1
# latency, measured in the same run), steps per second, and the latency one flight sees (ms/step
# of the tables). The `quick` run is flown on 1 and 2 threads and with 1, 4 and 8 flights
# stepped together (`--flights-together`), and their results compared
# without their measured parts. With DEFAULT_MODEL set, that navigator also flies the `default`
# scenario over DEFAULT_DATA (default out/default): a DAgger round's fly time.
#
#   bash benchmark/flight_speed.sh
#   DEFAULT_MODEL=out/dagger/default-default/default-angle-robust-e3-t3-s0 bash benchmark/flight_speed.sh
#
# MODEL is the navigator flown on `quick` (default: trained here on out/quick for 4 epochs if
# missing). Needs setup (weights, ONNX Runtime's library) and the ONNX fixtures (SHARED, default
# ../shared). Publishes docs/results/flight-speed.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
DATA=${DATA:-out/quick}
MODEL=${MODEL:-out/models/flight-speed-quick}
DEFAULT_DATA=${DEFAULT_DATA:-out/default}
OUT=${OUT:-out/flight_speed}
publish_command="${DEFAULT_MODEL:+DEFAULT_MODEL=$DEFAULT_MODEL }bash benchmark/flight_speed.sh"
cargo build --release --quiet --example flight_speed --bin uavnav
uavnav=./target/release/uavnav
[ -f "$DATA/manifest.json" ] || $uavnav build --preset quick --out "$DATA"
[ -f "$MODEL/model.safetensors" ] || $uavnav train --dataset "$DATA" --model angle-robust --out "$MODEL" --epochs 4
mkdir -p "$OUT"

parts=$(./target/release/examples/flight_speed "$MODEL" "${SHARED:-../shared}/fixtures/onnx")
echo "$parts"
ort_ms=$(sed -n 's/^ort_ms //p' <<<"$parts")

# wall, steps, steps/s, wall per step, median latency, as one line of a run's results.json.
run_line() {
    python3 - "$1" <<'PY'
import json, statistics, sys
r = json.load(open(sys.argv[1] + "/results.json"))
t = r["timing"]
steps = t["steps"]["steps"]
latencies = [v for f in r["flights"] for v in f["latencies_ms"]]
print(f'{t["wall_s"]:.1f} {steps} {steps / t["wall_s"]:.0f} {1e3 * t["wall_s"] / steps:.2f} {statistics.median(latencies):.2f} {len(r["flights"])}')
PY
}
# results.json without what is measured: the timing, the flights' latencies and the summary
# (whose latency figures come from them).
deterministic_part() {
    python3 -c 'import json, sys; r = json.load(open(sys.argv[1])); r.pop("timing", None); r.pop("summary", None)
for f in r["flights"]: f.pop("latencies_ms", None)
print(json.dumps(r, sort_keys=True))' "$1/results.json"
}
rows=()
for run in "2 1" "1 1" "2 4" "2 8"; do
    read -r threads together <<<"$run"
    name=quick_t${threads}_f$together
    $uavnav bench --dataset "$DATA" --model "candle:$MODEL" --scenario quick --threads "$threads" \
        --flights-together "$together" --out "$OUT/$name" --overwrite | sed -n '/^benched/,$p'
    rows+=("quick $threads $together $(run_line "$OUT/$name")")
done
same="identical"
for name in quick_t1_f1 quick_t2_f4 quick_t2_f8; do
    cmp -s <(deterministic_part "$OUT/quick_t2_f1") <(deterministic_part "$OUT/$name") || same="DIFFERENT"
done
if [ -n "${DEFAULT_MODEL:-}" ]; then
    for together in 1 8; do
        $uavnav bench --dataset "$DEFAULT_DATA" --model "candle:$DEFAULT_MODEL" --scenario default --threads 2 \
            --flights-together "$together" --out "$OUT/default_t2_f$together" --overwrite | sed -n '/^benched/,$p'
        rows+=("default 2 $together $(run_line "$OUT/default_t2_f$together")")
    done
fi

page=$(set -e
    echo "One step of the angle-robust navigator in flight, part by part (alternated rounds, medians;"
    echo "\`benchmark/flight_speed.rs\`, navigator \`$MODEL\`):"
    echo
    sed -n '/^|/p' <<<"$parts"
    echo
    echo "Whole runs of \`uavnav bench --model candle:...\`. With one flight at a time (\`--flights-together 1\`,"
    echo "the default) bench flies one flight per thread, each on one thread; with N, N flights step"
    echo "together: their frames' backbone passes spread over the threads, one head pass for all."
    echo "Wall per step is the run's wall time over its steps; ms/step (the tables' column) is the"
    echo "median latency one flight sees per step, the whole call's when flights step together."
    echo
    echo "| scenario | threads | flights together | flights | steps | wall (s) | steps/s | wall per step (ms) | ms/step, one flight | wall per step / ONNX Runtime |"
    echo "|---|---|---|---|---|---|---|---|---|---|"
    for row in "${rows[@]}"; do
        read -r scenario threads together wall steps rate per_step latency flights <<<"$row"
        ratio=$( [ -n "$ort_ms" ] && echo "$(echo "scale=2; $per_step / $ort_ms" | bc | sed 's/^\./0./')x" || echo "n/a")
        echo "| $scenario | $threads | $together | $flights | $steps | $wall | $rate | $per_step | $latency | $ratio |"
    done
    echo
    echo "Target: on 2 threads, wall per step at most 1.5x ONNX Runtime's batch-1 latency (${ort_ms:-not measured} ms here)."
    echo "The \`quick\` runs (1 and 2 threads, 1, 4 and 8 flights together) give $same results (results.json without timing, latencies and the summary made from them)."
    echo
    sed -n '/^rounds:/p' <<<"$parts"
)
publish flight-speed "Navigator flights: the cost of a step, against ONNX Runtime" <<<"$page"
