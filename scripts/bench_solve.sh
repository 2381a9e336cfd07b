#!/usr/bin/env bash
# Benchmark: a 200-cell solve over 500 cycles (the paper's Fig. 5 parameters, h = 87 mm, θ_max = 30°).
# Prints the solver's own wall time (the CLI's "in … ms", excluding CSV writing) for three runs of
# each case. Run by hand (not in CI, not in a loop): scripts/bench_solve.sh
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
bin=target/release/rims
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
run() {
    local name=$1; shift
    for i in 1 2 3; do
        "$bin" solve "$@" --phi 0.5 --height 87 --cycles 500 --cells 200 --out "$out/p.csv" 2>&1 |
            sed -n 's/.*cycles in \([0-9.]*\) ms.*/\1/p' |
            xargs printf "%-34s run %d: %8s ms\n" "$name" "$i"
    done
}
run "quadratic, order 1"  --flux quadratic --sr 0.016 --dr 0.000766 --order 1
run "quadratic, order 2 (MUSCL)" --flux quadratic --sr 0.016 --dr 0.000766 --order 2
run "cubic κ=0.89, order 1" --flux cubic --kappa 0.89 --sr 0.030 --dr 0.001014 --order 1
run "cubic κ=0.89, order 2 (MUSCL)" --flux cubic --kappa 0.89 --sr 0.030 --dr 0.001014 --order 2
