#!/usr/bin/env bash
# DAgger for the angle-robust navigator (issue 19, item 1): a navigator that arrives without
# homing, on the `paper` track. Iteration 0 is the navigator of benchmark/navigator_table.sh
# (EPOCHS0 epochs on the dataset, MobileNetV2 features frozen). Iteration i flies every model of
# the iterations before it over the train routes (`train --dagger`, ROLLOUTS flights per route
# each, wind, altitude and weather drawn per flight), labels every view they visit with the
# oracle's heading (views past the end included, labelled back toward it), and trains on the
# dataset plus those views, starting from iteration i-1's weights (`--init`) for EPOCHS more
# epochs. Every iteration is flown alone (no homing) through SCENARIO; per training seed,
# `uavnav report` puts its iterations side by side with 95 % intervals over routes and paired
# differences, and the table, the per-set rows and the training logs are published to
# docs/results/dagger-$PRESET-$SCENARIO-s$SEED.md. Then benchmark/dagger_seeds.py reads every
# seed's page there (whichever day or machine it came from) and publishes the mean and range over
# the seeds to docs/results/dagger-$PRESET-$SCENARIO.md.
#
# Which iteration to keep is chosen without the test routes (Ross et al. return the best of the
# iterations' policies on validation), by each iteration's own rollouts: closed-loop flights of
# it alone over every train route, wind, altitude and weather drawn per flight, the ones the next
# iteration trains on. `uavnav rollouts` reads the earlier iterations' sets back from the
# rollout cache (training flew them) and flies the last one's; the iteration whose flights
# reached the end (within one step) most often is the chain's result (of equals, the one with
# the smaller median closest approach, then the earlier).
# SELECT=benchmark/dagger_select.toml instead flies every iteration through that scenario over
# the train routes (`bench --routes train`: 100 ideal flights and 60 with every disturbance,
# about 6 min an iteration on `default`) and keeps the highest mean of its ideal and disturbed
# SR@25; SELECT= (empty) chooses nothing. Only the chosen iteration is then flown through
# SCENARIO over the test routes (the test routes are looked at once); TESTS=all flies every
# iteration there too, for the progression (it costs one run of SCENARIO per iteration), and
# SELECT= implies it. The page records the chain's wall time: the sum of its trainings
# (rollouts included), its choice and its test runs.
#
#   PRESET=default SCENARIO=default ITERATIONS=3 bash benchmark/dagger.sh
#   SEEDS="1 2" ... bash benchmark/dagger.sh          # one chain of iterations per training seed
#   SUMMARY_ONLY=1 PRESET=default SCENARIO=default bash benchmark/dagger.sh   # the summary alone
#   (from the pages of the newest page's commit; COMMIT=<sha prefix> names another)
#   UAVNAV=/path/to/uavnav ... bash benchmark/dagger.sh   # that binary, not this tree's build
#
# A model directory with a finished training is reused (delete it to retrain; a model trained
# again loses its runs too), unless the models it was trained from have changed since: an
# iteration after one that was trained again is trained again too. An interrupted training
# continues exactly from its resume point (`train --resume`, which refuses one of another
# recipe or inputs). REUSE=1 keeps the bench runs that finished and finishes an interrupted
# one (`bench --resume`). Iteration i flies the last iteration's rollouts (the earlier sets are
# read back from the rollout cache, `rollouts/` in the feature cache) and trains one epoch over
# the dataset and every rollout frame so far. Cost on 2 cores and `default`, from the parts
# measured alone at 7e3e1d8 (an epoch 178-201 s on the dataset, growing with the rollout frames;
# a set of rollouts about 200-270 s; the 280 test flights 535 s): iteration 0 about 10 min, each
# later iteration 8 to 12 min, the choice about 5 min (the last iteration's set), the test run 9:
# a chain of about 55 min, where choosing by four bench runs over the train routes made it 75.
# Caching the dataset's features first (once per machine) adds a backbone pass over its frames.
# On a machine with a third of that floating-point speed (seen 2026-12-22: an epoch 504 s, and
# numpy's 2-thread sgemm at 38 GFLOP/s) everything takes about 3.4 times as long.
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
PRESET=${PRESET:-quick}
SCENARIO=${SCENARIO:-quick}
ITERATIONS=${ITERATIONS:-3}  # on `default`, two met the targets on seed 0, seed 1 needed three
SEEDS=${SEEDS:-0}
EPOCHS0=${EPOCHS0:-3}
T0=${T0:-3}
EPOCHS=${EPOCHS:-1}
LR=${LR:-5e-4}
ROLLOUTS=${ROLLOUTS:-1}
REUSE=${REUSE:-0}
SELECT=${SELECT-rollouts}
SUMMARY_ONLY=${SUMMARY_ONLY:-0}
TESTS=${TESTS:-chosen}
[ -n "$SELECT" ] || TESTS=all  # nothing to choose by: every iteration is flown over the test routes
case "$TESTS" in chosen | all) ;; *) echo "dagger.sh: TESTS must be chosen or all, not '$TESTS'" >&2; exit 2 ;; esac
TOGETHER=${TOGETHER:-8}  # flights stepped together: the same results, about 1.3x the throughput
DATA=${DATA:-out/$PRESET}
OUT=${OUT:-out/dagger/$PRESET-$SCENARIO}
summary() {  # the mean over the seeds' pages of this preset and scenario made at one commit
    publish_command="SUMMARY_ONLY=1 PRESET=$PRESET SCENARIO=$SCENARIO${COMMIT:+ COMMIT=$COMMIT} bash benchmark/dagger.sh"
    local table  # read first, so that a failure publishes nothing
    table=$(python3 benchmark/dagger_seeds.py "docs/results/dagger-$PRESET-$SCENARIO" ${COMMIT:+--commit "$COMMIT"})
    echo "$table" | publish "dagger-$PRESET-$SCENARIO" "DAgger iterations over training seeds: \`$PRESET\` dataset, \`$SCENARIO\` scenario"
}
if [ "$SUMMARY_ONLY" = 1 ]; then
    summary
    exit
