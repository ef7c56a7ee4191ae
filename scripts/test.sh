#!/usr/bin/env bash
# The test job: formatting, lints, the test suite, docs, then an end-to-end check that a
# dataset built from the default map validates and that pyarrow reads every table.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo fmt --all -- --check
cargo clippy --release --all-targets -- -D warnings
cargo test --release
RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --release --quiet

out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
./target/release/uavnav build --preset quick --out "$out/quick"
./target/release/uavnav validate "$out/quick"
python3 scripts/check_readers.py "$out/quick"
bash scripts/augment_parity.sh
