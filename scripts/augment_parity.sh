#!/usr/bin/env bash
# Statistical parity of uavnav's effects with imgaug 0.4.0: 30 seeds per fixture input through
# ../shared/tools/augment_stats.py against ../shared/fixtures/augment/reference.json.
# The bar is all 45 statistics; the job fails if fewer than PARITY_MIN (default 45) agree.
set -euo pipefail
cd "$(dirname "$0")/.."
shared=${SHARED:-../shared}
min=${PARITY_MIN:-45}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
./target/release/uavnav augment --kind all --seeds 0..30 --inputs "$shared/fixtures/augment/inputs" --out "$out/images"
python3 "$shared/tools/augment_stats.py" check --reference "$shared/fixtures/augment/reference.json" \
  --inputs "$shared/fixtures/augment/inputs" --outputs "$out/images" > "$out/report.txt" || true
grep -v "^augment parity:" "$out/report.txt"
agree=$(sed -n 's/^augment parity: \([0-9]*\) passed, \([0-9]*\) failed$/\1/p' "$out/report.txt")
total=$(grep -cE "^(ok  |FAIL) " "$out/report.txt")
echo "augment parity summary: $agree of $total statistics agree with imgaug's reference (gate: at least $min)"
[ -n "$agree" ] && [ "$agree" -ge "$min" ]
