#!/usr/bin/env bash
# Temporal shift (issue 19, item 3): the angle-robust navigator trained on the `nd` dataset
# (built from the 2010 NAIP orthophoto), one model per training seed, flown through the
# `temporal` scenario over the dataset's map and again over the 2015 orthophoto of the same
# ground (`--flight-map`), with end-frame homing, beside `dead-reckoning+homing` over both.
# `uavnav report` pairs each model's two runs flight by flight; this script publishes the
# per-seed drop with its interval, the drop over the seeds, and the report's tables
# (docs/results/temporal-nd.md).
#
#   bash benchmark/temporal.sh                  # seeds 0 1 2, 4 epochs each (trained if missing)
#   SEEDS="0" bash benchmark/temporal.sh        # one seed
#
# A model directory with a finished training (as many epochs in log.csv as EPOCHS) is reused;
# REUSE=1 keeps the runs that already finished. Training takes about 45 min per seed on 2
# cores; each run of the scenario a few minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
SEEDS=${SEEDS:-0 1 2}
EPOCHS=${EPOCHS:-4}
REUSE=${REUSE:-0}
MAPS=../shared/maps/nd
BASE_MAP=$MAPS/naip_nd_2010-06-29.tif
OTHER_MAP=$MAPS/naip_nd_2015-09-26.tif
DATA=${DATA:-out/nd}
OUT=${OUT:-out/temporal/nd}
publish_command="SEEDS='$SEEDS' EPOCHS=$EPOCHS REUSE=$REUSE bash benchmark/temporal.sh"
uavnav=./target/release/uavnav
cargo build --release --quiet --bin uavnav
if [ ! -f "$DATA/manifest.json" ]; then
    $uavnav build --map "$BASE_MAP" --preset nd --out "$DATA" >/dev/null
fi
mkdir -p "$OUT"
runs=()
walls=()
fly() {  # fly NAME ARGS...: one run of the temporal scenario, unless REUSE=1 finds it done
    local name=$1 start=$SECONDS
    shift
    runs+=("$OUT/$name")
    if [ "$REUSE" = 1 ] && [ -f "$OUT/$name/results.json" ]; then
        echo "== $name: reusing $OUT/$name" >&2
        return
    fi
    echo "== $name" >&2
    $uavnav bench --dataset "$DATA" --scenario temporal --homing --out "$OUT/$name" --overwrite "$@" >/dev/null
    walls+=("$name: $((SECONDS - start)) s")
}
training=()
for seed in $SEEDS; do
    dir=out/models/nd-angle-robust-s$seed
    if [ ! -f "$dir/log.csv" ] || [ "$(tail -n +2 "$dir/log.csv" | wc -l)" -lt "$EPOCHS" ]; then
        rm -rf "$dir"
        echo "== training seed $seed on $DATA ($EPOCHS epochs)" >&2
        $uavnav train --dataset "$DATA" --model angle-robust --out "$dir" --epochs "$EPOCHS" --seed "$seed" | tail -n 1 >&2
    fi
    training+=("$seed|$dir")
    fly "s$seed-2010" --model "candle:$dir"
    fly "s$seed-2015" --model "candle:$dir" --flight-map "$OTHER_MAP"
done
fly dr-2010 --model dead-reckoning
fly dr-2015 --model dead-reckoning --flight-map "$OTHER_MAP"
$uavnav report "${runs[@]}" --out "$OUT/report" --overwrite >/dev/null

