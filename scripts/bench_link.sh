#!/usr/bin/env bash
# Linking stability sweep (CSV table) and the 1,000-cycle benchmark. Run from the repository root.
#   scripts/bench_link.sh [SWEEP.csv]      (default target/link_sweep.csv)
# Both are ignored tests in tests/link.rs, so they share the test fixtures and run optimised.
set -euo pipefail
out="${1:-target/link_sweep.csv}"
RIMS_LINK_SWEEP="$out" cargo test --release --test link sweep -- --ignored --nocapture
cargo test --release --test link bench_1000_cycles -- --ignored --nocapture
echo "sweep table: $out"
