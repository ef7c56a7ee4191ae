#!/usr/bin/env bash
# Simulator speed: the full `default` protocol flown by `oracle` on 2 threads (target: at most
# 60 s) and on 1 thread (target: simulator overhead at most 1 ms per step, policy excluded),
# with steps/s and the per-step split; then `dead-reckoning` on 2 threads for the table.
# The default dataset's base routes are built first if missing (about 30 s, 4.7 GB).
# Publishes docs/results/sim-speed.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
DATA=${DATA:-data/bench/default}
OUT=${OUT:-out/sim_speed}
publish_command="DATA=$DATA bash benchmark/sim_speed.sh"
cargo build --release --quiet
if [ ! -f "$DATA/manifest.json" ]; then
    ./target/release/uavnav build --preset default --augmented-copies 0 --out "$DATA"
fi
mkdir -p "$OUT"
for threads in 2 1; do
    echo "== oracle, default scenario, $threads thread(s)"
    /usr/bin/time -o "$OUT/oracle_t$threads.time" -f "wall %e s, peak memory %M KB" ./target/release/uavnav bench \
        --dataset "$DATA" --model oracle --scenario default --threads "$threads" --out "$OUT/oracle_t$threads" \
        --overwrite | sed -n '/^benched/,$p' | tee "$OUT/oracle_t$threads.txt"
    cat "$OUT/oracle_t$threads.time"
done
echo "== dead-reckoning, default scenario, 2 threads"
./target/release/uavnav bench --dataset "$DATA" --model dead-reckoning --scenario default --threads 2 \
    --out "$OUT/dead_reckoning" --overwrite | sed -n '/^benched/,$p'
./target/release/uavnav report "$OUT/oracle_t2" "$OUT/dead_reckoning" --out "$OUT/report" --overwrite >/dev/null
cat "$OUT/report/table.md"
# results.json without what may differ between runs: the timing and the measured latencies.
deterministic_part() {
    python3 -c 'import json, sys; r = json.load(open(sys.argv[1])); r.pop("timing", None)
for f in r["flights"]: f.pop("latencies_ms", None)
print(json.dumps(r, sort_keys=True))' "$1"
}
cmp <(deterministic_part "$OUT/oracle_t1/results.json") <(deterministic_part "$OUT/oracle_t2/results.json") \
    && same="identical" || same="DIFFERENT"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "The \`default\` scenario flown over \`$DATA\` (the default preset's base routes)."
    for threads in 2 1; do
        echo
        echo "\`oracle\`, $threads thread(s) ($(cat "$OUT/oracle_t$threads.time")):"
        echo
        echo '```'
        sed -n '2,$p' "$OUT/oracle_t$threads.txt" | grep -v "results, table.md"
        echo '```'
    done
    echo
    echo "\`results.json\` at 1 and 2 threads, latencies and timing aside: $same."
    echo
    cat "$OUT/report/table.md"
})
publish sim-speed "Simulator speed: \`oracle\` and \`dead-reckoning\` on the \`default\` scenario" <<<"$page"
