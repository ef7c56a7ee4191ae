#!/usr/bin/env bash
# Prepares a fresh Debian machine for uavnav: system packages the build links against, the
# Python packages the reader and parity checks use, and the default data (scripts/fetch_data.sh).
# Idempotent: installs only what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

sudo_if_needed() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

# bubblewrap sandboxes process: policies (util-linux's prlimit and setpriv set its limits);
# headless chromium renders the leaderboard page in its test; ffmpeg decodes videos for `ingest --video`;
# slurm-wlm and munge make the one-node Slurm the cluster tests start (no service is enabled).
packages=(libgdal-dev gdal-bin pkg-config build-essential bubblewrap util-linux chromium ffmpeg slurm-wlm munge)
# npm and pip may come from elsewhere than Debian (nvm, pyenv): use them where they are.
command -v npm >/dev/null 2>&1 || packages+=(npm)
python3 -m pip --version >/dev/null 2>&1 || packages+=(python3-pip)
missing=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  sudo_if_needed apt-get update -qq
  DEBIAN_FRONTEND=noninteractive sudo_if_needed apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: error: cargo not found; install a Rust toolchain (rustup, Rust >= 1.85) first" >&2
  exit 1
fi

# A Debian system Python refuses pip installs without this (PEP 668); others ignore it.
export PIP_BREAK_SYSTEM_PACKAGES=1
if ! python3 -c "import numpy, PIL, pyarrow, datasets, gymnasium, maturin" >/dev/null 2>&1; then
  echo "setup: installing numpy, pillow, pyarrow, datasets, gymnasium, maturin for the checks and the Python package"
  python3 -m pip install -q --disable-pip-version-check --root-user-action=ignore \
    numpy pillow pyarrow "datasets==5.2.0" "gymnasium>=1,<2" "maturin>=1.9,<2"
fi

# The Kubernetes Job's test checks it against the Kubernetes API's schemas, which this package
# carries (no cluster, no download at test time).
if ! python3 -c "import kubernetes_validate" >/dev/null 2>&1; then
  echo "setup: installing kubernetes-validate for the Kubernetes Job's schema check"
  python3 -m pip install -q --disable-pip-version-check --root-user-action=ignore "kubernetes-validate==1.37.0"
fi

bash scripts/fetch_data.sh
