#!/usr/bin/env bash
# Issue 19, item 2: vision that corrects dead reckoning on the `full` track. Flies
# `gallery-fix --homing` (registration on the train split's frames, then end-frame homing)
# beside `dead-reckoning --homing`, the best method without learned vision, on the `hard`
# scenario over the default dataset and on the `default` scenario over the `generalize`
# dataset (unseen start/end pairs, so train frames cover less of each test route). Publishes
# both reports' tables, the paired differences, and the targets: at least 30 points of SR@25
# over dead-reckoning+homing on `hard`, and at least its equal on `generalize`
# (docs/results/gallery-fix.md).
#   bash benchmark/gallery_fix.sh            # datasets built if missing
# REUSE=1 keeps the runs that already finished.
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
REUSE=${REUSE:-0}
OUT=${OUT:-out/gallery_fix}
publish_command="REUSE=$REUSE bash benchmark/gallery_fix.sh"
uavnav=./target/release/uavnav
cargo build --release --quiet --bin uavnav
for preset in default generalize; do
    if [ ! -f "out/$preset/manifest.json" ]; then
        $uavnav build --preset "$preset" --out "out/$preset" >/dev/null
    fi
done
mkdir -p "$OUT"
walls=()
fly() {  # fly DATASET SCENARIO NAME ARGS...: one run on the full track with homing
    local data=$1 scenario=$2 name=$3 start=$SECONDS
    shift 3
    if [ "$REUSE" = 1 ] && [ -f "$OUT/$name/results.json" ]; then
        echo "== $name: reusing $OUT/$name" >&2
        return
    fi
    echo "== $name" >&2
    $uavnav bench --dataset "$data" --scenario "$scenario" --track full --homing --out "$OUT/$name" --overwrite "$@" \
        >/dev/null
    walls+=("$name: $((SECONDS - start)) s")
}
fly out/default hard hard-gallery-fix --model gallery-fix
fly out/default hard hard-dead-reckoning --model dead-reckoning
fly out/generalize default generalize-gallery-fix --model gallery-fix
fly out/generalize default generalize-dead-reckoning --model dead-reckoning
for case in hard generalize; do
    $uavnav report "$OUT/$case-gallery-fix" "$OUT/$case-dead-reckoning" --out "$OUT/$case-report" --overwrite >/dev/null
done

verdict=$(python3 - "$OUT" <<'PY'
"""gallery-fix+homing minus dead-reckoning+homing, SR@25, from each report's paired comparisons."""
import csv, sys

sys.path.insert(0, "benchmark")
from paired import oriented

out = sys.argv[1]
A, B = "gallery-fix+homing", "dead-reckoning+homing"
lines = []
for case, sets, need in (("hard", ["w/"], 0.30), ("generalize", ["w/o", "w/"], 0.0)):
    rows = {r["set"]: r for r in csv.DictReader(open(f"{out}/{case}-report/comparisons.csv")) if r["rate"] == "SR@25"}
    for s in sets:
        r = rows.get(s)
        if r is None:
            sys.exit(f"{case}: no SR@25 comparison for set {s}")
        o = oriented(r, A, B)
        if o is None:
            sys.exit(f"{case}: comparison of {r['a']} and {r['b']}, not of {A} and {B}")
        d = o["difference"]
        lo, hi = o["interval"] or (float("nan"),) * 2
        met = d >= need - 1e-12
        target = f"at least +{100 * need:.0f}" if need > 0 else "at least its equal"
        lines.append(f"- `{case}`, {s} ({r['flights']} flights): {A} {100 * o['first']:.1f} %, "
                     f"{B} {100 * o['second']:.1f} %, difference {100 * d:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}] "
                     f"(target {target}: {'met' if met else 'MISSED'}).")
print("\n".join(lines))
PY
)
echo "$verdict"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "\`gallery-fix\` registers each view on the train split's unaugmented frames (every 4th of a route, at"
    echo "half size) and steers from the fixed position; both models fly with end-frame homing on the \`full\`"
    echo "track. \`hard\` over \`out/default\` (benchmark/scenarios/hard.toml); \`default\` over \`out/generalize\`"
    echo "(each route its own start/end pair). Neither model is trained, so there are no training seeds; the"
    echo "intervals are over test routes. Wall time of each run on 2 threads: $(IFS=';'; echo "${walls[*]:-reused}" | sed 's/;/, /g')."
    echo
    echo "$verdict"
    echo
    echo "## \`hard\`, default dataset"
    echo
    cat "$OUT/hard-report/table.md"
    echo
    echo "## \`default\` scenario, generalize dataset"
    echo
    cat "$OUT/generalize-report/table.md"
})
publish "gallery-fix" "gallery-fix: vision that corrects dead reckoning, against dead reckoning with homing" <<<"$page"
