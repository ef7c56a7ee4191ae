#!/usr/bin/env bash
# Maps larger than memory (issue 21): `uavnav build --preset default --augmented-copies 0`
# (the 184 base routes) on the default map held in memory, against the same build from a VRT
# that mosaics the default map 20 x 20 (30820 x 38260 px, 3.5 GB as RGB;
# benchmark/mosaic_vrt.rs) read window by window under a 2 GiB address-space limit
# (`ulimit -v`), in alternating rounds, each side keeping its fastest. Then, once each: the
# default map read by windows (`--map-cache-mb 16`), whose dataset must equal the in-memory
# one byte for byte, and `generalize` with 6 routes over the mosaic (start and end anywhere on
# it, so the routes cross it and the tile cache keeps reading new tiles).
# Prints frames per second and peak memory; publishes docs/results/map-windows.md.
#   benchmark/map_windows.sh [OUT_DIR]   (default: a temporary directory, removed after)
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
ROUNDS=${ROUNDS:-2}
LIMIT_KB=$((2 * 1024 * 1024))
publish_command="bash benchmark/map_windows.sh"
cargo build --release --quiet --bin uavnav --example mosaic_vrt
if [ -n "${1:-}" ]; then out=$1; mkdir -p "$out"; else out=$(mktemp -d); trap 'rm -rf "$out"' EXIT; fi
./target/release/examples/mosaic_vrt "$out/mosaic.vrt" 20 20

# build NAME LIMIT_KB|unlimited ARGS...: one build into $out/NAME; prints
# "fps frames rss_kb render_ms" (render_ms: CPU per frame, summed over threads).
build() {
    local name=$1 limit=$2
    shift 2
    rm -rf "${out:?}/$name"
    /usr/bin/time -o "$out/$name.time" -f "%M" bash -c 'ulimit -v "$0"; exec "$@"' "$limit" \
        ./target/release/uavnav build --threads 2 --out "$out/$name" "$@" >"$out/$name.txt"
    local fps frames render
    fps=$(sed -n 's/^ *\([0-9.]*\) frames\/s.*/\1/p' "$out/$name.txt")
    frames=$(sed -n 's/^built [^:]*: [0-9]* routes, \([0-9]*\) frames.*/\1/p' "$out/$name.txt")
    render=$(sed -n 's/^ *per frame: render \([0-9.]*\) ms.*/\1/p' "$out/$name.txt")
    echo "$fps $frames $(tail -n 1 "$out/$name.time") $render"
}

best_memory="" best_mosaic=""
for round in $(seq "$ROUNDS"); do
    read -r fps_m frames_m rss_m render_m < <(build memory unlimited --preset default --augmented-copies 0)
    grep -q "map: held in memory" "$out/memory.txt"
    read -r fps_v frames_v rss_v render_v < <(build mosaic "$LIMIT_KB" --preset default --augmented-copies 0 --map "$out/mosaic.vrt")
    grep -q "map: read by windows" "$out/mosaic.txt"
    rm -rf "${out:?}/mosaic"
    echo "round $round: in memory $fps_m frames/s ($rss_m KB); mosaic by windows under 2 GiB $fps_v frames/s ($rss_v KB)"
    if [ -z "$best_memory" ] || awk "BEGIN{exit !($fps_m > ${best_memory%% *})}"; then best_memory="$fps_m $frames_m $rss_m $render_m"; fi
    if [ -z "$best_mosaic" ] || awk "BEGIN{exit !($fps_v > ${best_mosaic%% *})}"; then best_mosaic="$fps_v $frames_v $rss_v $render_v"; fi
done
read -r fps_w frames_w rss_w render_w < <(build windowed unlimited --preset default --augmented-copies 0 --map-cache-mb 16)
grep -q "map: read by windows" "$out/windowed.txt"
if diff -rq "$out/memory" "$out/windowed" >/dev/null; then identical=yes; else identical=NO; fi
rm -rf "${out:?}/windowed" "${out:?}/memory"
read -r fps_g frames_g rss_g render_g < <(build spread "$LIMIT_KB" --preset generalize --routes 6 --augmented-copies 0 --map "$out/mosaic.vrt")
rm -rf "${out:?}/spread"
cat "$out/mosaic.txt"

table=$(python3 - $best_memory $best_mosaic "$fps_w" "$frames_w" "$rss_w" "$render_w" "$identical" \
    "$fps_g" "$frames_g" "$rss_g" "$render_g" <<'PY'
import sys
a = sys.argv[1:]
run = lambda i: (float(a[i]), int(a[i + 1]), int(a[i + 2]), float(a[i + 3]))
mem, mosaic, windowed = run(0), run(4), run(8)
identical = a[12]
spread = run(13)
ref = mem[0]
def row(what, map_, held, r):
    fps, frames, rss, render = r
    return f"| {what} | {map_} | {held} | {frames:,} | {fps:,.0f} | {fps / ref:.0%} | {render:.3f} | {rss / 1024:,.0f} |"
print("| build | map | pixels | frames | frames/s | of in-memory frames/s | render ms/frame (CPU) | peak memory, MB |")
print("|---|---|---|---:|---:|---:|---:|---:|")
print(row("`default`", "default map, 1541 x 1913 px", "in memory", mem))
print(row("`default`", "20 x 20 mosaic (VRT), 30820 x 38260 px", "by windows, 512 MiB cache, `ulimit -v` 2 GiB", mosaic))
print(row("`default`", "default map", "by windows, `--map-cache-mb 16`", windowed))
print(row("`generalize --routes 6`", "20 x 20 mosaic, routes across it", "by windows, 512 MiB cache, `ulimit -v` 2 GiB", spread))
print()
ok = mosaic[0] >= 0.7 * ref and mosaic[2] <= 2 * 1024 * 1024
print(f"The mosaic builds at {mosaic[0] / ref:.0%} of the in-memory build's frames per second, with a peak of "
      f"{mosaic[2] / 1024:,.0f} MB (target: at least 70 %, at most 2 GB: {'met' if ok else 'MISSED'}). "
      f"The default map read by windows gives the in-memory dataset byte for byte: {identical}.")
PY
)
echo "$table"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "\`uavnav build --threads 2 --augmented-copies 0\`, frames per second of the frame stage as the build prints it;"
    echo "peak memory is the build's maximum resident set (\`/usr/bin/time\`). The in-memory and mosaic builds are the"
    echo "fastest of $ROUNDS alternating rounds; the other two ran once."
    echo
    echo "$table"
})
publish map-windows "Maps larger than memory: building from a 20 x 20 mosaic read by windows" <<<"$page"
[ "$identical" = yes ]
