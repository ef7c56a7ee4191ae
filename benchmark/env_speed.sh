#!/usr/bin/env bash
# Environment speed: the oracle flown through the Python package (one env, and vector envs on
# 2 threads) against `uavnav bench --model oracle` on 1 and 2 threads, the same flights in the
# same run (issue 43's target: the Python layer costs at most 10 % of bench's steps/s, for the
# single env and every vector size). Installs the
# package from this checkout first. Publishes docs/results/env-speed.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
DATA=${DATA:-out/default}
SCENARIO=${SCENARIO:-default}
ROUNDS=${ROUNDS:-5}
publish_command="DATA=$DATA SCENARIO=$SCENARIO ROUNDS=$ROUNDS bash benchmark/env_speed.sh"
cargo build --release --quiet
PIP_BREAK_SYSTEM_PACKAGES=1 python3 -m pip install -q --disable-pip-version-check --root-user-action=ignore ./python
if [ ! -f "$DATA/manifest.json" ]; then
    ./target/release/uavnav build --preset default --out "$DATA"
fi
table=$(python3 benchmark/env_speed.py "$DATA" "$SCENARIO" ./target/release/uavnav "$ROUNDS")
echo "$table"
echo "$table" | publish env-speed "Environment speed: the Python package against bench"