drops=$(python3 - "$OUT/report/comparisons.csv" "$OUT/report/summary.csv" "$(basename "$OTHER_MAP")" <<'PY'
"""Each model's run over the other year (A) against its run over the dataset's map (B): SR@25
over all flights and per set, then the mean drop over the training seeds."""
import csv, statistics, sys

sys.path.insert(0, "benchmark")
from paired import oriented

comparisons, summary, other = sys.argv[1:4]
suffix = f" over {other}"
pairs = []
for r in csv.DictReader(open(comparisons)):
    same = r["b"] if r["a"] == r["b"] + suffix else r["a"]
    o = oriented(r, same + suffix, same) if r["rate"] == "SR@25" else None
    if o is None:
        continue
    # other year - same year
    pairs.append({"b": same, "set": r["set"], "flights": r["flights"], "p_holm": r["p_holm"],
                  "rate_b": o["second"], "rate_a": o["first"], "difference": o["difference"],
                  "interval": o["interval"]})
if not pairs:
    sys.exit(f"{comparisons}: no run over {other} paired with its run over the dataset's map")
sets = []
for r in pairs:
    if r["set"] not in sets:
        sets.append(r["set"])
pct = lambda v: f"{100 * float(v):.1f}"
# As the report writes a bootstrap p-value: below the resolution of its 2000 draws, "< 0.0005".
p_text = lambda p: "< 0.0005" if p < 0.0005 else f"{p:.4f}"
print("| Model | Set | Flights | SR@25 same year | SR@25 other year | other - same | 95% interval | p (Holm) |")
print("|---|---|---|---|---|---|---|---|")
for r in pairs:
    ci = f"[{100 * r['interval'][0]:+.1f}, {100 * r['interval'][1]:+.1f}]" if r["interval"] else "-"
    print(f"| {r['b']} | {r['set']} | {r['flights']} | {pct(r['rate_b'])} % | {pct(r['rate_a'])} % | "
          f"{100 * float(r['difference']):+.1f} | {ci} | {p_text(float(r['p_holm']))} |")
print()
seeds = sorted({r["b"] for r in pairs if "nd-angle-robust-s" in r["b"]})
if seeds:
    print(f"Over the {len(seeds)} training seed(s) of the angle-robust navigator (+homing): mean SR@25 "
          "(and the range over seeds):")
    print()
    print("| Set | same year | other year | other - same |")
    print("|---|---|---|---|")
    for s in sets:
        of = [r for r in pairs if r["set"] == s and r["b"] in seeds]
        cols = []
        for key, sign in (("rate_b", ""), ("rate_a", ""), ("difference", "+")):
            v = [100 * float(r[key]) for r in of]
            cols.append(f"{statistics.mean(v):{sign}.1f} ({min(v):{sign}.1f} to {max(v):{sign}.1f})")
        print(f"| {s} | " + " | ".join(cols) + " |")
PY
)
echo "$drops"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    frames=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["counts"]["frames"])' "$DATA/manifest.json")
    echo "Dataset \`$DATA\` (preset \`nd\`, $frames frames, built from \`$(basename "$BASE_MAP")\`), scenario"
    echo "\`temporal\` (benchmark/scenarios/temporal.toml), every run with end-frame homing; the other year's runs"
    echo "fly over \`$(basename "$OTHER_MAP")\` (\`bench --flight-map\`) while the end frames and the models stay"
    echo "on the 2010 map. Each angle-robust model: \`uavnav train --model angle-robust --epochs $EPOCHS --seed S\`"
    echo "(MobileNetV2 features frozen). Wall time of each run on 2 threads: $(IFS=';'; echo "${walls[*]:-reused}" | sed 's/;/, /g')."
    echo
    echo "SR@25 over the dataset's map's year (2010) and the other year (2015), paired flight by flight"
    echo "(95 % interval of the difference: bootstrap over test routes; p Holm-adjusted over all of the"
    echo "report's comparisons):"
    echo
    echo "$drops"
    echo
    echo "## The report's table"
    echo
    cat "$OUT/report/table.md"
    echo
    echo "## Training"
    for note in "${training[@]}"; do
        seed=${note%%|*}; dir=${note#*|}
        echo
        echo "Seed $seed (\`$dir\`):"
        echo
        echo "| epoch | loss | test angle error (deg) | test class accuracy | seconds |"
        echo "|---|---|---|---|---|"
        tail -n +2 "$dir/log.csv" | awk -F, '{printf "| %s | %.3f | %.1f | %.1f%% | %.0f |\n", $1, $3, $4, 100 * $5, $6}'
    done
})
publish "temporal-nd" "Temporal shift: the same models over 2010 and 2015 imagery of one North Dakota quad" <<<"$page"
