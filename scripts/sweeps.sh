#!/usr/bin/env bash
# Every speed/accuracy and stability figure in one command (README "## Speed and accuracy"):
# the solver sweeps (tests/sweeps.rs) and the linking sweep (tests/link.rs `sweep`), both ignored
# tests; the speed/accuracy chart (scripts/speed_accuracy.py) and the locator stability sweeps
# (scripts/stability_sweeps.py), which render scenes with `rims render` and run rims and the peers
# (scripts/peers.py) on each. Charts go to docs/, the result tables to docs/sweeps/.
#
#   scripts/sweeps.sh            # full run (about 20 min on two cores)
#   scripts/sweeps.sh --quick    # three values per sweep, one run each; into out/sweeps-quick/
set -euo pipefail
cd "$(dirname "$0")/.."
QUICK=""
if [ "${1:-}" = --quick ]; then
  QUICK=--quick
  OUT=${OUT:-out/sweeps-quick}
  DOCS=${DOCS:-out/sweeps-quick/docs}
fi
OUT=${OUT:-out/sweeps}
DOCS=${DOCS:-docs}
TABLES=${TABLES:-$DOCS/sweeps}
mkdir -p "$OUT" "$DOCS" "$TABLES"
start=$(date +%s)
cargo build --release --quiet

VENV=scripts/.venv
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
"$VENV/bin/python" -c "import trackpy, tifffile, scipy, matplotlib" 2>/dev/null ||
  "$VENV/bin/pip" install --quiet trackpy tifffile scipy numpy pandas matplotlib
PY=$VENV/bin/python

echo "== solver sweeps (Péclet number, time step)" >&2
RIMS_SOLVER_PE_SWEEP="$TABLES/solver_pe_sweep.csv" RIMS_SOLVER_DT_SWEEP="$TABLES/solver_dt_sweep.csv" \
  cargo test --release --quiet --test sweeps -- --ignored >/dev/null
echo "== linking sweep (step size / spacing)" >&2
RIMS_LINK_SWEEP="$TABLES/link_sweep.csv" cargo test --release --quiet --test link -- --ignored --exact sweep >/dev/null
"$PY" scripts/plot_link_solver.py "$TABLES/link_sweep.csv" "$TABLES/solver_pe_sweep.csv" \
  "$TABLES/solver_dt_sweep.csv" "$DOCS"
echo "== speed against accuracy" >&2
"$PY" scripts/speed_accuracy.py $QUICK --out "$OUT" --docs "$DOCS"
echo "== locator stability sweeps" >&2
"$PY" scripts/stability_sweeps.py $QUICK --out "$OUT" --docs "$DOCS"
cp "$OUT/speed_accuracy.csv" "$OUT/speed_accuracy.meta.json" "$OUT/stability.csv" "$TABLES/"
echo "all sweeps done in $(($(date +%s) - start)) s; charts in $DOCS, tables in $TABLES" >&2
