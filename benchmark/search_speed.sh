#!/usr/bin/env bash
# The retrieval model's gallery search on this machine, one thread: the row-by-row scan
# against the eight-lane one over a gallery the size of `default`'s train split, in one run
# (benchmark/search_speed.rs, which also checks that both give the same answers). Publishes
# docs/results/search-speed.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
publish_command="bash benchmark/search_speed.sh"
cargo build --release --quiet --example search_speed
output=$(./target/release/examples/search_speed)
echo "$output"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo '```'
    echo "$output"
    echo '```'
})
publish search-speed "The retrieval model's gallery search, row by row and eight rows at a time" <<<"$page"
