#!/usr/bin/env bash
# What V011's flight rules make of flights ingested right and wrong (benchmark/v011_flights.rs):
# over `nd`, photos stood in for by the 2015 imagery against the dataset's 2010 map (another
# year's crops: the hard case), and over the default map, photos from the map itself. Builds the
# datasets it lacks (ND=out/nd from --preset nd, DEFAULT=out/default, or a quick build when that
# is missing). Publishes docs/results/v011-flights.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
SHARED=${SHARED:-../shared}
ND=${ND:-out/nd}
DEFAULT=${DEFAULT:-out/default}
publish_command="bash benchmark/v011_flights.sh"
cargo build --release --quiet --bin uavnav --example v011_flights
if [ ! -f "$ND/manifest.json" ]; then
    ./target/release/uavnav build --preset nd --map "$SHARED/maps/nd/naip_nd_2010-06-29.tif" --out "$ND"
fi
if [ ! -f "$DEFAULT/manifest.json" ]; then
    DEFAULT=out/quick
    [ -f "$DEFAULT/manifest.json" ] || ./target/release/uavnav build --preset quick --out "$DEFAULT"
fi
nd=$(./target/release/examples/v011_flights "$ND" "$SHARED/maps/nd/naip_nd_2015-09-26.tif" 184 30 1)
echo "$nd"
city=$(./target/release/examples/v011_flights "$DEFAULT" same 100 30 0)
echo "$city"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "Each route of the sample is taken as one flight, its frames' photos rendered from the"
    echo "first map named and its poses recorded as the case says; \`fail\` counts the routes V011"
    echo "fails. 'best-own' is how far the best perturbed pose's median similarity beats the route's"
    echo "own median. 'offset' is a route's registration offset (where its photos match the map"
    echo "best, from their recorded positions: the homing registration), p50 and p95 over routes;"
    echo "'misplaced' counts the routes beyond V011's limit (the larger of 20 m and 6 frame pixels,"
    echo "with the peak's mean NCC at least 0.02 above the recorded positions'), which fail whatever"
    echo "the perturbed poses say. The registration is of the route's pictures together: the peak of"
    echo "the mean of their NCC surfaces."
    echo
    echo "Another year's imagery over farmland (\`nd\`, 2015 photos, 2010 map):"
    echo
    echo '```'
    echo "$nd"
    echo '```'
    echo
    echo "The dataset's own map as the camera ($DEFAULT):"
    echo
    echo '```'
    echo "$city"
    echo '```'
})
publish v011-flights "V011 on flights ingested right and wrong" <<<"$page"
