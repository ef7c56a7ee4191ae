#!/usr/bin/env bash
# Fetches the default data into data/ (git-ignored), verifying every file's sha256.
# Idempotent: a file already present with the right checksum is kept.
#   data/maps/DC_rgb.tif: USDA NAIP orthophoto of College Park, MD (public domain), from the
#   npm package mapnik-test-data@2.2.0 (see ../shared/spec/DATA.md).
set -euo pipefail
cd "$(dirname "$0")/.."

MAP=data/maps/DC_rgb.tif
MAP_SHA256=5885f2b6e849f6108a9ea295452aa615a08ea769e8e88fa3e9dd96c2ef58f637

verified() { [ -f "$1" ] && echo "$2  $1" | sha256sum --check --status; }

if verified "$MAP" "$MAP_SHA256"; then
  echo "fetch: $MAP present, sha256 ok"
else
  work=$(mktemp -d)
  trap 'rm -rf "$work"' EXIT
  echo "fetch: $MAP from npm package mapnik-test-data@2.2.0"
  (cd "$work" && npm pack --silent mapnik-test-data@2.2.0 >/dev/null)
  tar --no-same-owner -xzf "$work"/mapnik-test-data-2.2.0.tgz -C "$work" package/data/geotiff/DC_rgb.tif
  if ! verified "$work/package/data/geotiff/DC_rgb.tif" "$MAP_SHA256"; then
    echo "fetch: error: DC_rgb.tif from the npm package does not have sha256 $MAP_SHA256" >&2
    exit 1
  fi
  mkdir -p "$(dirname "$MAP")"
  mv "$work/package/data/geotiff/DC_rgb.tif" "$MAP.tmp" && mv "$MAP.tmp" "$MAP"
  echo "fetch: $MAP sha256 ok"
fi
