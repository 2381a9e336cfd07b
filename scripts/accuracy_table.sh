#!/usr/bin/env bash
# Accuracy of `rims locate` against ground truth over the scenes the locate issue names: the paper-scale
# box at Φ = 0.1 … 0.9, layered and mixed, isotropic and dy = 2·dx voxels, default renderer effects.
# Prints a markdown table (F1 and worst-axis RMSE / |bias| in voxels per size, wall time of locate).
#   scripts/accuracy_table.sh            # OUT=out/accuracy
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/accuracy}
mkdir -p "$OUT"
cargo build --release --quiet
RIMS=target/release/rims
echo "| scene | F1 small | F1 large | RMSE small / large (voxel, worst axis) | |bias| small / large (voxel, worst axis) | interior ghosts | locate time (s) |"
echo "|---|---|---|---|---|---|---|"
row() {
  local name=$1 voxel=$2
  shift 2
  local dir="$OUT/$name"
  $RIMS render "$dir" --box 51,37,87 --voxel "$voxel" --diameters 4,8 --seed 2 --quiet "$@"
  local t0 t1
  t0=$(date +%s.%N)
  $RIMS locate "$dir/stack.tif" --diameters 4,8 --out "$dir/positions.csv" --quiet
  t1=$(date +%s.%N)
  $RIMS score "$dir/truth.csv" "$dir/positions.csv" --voxel "$voxel" --json | python3 -c '
import json, sys
s = {x["species"]: x for x in json.load(sys.stdin)["species"]}
f = lambda k, key: "%.5f" % s[k][key] if k in s else "-"
w = lambda k, key: "%.4f" % max(abs(v) for v in s[k][key]) if k in s else "-"
g = sum(x["interior_ghosts"] for x in s.values())
print("| %s | %s | %s | %s / %s | %s / %s | %d | %.2f |" % (sys.argv[1], f("small", "f1"), f("large", "f1"),
      w("small", "rmse_voxels"), w("large", "rmse_voxels"), w("small", "bias_voxels"), w("large", "bias_voxels"), g, float(sys.argv[2])))
' "$name" "$(echo "$t1 - $t0" | bc -l)"
}
for phi in 0.1 0.3 0.5 0.7 0.9; do
  row "phi$phi-layered" 0.2,0.2,0.2 --phi "$phi"
  row "phi$phi-mixed" 0.2,0.2,0.2 --phi "$phi" --mixed
done
row "phi0.5-layered-dy2dx" 0.2,0.4,0.2 --phi 0.5
row "phi0.5-mixed-dy2dx" 0.2,0.4,0.2 --phi 0.5 --mixed
row "one-small-among-large" 0.2,0.2,0.2 --n-small 1
row "one-large-among-small" 0.2,0.2,0.2 --n-large 1
