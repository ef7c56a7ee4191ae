#!/usr/bin/env bash
# The test job: formatting, lints, the test suite, docs, then an end-to-end check that a
# dataset built from the default map validates and that pyarrow reads every table, and the
# Python package's tests.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo fmt --all -- --check
cargo clippy --release --all-targets -- -D warnings
cargo clippy --release -p uavnav-python --all-targets -- -D warnings
cargo test --release
# The extension's own unit tests (its worker crew); they link no Python.
cargo test --release -p uavnav-python
RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --release --quiet

out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
# Hugging Face `datasets` converts every folder it loads into Arrow files under ~/.cache, about
# half a gigabyte per run of these checks; they go in the temporary folder instead.
export HF_DATASETS_CACHE="$out/hf-datasets"
./target/release/uavnav build --preset quick --out "$out/quick"
./target/release/uavnav validate "$out/quick"
python3 scripts/check_readers.py "$out/quick"

# The Python package, built from this checkout by maturin (it reuses the release build above,
# so only the extension compiles), then its tests on the quick dataset: Gymnasium's checker,
# every flight of `quick` replayed through the environment as bench flew it, the vector env,
# load_dataset.
export PIP_BREAK_SYSTEM_PACKAGES=1  # a Debian system Python refuses pip installs without it
python3 -m pip install -q --disable-pip-version-check --root-user-action=ignore --no-build-isolation ./python
UAVNAV_TEST_DATASET="$out/quick" UAVNAV_BIN="$PWD/target/release/uavnav" \
    python3 -m unittest discover -s python/tests -v
bash scripts/augment_parity.sh
