#!/usr/bin/env bash
# Mutation fuzzing of the TIFF and CSV readers for a fixed time budget (tests/fuzz.rs): every
# mutated header or table must read or be refused with an error naming the file, never panic or
# abort. Each round runs fresh seeds; a panicking input is kept under $TMPDIR as *.panicked.
#
#   scripts/fuzz.sh [SECONDS]        (default 300)
set -euo pipefail
cd "$(dirname "$0")/.."
budget=${1:-300}
cargo build --release --tests --locked --quiet
start=$(date +%s)
round=1
while (( $(date +%s) - start < budget )); do
    if ! log=$(RIMS_FUZZ_SEED=$round RIMS_FUZZ_ITERATIONS=20000 \
        cargo test --release --locked --quiet --test fuzz -- mutated --nocapture 2>&1); then
        echo "$log" | grep -E "panicked|kept as" >&2 || echo "$log" >&2
        echo "fuzz round $round failed" >&2
        exit 1
    fi
    echo "round $round: $(echo "$log" | grep -E "still read" | head -1)"
    round=$((round + 1))
done
echo "fuzz: $((round - 1)) rounds of 20000 mutations per input in $(( $(date +%s) - start )) s, no panic"
