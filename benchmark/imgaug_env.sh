#!/usr/bin/env bash
# Makes (once) a throwaway venv under data/ with imgaug 0.4.0 and imagecorruptions, the
# references of the augmentations, and prints its path. imgaug needs numpy < 1.24.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=data/imgaug-venv
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import imgaug, imagecorruptions" 2>/dev/null; then
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install -q --disable-pip-version-check "numpy==1.23.5" "opencv-python-headless==4.8.1.78" \
    "scikit-image==0.21.0" "scipy<1.12" shapely imageio pillow six matplotlib >&2
  "$venv/bin/pip" install -q --disable-pip-version-check --no-deps imgaug==0.4.0 imagecorruptions==1.1.2 >&2
fi
echo "$venv"
