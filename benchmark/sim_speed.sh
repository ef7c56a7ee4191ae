#!/usr/bin/env bash
# Simulator speed: the full `default` protocol flown by `oracle` on 2 threads (target: at most
# 60 s) and on 1 thread (target: simulator overhead at most 1 ms per step, policy excluded),
# with steps/s and the per-step split; then `dead-reckoning` on 2 threads for the table.
# The default dataset's base routes are built first if missing (about 30 s, 4.7 GB).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-data/bench/default}
OUT=${OUT:-out/sim_speed}
cargo build --release --quiet
if [ ! -f "$DATA/manifest.json" ]; then
    ./target/release/uavnav build --preset default --augmented-copies 0 --out "$DATA"
fi
mkdir -p "$OUT"
for threads in 2 1; do
    echo "== oracle, default scenario, $threads thread(s)"
    /usr/bin/time -f "  wall %e s, peak %M KB" ./target/release/uavnav bench --dataset "$DATA" --model oracle \
        --scenario default --threads "$threads" --out "$OUT/oracle_t$threads" --overwrite | sed -n '/^benched/,$p'
done
echo "== dead-reckoning, default scenario, 2 threads"
./target/release/uavnav bench --dataset "$DATA" --model dead-reckoning --scenario default --threads 2 \
    --out "$OUT/dead_reckoning" --overwrite | sed -n '/^benched/,$p'
./target/release/uavnav report "$OUT/oracle_t2" "$OUT/dead_reckoning"
