#!/usr/bin/env bash
# Video ingest speed: a DJI-style clip rendered from the default map (benchmark/video_clip.rs:
# 60 s of 1920x1080 at 30 fps, H.264, with its SRT track) ingested by `uavnav ingest --video
# --every-s 1` (60 of its 1800 frames), against `ffmpeg` extracting the same 60 frames to PNG
# alone (the same select filter). Three alternating rounds; each side keeps its fastest.
# Prints video frames decoded per second and frames written per second, and publishes
# docs/results/video-ingest.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
OUT=${OUT:-out/video_ingest}
LENGTH_S=${LENGTH_S:-60}
EVERY_S=${EVERY_S:-1}
ROUNDS=${ROUNDS:-3}
publish_command="LENGTH_S=$LENGTH_S EVERY_S=$EVERY_S bash benchmark/video_ingest.sh"
cargo build --release --quiet
cargo build --release --quiet --example video_clip
mkdir -p "$OUT"
if [ ! -f "$OUT/clip/DJI_0001.SRT" ]; then
    ./target/release/examples/video_clip "$OUT/clip" "$LENGTH_S" 1920 1080 30
fi
video="$OUT/clip/DJI_0001.MP4"
decoded=$(ffprobe -v error -select_streams v:0 -count_packets -show_entries stream=nb_read_packets -of csv=p=0 "$video")

ingest() {
    /usr/bin/time -o "$OUT/ingest.time" -f "%e %M" ./target/release/uavnav ingest --video "$video" \
        --every-s "$EVERY_S" --out "$OUT/dataset" --overwrite >"$OUT/ingest.txt"
}
extract() {
    rm -rf "$OUT/png" && mkdir -p "$OUT/png"
    /usr/bin/time -o "$OUT/ffmpeg.time" -f "%e %M" ffmpeg -v error -nostdin -i "$video" \
        -filter_script:v "$OUT/select.txt" -vsync 0 "$OUT/png/%05d.png"
}
# The frames ingest takes, from its manifest, as ffmpeg's select filter.
ingest
python3 - "$OUT/dataset/manifest.json" "$OUT/select.txt" <<'PY'
import json, sys
taken = json.load(open(sys.argv[1]))["ingested"][0]["video"]["taken"]
open(sys.argv[2], "w").write("select='" + "+".join(f"eq(n,{t['frame_count'] - 1})" for t in taken) + "'")
PY
taken=$(python3 -c 'import json, sys; print(len(json.load(open(sys.argv[1]))["ingested"][0]["video"]["taken"]))' "$OUT/dataset/manifest.json")
best_ingest="" best_ffmpeg=""
for round in $(seq "$ROUNDS"); do
    ingest && extract
    read -r wall_i mem_i <"$OUT/ingest.time"
    read -r wall_f mem_f <"$OUT/ffmpeg.time"
    echo "round $round: ingest $wall_i s ($mem_i KB), ffmpeg to PNG $wall_f s ($mem_f KB)"
    if [ -z "$best_ingest" ] || awk "BEGIN{exit !($wall_i < ${best_ingest% *})}"; then best_ingest="$wall_i $mem_i"; fi
    if [ -z "$best_ffmpeg" ] || awk "BEGIN{exit !($wall_f < ${best_ffmpeg% *})}"; then best_ffmpeg="$wall_f $mem_f"; fi
done
pngs=$(find "$OUT/png" -name '*.png' | wc -l)
[ "$pngs" -eq "$taken" ] || { echo "ffmpeg wrote $pngs PNGs, ingest took $taken frames" >&2; exit 1; }
cat "$OUT/ingest.txt"
table=$(python3 - "$decoded" "$taken" $best_ingest $best_ffmpeg <<'PY'
import sys
decoded, taken = int(sys.argv[1]), int(sys.argv[2])
wi, mi, wf, mf = float(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6])
print("| | wall s | video frames decoded/s | frames written/s | peak memory of its largest process, MB |")
print("|---|---:|---:|---:|---:|")
print(f"| `uavnav ingest --video` (to the dataset's 320x180 PNG frames, labelled, in Parquet) | {wi:.2f} | {decoded / wi:,.0f} | {taken / wi:.1f} | {mi / 1024:.0f} |")
print(f"| `ffmpeg` extracting the same frames to full-size PNG alone | {wf:.2f} | {decoded / wf:,.0f} | {taken / wf:.1f} | {mf / 1024:.0f} |")
print()
print(f"ingest takes {wi / wf:.2f}x the time of ffmpeg's extraction alone ({wf / wi:.2f}x its speed).")
PY
)
echo "$table"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "A ${LENGTH_S} s clip of 1920x1080 at 30 fps (H.264, $decoded frames) rendered from the default map by"
    echo "\`benchmark/video_clip.rs\`; $taken frames taken, one every $EVERY_S s. Fastest of $ROUNDS alternating rounds."
    echo
    echo "$table"
})
publish video-ingest "Video ingest: \`uavnav ingest --video\` against \`ffmpeg\` extracting the same frames" <<<"$page"
