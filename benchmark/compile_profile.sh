#!/usr/bin/env bash
# What the release profile's per-crate cuts (Cargo.toml, `[profile.release.package.*]`) buy and
# cost: the demo's cold build (`--no-default-features`) in two fresh target folders, once with
# Cargo.toml as it is and once with those tables removed (every crate at opt-level 3 with line
# tables, as before the cuts), each with `--timings`; then the hot paths flown by both binaries
# in alternated rounds: building `quick`, validating it, caching its features and training two
# epochs of the navigator, and flying the `quick` scenario with that model. Publishes
# docs/results/compile.md with both builds' wall and CPU time, the slowest crates and each hot
# path's median time per binary with the ratio.
#
#   ROUNDS=2 bash benchmark/compile_profile.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
ROUNDS=${ROUNDS:-2}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cargo fetch --quiet  # downloads are not compile time
# Two clones of HEAD, one with the cuts removed, so that this tree's Cargo.toml is never touched.
git clone --quiet . "$work/cut-tree"
git clone --quiet . "$work/uncut-tree"
python3 - "$work/uncut-tree/Cargo.toml" <<'EOF'
import sys
out, skip = [], False
for line in open(sys.argv[1]):
    if line.startswith("["):
        skip = line.startswith("[profile.release.package.")
    if not skip:
        out.append(line)
open(sys.argv[1], "w").write("".join(out))
EOF
if cmp -s "$work/cut-tree/Cargo.toml" "$work/uncut-tree/Cargo.toml"; then
    echo "compile_profile.sh: Cargo.toml has no [profile.release.package.*] table to compare against" >&2
    exit 2
fi
build() {  # build NAME: a cold lean build of $work/NAME-tree into $work/NAME (timings included)
    local name=$1 start
    start=$SECONDS
    if ! (cd "$work/$name-tree" && CARGO_TARGET_DIR="$work/$name" cargo build --release --quiet \
        --no-default-features --timings) >"$work/$name.log" 2>&1; then
        echo "compile_profile.sh: the $name build failed:" >&2
        tail "$work/$name.log" >&2
        exit 1
    fi
    echo $((SECONDS - start)) >"$work/$name.wall"
}
echo "== cold build with the cuts" >&2
build cut
echo "== cold build without them" >&2
build uncut
timed() {  # timed OUT_FILE CMD...: appends CMD's wall time in seconds to OUT_FILE
    local file=$1 start
    shift
    start=$(date +%s.%N)
    "$@" >/dev/null
    python3 -c 'import sys; print("%.2f" % (float(sys.argv[2]) - float(sys.argv[1])))' "$start" "$(date +%s.%N)" >>"$file"
}
hot() {  # hot NAME: one round of the hot paths with $work/NAME's binary
    local name=$1 b="$work/$1/release/uavnav" d="$work/run-$1"
    rm -rf "$d"
    mkdir -p "$d"
    echo "== hot paths, $name binary" >&2
    timed "$work/$name.build" "$b" build --preset quick --out "$d/quick"
    timed "$work/$name.validate" "$b" validate "$d/quick"
    timed "$work/$name.train" "$b" train --dataset "$d/quick" --model angle-robust --out "$d/model" --epochs 2 --t0 2 \
        --cache "$d/features"
    timed "$work/$name.bench" "$b" bench --dataset "$d/quick" --model "candle:$d/model" --scenario quick --flights-together 8 \
        --out "$d/bench"
    rm -rf "$d"
}
for _ in $(seq "$ROUNDS"); do
    hot cut
    hot uncut
done
page=$(
    set -e
    python3 - "$work" <<'EOF'
import json, re, statistics, sys
work = sys.argv[1]
def units(name):
    html = open(f"{work}/{name}/cargo-timings/cargo-timing.html").read()
    return json.loads(re.search(r"const UNIT_DATA = (\[.*?\]);\n", html, re.S).group(1))
builds = {name: (int(open(f"{work}/{name}.wall").read()), units(name)) for name in ("uncut", "cut")}
print("The demo's cold release build (`cargo build --release --no-default-features`, crates already downloaded)")
print("on this machine, one after the other in the same run, and the hot paths flown by both binaries in alternated")
print("rounds. `uncut`: every crate at opt-level 3 with line tables (Cargo.toml without its")
print("`[profile.release.package.*]` tables); `cut`: Cargo.toml as it is.")
print()
print("| build | wall (s) | compile units | CPU time of the units (s) |")
print("|---|---|---|---|")
for name, (wall, us) in builds.items():
    print(f"| {name} | {wall} | {len(us)} | {sum(u['duration'] for u in us):.0f} |")
uncut, cut = builds["uncut"][0], builds["cut"][0]
print(f"| ratio cut / uncut | {cut / uncut:.2f} | | |")
print()
print("The slowest units (seconds of wall time each, as `--timings` records them):")
print()
print("| crate | uncut | cut |")
print("|---|---|---|")
def by_name(us):
    out = {}
    for u in us:
        out[u["name"]] = out.get(u["name"], 0.0) + u["duration"]
    return out
a, b = by_name(builds["uncut"][1]), by_name(builds["cut"][1])
for name in sorted(a, key=lambda n: -a[n])[:12]:
    print(f"| {name} | {a[name]:.1f} | {b.get(name, 0.0):.1f} |")
print()
print("Hot paths, median seconds over the rounds (each round: build `quick`, validate it, cache its features and")
print("train the navigator two epochs, fly the `quick` scenario with it):")
print()
print("| hot path | uncut (s) | cut (s) | cut / uncut |")
print("|---|---|---|---|")
for path in ("build", "validate", "train", "bench"):
    m = {name: statistics.median(float(x) for x in open(f"{work}/{name}.{path}").read().split()) for name in ("uncut", "cut")}
    print(f"| {path} | {m['uncut']:.2f} | {m['cut']:.2f} | {m['cut'] / m['uncut']:.2f} |")
EOF
)
publish_command="ROUNDS=$ROUNDS bash benchmark/compile_profile.sh"
echo "$page" | publish compile "The release profile's cuts: cold build time and the hot paths"
