#!/usr/bin/env bash
# The navigator head's training step against PyTorch on this CPU: one step (forward with
# dropout, backward, AdamW; batch 128 of cached features) of uavnav's packed trainer
# (benchmark/head_training.rs) and of the same network written in PyTorch
# (benchmark/head_training.py, checked to have the same parameter count), alternated round by
# round in one run at 1 and 2 threads; once per thread count also the step as candle's graph
# took it before. With DATASET set (a built dataset, e.g. out/default), then one epoch of
# `uavnav train --model angle-robust` on it, features cached first, and its seconds from the
# training log. Publishes docs/results/head-training.md (benchmark/publish.sh).
#
#   bash benchmark/head_training.sh                       # the step alone
#   DATASET=out/default bash benchmark/head_training.sh   # and an epoch on `default`
#
# PyTorch comes from PyPI into a venv the script makes (VENV, default out/venv-torch;
# TORCH_VERSION, default 2.16.0). ROUNDS (default 5) alternated rounds of STEPS (default 10)
# timed steps each.
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
publish_command="${DATASET:+DATASET=$DATASET }bash benchmark/head_training.sh"
rounds=${ROUNDS:-5}
steps=${STEPS:-10}
venv=${VENV:-out/venv-torch}
torch_version=${TORCH_VERSION:-2.16.0}

cargo build --release --quiet --example head_training --bin uavnav
if ! "$venv/bin/python" -c "import torch; assert torch.__version__.startswith('$torch_version')" 2>/dev/null; then
    echo "head_training: installing torch==$torch_version into $venv" >&2
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check "torch==$torch_version" numpy
fi
parameters=$(./target/release/examples/head_training packed 1 | sed 's/.*parameters \([0-9]*\).*/\1/')

field() { sed "s/^/ /; s/.* $1 \([^ ]*\).*/\1/"; }
declare -A ours theirs
lines=()
for round in $(seq 1 "$rounds"); do
    for threads in 1 2; do
        a=$(RAYON_NUM_THREADS=$threads ./target/release/examples/head_training packed "$steps")
        b=$(OMP_NUM_THREADS=$threads "$venv/bin/python" benchmark/head_training.py "$threads" "$steps" 128 "$parameters")
        echo "round $round: $a" >&2
        echo "round $round: $b" >&2
        ours[$threads]+="$(field step_ms <<<"$a") "
        theirs[$threads]+="$(field step_ms <<<"$b") "
        lines+=("$a" "$b")
    done
done
graph=()
for threads in 1 2; do
    graph[$threads]=$(RAYON_NUM_THREADS=$threads ./target/release/examples/head_training graph 3 | field step_ms)
done
torch_name=$(field impl <<<"${lines[1]}")
median() { tr ' ' '\n' | sed '/^$/d' | sort -g | awk '{v[NR] = $1} END {print v[int(NR / 2) + 1]}'; }

epoch_section=""
if [ -n "${DATASET:-}" ]; then
    model_dir=$(mktemp -d out/head-training-epoch.XXXXXX)
    # Fill the feature cache first (its own run), so that the epoch timed is the head's alone.
    ./target/release/uavnav train --dataset "$DATASET" --model angle-robust --out "$model_dir/warm" --epochs 1 \
        --max-batches 1 >/dev/null
    started=$(date +%s.%N)
    ./target/release/uavnav train --dataset "$DATASET" --model angle-robust --out "$model_dir/epoch" --epochs 1 \
        --threads 2 >&2
    wall=$(echo "$(date +%s.%N) - $started" | bc)
    epoch_s=$(tail -n 1 "$model_dir/epoch/log.csv" | cut -d, -f6)
    epoch_section=$(
        echo "## One epoch on \`$DATASET\`"
        echo
        echo "\`uavnav train --dataset $DATASET --model angle-robust --epochs 1 --threads 2\`, MobileNetV2 features"
        echo "already cached (a first run filled the cache): the epoch's own time from \`log.csv\` (batches,"
        echo "the test pass, the checkpoint) is **${epoch_s} s** (target: at most 200 s); the whole command,"
        echo "loading the dataset and its features included, took $(printf '%.0f' "$wall") s."
        echo
        echo '```'
        cat "$model_dir/epoch/log.csv"
        echo '```'
    )
    rm -rf "$model_dir"
fi

page=$(set -e
    echo "One training step of the angle-robust navigator's head (Config::paper: 6 tokens, width 512,"
    echo "4 layers, 8 heads, FFN 1024, 100 classes; $parameters parameters in both), batch 128 of cached"
    echo "MobileNetV2 features, dropout on, AdamW. uavnav: the packed trainer (\`models::head\`, what"
    echo "\`uavnav train\` runs with the backbone frozen), the batch drawn as an epoch draws it; $torch_name:"
    echo "the same network in \`benchmark/head_training.py\`. Each figure is the median over $rounds"
    echo "alternated rounds of each round's median of $steps steps."
    echo
    echo "| threads | uavnav (ms per step) | PyTorch (ms per step) | uavnav / PyTorch | candle graph, before (ms per step) |"
    echo "|---|---|---|---|---|"
    for threads in 1 2; do
        a=$(median <<<"${ours[$threads]}")
        b=$(median <<<"${theirs[$threads]}")
        echo "| $threads | $a | $b | $(echo "scale=2; $a / $b" | bc | sed 's/^\./0./')x | ${graph[$threads]} |"
    done
    echo
    echo "Target: uavnav at most 1.0x PyTorch at 1 and at 2 threads."
    echo
    echo "Every round:"
    echo
    echo '```'
    printf '%s\n' "${lines[@]}"
    echo '```'
    if [ -n "$epoch_section" ]; then
        echo
        echo "$epoch_section"
    fi
)
publish head-training "Navigator head training step: uavnav against PyTorch on CPU" <<<"$page"
