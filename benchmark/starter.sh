#!/usr/bin/env bash
# The starter kit (python/starter/run.sh) run end to end as a participant runs it: train with
# PyTorch on CPU, export ONNX, `uavnav check`, fly the quick scenario beside the baselines.
# Publishes docs/results/starter-quick.md: the training time, the check's verdict, and the
# table of the leaderboard page (SR@25 with intervals, ms/step).
#   bash benchmark/starter.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
EPOCHS=${EPOCHS:-4}
OUT=${OUT:-out/starter}
publish_command="EPOCHS=$EPOCHS bash benchmark/starter.sh"
start=$SECONDS
EPOCHS=$EPOCHS OUT=$OUT bash python/starter/run.sh
kit_s=$((SECONDS - start))
page=$(set -e
{
    echo "\`bash python/starter/run.sh\` (EPOCHS=$EPOCHS) from data to the leaderboard page in $kit_s s on this"
    echo "machine, the PyTorch install not counted when it was there already. Training (\`python/starter/train.py\`):"
    echo
    echo '```'
    cat "$OUT/train.log"
    echo '```'
    echo
    echo "\`uavnav check\` on the exported file:"
    echo
    echo '```'
    cat "$OUT/check.txt"
    echo '```'
    echo
    echo "The leaderboard page's table (\`$OUT/site/table.md\`; w/o = the ideal set, w/ = all disturbed sets):"
    echo
    awk '/^\| Model/ {p = 1} p && /^$/ {exit} p' "$OUT/site/table.md"
})
publish starter-quick "The starter kit, run end to end on \`quick\`" <<<"$page"
cat docs/results/starter-quick.md