fi
if [ -n "${UAVNAV:-}" ]; then  # a binary of its own: a chain of hours keeps one while the tree moves on
    uavnav=$UAVNAV
else
    uavnav=./target/release/uavnav
    cargo build --release --quiet --bin uavnav
fi
if [ ! -f "$DATA/manifest.json" ]; then
    $uavnav build --preset "$PRESET" --out "$DATA" >/dev/null
fi
mkdir -p "$OUT"
# The backbone's features of every dataset frame, cached before the chain (a cache shared by every
# seed and iteration; a warm cache makes this a read): a one-batch training that computes them.
rm -rf "$OUT/.features"
start=$SECONDS
$uavnav train --dataset "$DATA" --model angle-robust --out "$OUT/.features" --epochs 1 --max-batches 1 >"$OUT/features.log"
echo "features cached in $((SECONDS - start)) s" >>"$OUT/features.log"
rm -rf "$OUT/.features"
finished() {  # finished DIR N: DIR holds a training of N epochs
    [ -f "$1/log.csv" ] && [ "$(tail -n +2 "$1/log.csv" | wc -l)" -ge "$2" ]
}
fly() {  # fly MODEL_DIR: the scenario flown by the model alone over the test routes
    local name
    name=$(basename "$1")
    runs+=("$OUT/$name")
    bench_run "$1" "$SCENARIO" "$OUT/$name"
}
by_bench() {  # true when SELECT names a scenario that every iteration is flown through
    [ -n "$SELECT" ] && [ "$SELECT" != rollouts ]
}
score_rollouts() {  # score_rollouts SEED MODEL_DIR...: every iteration's rollouts and how they ended
    local seed=$1 start dagger=() p
    shift
    for p in "$@"; do dagger+=(--dagger "$p"); done
    mkdir -p "$OUT/select-s$seed"
    echo "== the iterations' rollouts over the train routes" >&2
    start=$SECONDS
    $uavnav rollouts --dataset "$DATA" --seed "$seed" "${dagger[@]}" --dagger-rollouts "$ROLLOUTS" \
        --out "$OUT/select-s$seed/rollouts.json" >"$OUT/select-s$seed/rollouts.md"
    echo "$((SECONDS - start))" >"$OUT/select-s$seed/rollouts_wall_s"
    tail -n 1 "$OUT/select-s$seed/rollouts.md" >&2
}
chosen_by_rollouts() {  # chosen_by_rollouts JSON: "index reached within_25_m flights" of the iteration `uavnav rollouts` chose
    python3 -c '
import json, sys
report = json.load(open(sys.argv[1]))
# uavnav rollouts applies the rule (docs/models.md): most flights that reached the end; of
# equals, the smaller median closest approach, then the earlier.
if "chosen" not in report:
    sys.exit(sys.argv[1] + ": no `chosen` (written by a uavnav older than 8a7dbac; use that commit'"'"'s dagger.sh)")
chosen = report["chosen"]
p = next(p for p in report["pilots"] if p["pilot"] == chosen["pilot"])
print(chosen["index"], "%.1f" % (100 * p["reached"] / p["flights"]), "%.1f" % (100 * p["within_25_m"] / p["flights"]), p["flights"])' "$1"
}
choose() {  # choose SEED: "index a b c" of the iteration SELECT chooses (see chosen_by_rollouts and chosen)
    if [ "$SELECT" = rollouts ]; then
        chosen_by_rollouts "$OUT/select-s$1/rollouts.json"
    else
        chosen "${select_runs[@]}"
    fi
}
fly_select() {  # fly_select MODEL_DIR: SELECT flown by the model alone over the train routes
    local name
    name=$(basename "$1")
    select_runs+=("$OUT/select/$name")
    bench_run "$1" "$SELECT" "$OUT/select/$name" --routes train
}
bench_run() {  # bench_run MODEL_DIR SCENARIO RUN_DIR [BENCH_ARGS...]: unless REUSE=1 finds it done
    local dir=$1 scenario=$2 run=$3 mode=--overwrite
    shift 3
    if [ "$REUSE" = 1 ] && [ -f "$run/results.json" ]; then
        echo "== reusing $run" >&2
        return
    fi
    if [ "$REUSE" = 1 ] && [ -f "$(dirname "$run")/.$(basename "$run").staging/journal.jsonl" ]; then
        # An interrupted run: bench finishes it, and refuses a journal of other weights.
        mode=--resume
    fi
    echo "== flying $(basename "$dir") through $scenario $* ($mode)" >&2
    mkdir -p "$(dirname "$run")"
    $uavnav bench --dataset "$DATA" --model "candle:$dir" --scenario "$scenario" --out "$run" $mode \
        --flights-together "$TOGETHER" "$@" | sed -n '/^benched/p' >&2
}
chosen() {  # chosen RUN_DIR...: "index ideal disturbed routes" of the run with the highest mean SR@25 (the first of equals)
    python3 -c '
import json, os, sys
scores = []
for path in sys.argv[1:]:
    run = json.load(open(os.path.join(path, "results.json")))
    summary = run["summary"]
    scores.append((100 * summary["ideal"]["metrics"]["sr25"], 100 * summary["disturbed"]["metrics"]["sr25"],
                   len(run["routes"])))
best = max(range(len(scores)), key=lambda i: (sum(scores[i][:2]) / 2, -i))
print(best, "%.1f" % scores[best][0], "%.1f" % scores[best][1], scores[best][2])' "$@"
}
trained_from() {  # trained_from TRAIN_ARGS...: the sha256 of the weights of each model --init and --dagger name
    local arg previous=""
    for arg in "$@"; do
        if [ "$previous" = --init ] || [ "$previous" = --dagger ]; then
            echo "$previous $arg $(sha256sum "$arg/model.safetensors" | cut -d' ' -f1)"
        fi
        previous=$arg
    done
}
train_model() {  # train_model DIR EPOCHS TRAIN_ARGS...: DIR trained, unless it is already (from the same models)
    local dir=$1 epochs=$2 start output from resume=()
    shift 2
    from=$(trained_from "$@")
    if [ -f "$dir/trained_from" ] && [ "$(cat "$dir/trained_from")" != "$from" ]; then
        # An iteration before it was trained again: its weights are not the ones this was
        # trained from. (train --resume would refuse to continue it, for the same reason.)
        echo "== $dir: trained from other --init or --dagger weights than these; training it again" >&2
        forget "$dir"
    fi
    finished "$dir" "$epochs" && return
    if [ -f "$dir/resume.safetensors" ]; then
        resume=(--resume)
        echo "== training $dir: continuing from its resume point" >&2
    else
        forget "$dir"
        echo "== training $dir" >&2
    fi
    mkdir -p "$dir"
    echo "$from" >"$dir/trained_from"
    start=$SECONDS
    output=$($uavnav train --dataset "$DATA" --model angle-robust --out "$dir" --epochs "$epochs" "${resume[@]}" "$@")
    echo "$output" | tail -n 1 >&2
    echo "$((SECONDS - start))" >"$dir/training_wall_s"
    # The wall time is then the last session's; the page says where that session began.
    echo "$output" | sed -n 's/^\(resumed exactly at epoch [0-9]*, batch [0-9]* of [0-9]*\).*/\1/p' >"$dir/training_resumed"
}
forget() {  # forget MODEL_DIR: the model and its runs, before it is trained again
    local name
    name=$(basename "$1")
    rm -rf "$1" "$OUT/$name" "$OUT/.$name.staging" "$OUT/select/$name" "$OUT/select/.$name.staging"
}
run_walls() {  # run_walls RUN_DIR...: each bench run's wall time and threads, from its results.json
    python3 -c '
import json, os, sys
parts = []
for path in sys.argv[1:]:
    timing = json.load(open(os.path.join(path, "results.json")))["timing"]
    part = "%s: %.0f s on %d threads" % (os.path.basename(path), timing["wall_s"], timing["threads"])
    if timing.get("resumed_flights"):  # the wall time of a resumed run is its last session only
        part += " (after resuming %d journaled flights)" % timing["resumed_flights"]
    parts.append(part)
print(", ".join(parts))' "$@"
}
chain_wall() {  # chain_wall: the chain's wall time, summed over its trainings and bench runs
    python3 -c '
import json, os, sys
trainings, runs = [], {"select": [], "test": []}
for arg in sys.argv[1:]:
    kind, path = arg.split(":", 1)
    if kind == "training":
        trainings.append(float(open(os.path.join(path, "training_wall_s")).read()))
    elif kind == "rollouts":
        runs["select"].append(float(open(path).read()))
    else:
        runs[kind].append(json.load(open(os.path.join(path, "results.json")))["timing"]["wall_s"])
total = sum(trainings) + sum(runs["select"]) + sum(runs["test"])
print("%.0f s (%.1f min): %d trainings with their rollouts %.0f s, %d runs over the train routes to choose by %.0f s, %d over the test routes %.0f s"
      % (total, total / 60, len(trainings), sum(trainings), len(runs["select"]), sum(runs["select"]),
         len(runs["test"]), sum(runs["test"])))' "$@"
}
seed_page() {  # seed_page SEED: the report of that seed's chain, and its trainings
    local seed=$1 frames walls note i s dir wall parts=()
    frames=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["counts"]["frames"])' "$DATA/manifest.json")
    walls=$(run_walls "${runs[@]}")
    for note in "${training[@]}"; do parts+=("training:${note##*|}"); done
    for dir in "${select_runs[@]}"; do parts+=("select:$dir"); done
    [ "$SELECT" != rollouts ] || parts+=("rollouts:$OUT/select-s$seed/rollouts_wall_s")
    for dir in "${runs[@]}"; do parts+=("test:$dir"); done
    echo "Dataset \`$DATA\` (preset \`$PRESET\`, $frames frames), scenario \`$SCENARIO\`, every model flown alone (no"
    echo "homing, the \`paper\` track's inputs). Iteration 0: \`train --model angle-robust --epochs $EPOCHS0 --t0 $T0\`"
    echo "(MobileNetV2 features frozen). Iteration i: \`train --init <iteration i-1> --dagger <iteration 0> ..."
    echo "--dagger <iteration i-1> --dagger-rollouts $ROLLOUTS --epochs $EPOCHS --t0 $EPOCHS --lr $LR\`, on the dataset plus"
    echo "the views the earlier iterations' models visited, labelled with the oracle's heading. Wall time of each"
    echo "run, as its results.json records it (reused runs included): $walls."
    if [ "$TESTS" = chosen ]; then
        echo "Over the test routes only the iteration chosen on the train routes is flown (\`TESTS=chosen\`)."
    fi
    echo
    echo "Chain wall time (train, fly, choose): $(chain_wall "${parts[@]}")."
    echo "A training resumed in another session counts its last session only; the features of the"
    echo "dataset's frames were cached before the chain (\`out/dagger/$PRESET-$SCENARIO/features.log\`)."
    echo
    cat "$OUT/report-s$seed/table.md"
    echo
    if [ -n "$SELECT" ]; then
        local pick a b c why
        read -r pick a b c <<<"$(choose "$seed")"
        echo "## The iteration chosen on the train routes"
        echo
        if [ "$SELECT" = rollouts ]; then  # a: reached, b: within 25 m, c: flights
            echo "Each iteration's own rollouts: $c flights of it alone over the train routes (\`uavnav rollouts\`,"
            echo "the flights the next iteration trains on; wind up to 5 m a step, altitude and weather drawn per flight; a"
            echo "flight ends within one step, 30 m, of the end, past 300 m from the planned route, or at 250 steps). The"
            echo "test routes play no part. Sets read back had been flown by the trainings:"
            echo
            sed '$d' "$OUT/select-s$seed/rollouts.md"
            why="$a % of its flights reached the end there, $b % came within 25 m"
        else  # a: SR@25 ideal, b: disturbed, c: routes
            echo "Each iteration flown alone through \`$SELECT\` over $c of the train routes"
            echo "(\`bench --routes train\`; the test routes play no part). w/o is its ideal set, w/ its disturbed one:"
            echo
            # Table 1 of that report, without its notes and per-set rows.
            awk '/^\|/ {p = 1; print; next} p {exit}' "$OUT/select-s$seed/table.md"
            why="SR@25 $a % ideal and $b % disturbed there"
        fi
        echo
        echo "Selected by the train routes: iteration $pick ($(basename "${previous[$pick]}"), $why)."
        echo
    fi
    echo "## Training"
    for note in "${training[@]}"; do
        IFS='|' read -r i s dir <<<"$note"
        wall="$(cat "$dir/training_wall_s" 2>/dev/null || echo "?") s"
        if [ -s "$dir/training_resumed" ]; then
            wall="$wall in its last session (it $(cat "$dir/training_resumed"))"
        fi
        frames=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1])).get("rollout_frames", 0))' "$dir/config.json")
        echo
        echo "Iteration $i, seed $s (\`$dir\`): $frames rollout frames, training wall time $wall:"
        echo
        training_log_table "$dir"
    done
}
for seed in $SEEDS; do
    runs=()
    select_runs=()
    training=()
    suffix=""
    [ "$seed" = 0 ] || suffix="-s$seed"
    previous=("out/models/$PRESET-angle-robust-e$EPOCHS0-t$T0$suffix")
    train_model "${previous[0]}" "$EPOCHS0" --t0 "$T0" --seed "$seed"
    training+=("0|$seed|${previous[0]}")
    [ "$TESTS" = chosen ] || fly "${previous[0]}"
    ! by_bench || fly_select "${previous[0]}"
    for i in $(seq 1 "$ITERATIONS"); do
        dir="out/models/$PRESET-dagger-s$seed-i$i"
        dagger=()
        for p in "${previous[@]}"; do dagger+=(--dagger "$p"); done
        train_model "$dir" "$EPOCHS" --t0 "$EPOCHS" --lr "$LR" --seed "$seed" --init "${previous[-1]}" "${dagger[@]}" \
            --dagger-rollouts "$ROLLOUTS"
        training+=("$i|$seed|$dir")
        [ "$TESTS" = chosen ] || fly "$dir"
        ! by_bench || fly_select "$dir"
        previous+=("$dir")
    done
    if [ "$SELECT" = rollouts ]; then
        score_rollouts "$seed" "${previous[@]}"
    fi
    if [ "$TESTS" = chosen ]; then
        read -r pick _ <<<"$(choose "$seed")"
        fly "${previous[$pick]}"
    fi
    $uavnav report "${runs[@]}" --out "$OUT/report-s$seed" --overwrite >/dev/null
    ! by_bench || $uavnav report "${select_runs[@]}" --out "$OUT/select-s$seed" --overwrite >/dev/null
    page=$(set -e; seed_page "$seed")  # built first, so that a failing step publishes nothing
    publish_command="PRESET=$PRESET SCENARIO=$SCENARIO ITERATIONS=$ITERATIONS SEEDS='$seed' EPOCHS0=$EPOCHS0 T0=$T0 EPOCHS=$EPOCHS LR=$LR ROLLOUTS=$ROLLOUTS REUSE=$REUSE SELECT=$SELECT TESTS=$TESTS bash benchmark/dagger.sh"
    echo "$page" | publish "dagger-$PRESET-$SCENARIO-s$seed" "DAgger iterations: \`$PRESET\` dataset, \`$SCENARIO\` scenario"
done
summary
