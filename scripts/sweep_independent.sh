#!/usr/bin/env bash
# Stability sweeps of `rims locate` on the independent reference renderer (examples/refscan.rs, which
# shares no model code with the locator), on a small scene (24 × 20 × 24 mm, d = 2/4 mm, 0.2 mm voxels,
# noise 4 % of the contrast, optics blur 0.1 mm) so the whole sweep takes about two minutes: sheet
# thickness, voxel anisotropy with a thick sheet, polydispersity and edge family, one variable at a
# time. Prints a markdown table (F1, 3D centre RMSE in voxels, worst |bias|, per-particle diameter
# RMSE, fitted PSF) and writes docs/sweeps/independent.csv.
#   scripts/sweep_independent.sh            # OUT=out/sweep-independent
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/sweep-independent}
mkdir -p "$OUT" docs/sweeps
cargo build --release --quiet --example refscan
cargo build --release --quiet
RIMS=${RIMS:-target/release/rims}
REF=target/release/examples/refscan
CSV=docs/sweeps/independent.csv
echo "sweep,value,f1_small,f1_large,rmse3d_small_vox,rmse3d_large_vox,worst_bias_vox,diameter_rmse_mm,psf_x,psf_y,psf_z,seconds" >"$CSV"
echo "| sweep | value | F1 small / large | RMSE 3D small / large (voxel) | worst \\|bias\\| (voxel) | diameter RMSE (mm) | fitted PSF σ x, y, z (mm) | time (s) |"
echo "|---|---|---|---|---|---|---|---|"
case_() {
  local sweep=$1 value=$2 voxel=$3
  shift 3
  local dir="$OUT/$sweep-$value"
  $REF "$dir" scene=small voxel="$voxel" noise=0.04 "$@" 2>/dev/null
  local t0 t1
  t0=$(date +%s.%N)
  $RIMS locate "$dir/stack.tif" --diameters 2,4 --out "$dir/positions.csv" >"$dir/log" 2>&1 || { echo "| $sweep | $value | refused: $(tail -1 "$dir/log") |"; return 0; }
  t1=$(date +%s.%N)
  $RIMS score "$dir/truth.csv" "$dir/positions.csv" --voxel "$voxel" --json >"$dir/score.json"
  python3 - "$sweep" "$value" "$dir" "$(python3 -c "print($t1 - $t0)")" "$CSV" <<'PY'
import csv, json, math, re, sys
sweep, value, d, secs, out = sys.argv[1:6]
s = {x["species"]: x for x in json.load(open(d + "/score.json"))["species"]}
r3 = lambda k: math.sqrt(sum(v * v for v in s[k]["rmse_voxels"]))
bias = max(abs(v) for k in s for v in s[k]["bias_voxels"])
truth = [[float(r[c]) for c in ("x", "y", "z", "diameter")] for r in csv.DictReader(open(d + "/truth.csv"))]
found = [[float(r[c]) for c in ("x", "y", "z", "diameter")] for r in csv.DictReader(open(d + "/positions.csv"))]
err = []
for f in found:
    best = min(truth, key=lambda t: sum((a - b) ** 2 for a, b in zip(f[:3], t[:3])))
    if sum((a - b) ** 2 for a, b in zip(f[:3], best[:3])) < 1.0:
        err.append((f[3] - best[3]) ** 2)
dr = math.sqrt(sum(err) / len(err)) if err else float("nan")
m = re.search(r"PSF σ x, y, z = ([0-9.]+), ([0-9.]+), ([0-9.]+) mm", open(d + "/log").read())
psf = [float(v) for v in m.groups()] if m else [float("nan")] * 3
row = [sweep, value, s["small"]["f1"], s["large"]["f1"], r3("small"), r3("large"), bias, dr] + psf + [float(secs)]
csv.writer(open(out, "a")).writerow(row)
print("| %s | %s | %.4f / %.4f | %.4f / %.4f | %.4f | %.4f | %.3f, %.3f, %.3f | %.1f |" % tuple(row))
PY
}
for s in 0 0.2 0.4 0.6 0.8; do case_ sheet "$s" 0.2,0.2,0.2 psf=0.1,$s,0.1; done
for a in 1.5 2 3; do
  dy=$(python3 -c "print(round(0.2 * $a, 4))")
  case_ anisotropy "dy=${a}dx" 0.2,$dy,0.2 psf=0.1,0.5,0.1
done
for p in 0 0.02 0.04 0.06; do case_ polydispersity "$p" 0.2,0.2,0.2 psf=0.1,0.3,0.1 spread=$p; done
case_ edge "partial volume" 0.2,0.2,0.2 psf=0.1,0.3,0.1 edge=pv:4
case_ edge "linear ramp 1 voxel" 0.2,0.2,0.2 psf=0.1,0.3,0.1 edge=ramp:0.2
case_ edge "linear ramp 2 voxels" 0.2,0.2,0.2 psf=0.1,0.3,0.1 edge=ramp:0.4
