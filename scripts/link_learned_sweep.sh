#!/usr/bin/env bash
# Issue 12's sweep: rims learned / fixed / tuned vs trackpy vs the optimal assignment, against the
# step size (tests/link.rs `learned_sweep`, then scripts/link_learned_sweep.py), then end to end
# (tests/series.rs `learned_linking_end_to_end`). About 2 min here.
#   scripts/link_learned_sweep.sh [OUT_DIR]     (default target/link_learned)
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-target/link_learned}"
mkdir -p "$out/series" docs
PY="${PYTHON:-python3}"
cargo build --release --locked --quiet
RIMS_LINK_SWEEP="$out/sweep.csv" RIMS_LINK_SERIES_DIR="$out/series" \
    cargo test --release --locked --quiet --test link -- --ignored --exact learned_sweep --nocapture
"$PY" scripts/link_learned_sweep.py "$out/sweep.csv" "$out/series" target/release/rims docs/link_learned.png \
    "$out/trackpy.csv"
column -s, -t < "$out/sweep.csv"
column -s, -t < "$out/trackpy.csv"
# The same comparison end to end (rendered and located series), printed as CSV.
cargo test --release --locked --quiet --test series -- --ignored --exact learned_linking_end_to_end --nocapture 2>&1 \
    | grep -E '^(seed|[0-9])'
