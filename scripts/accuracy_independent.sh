#!/usr/bin/env bash
# Accuracy of `rims locate` on scans drawn by the independent reference renderer
# (tests/common/refrender.rs, through `cargo run --example refscan`), which shares no model code with
# the locator: the paper-scale cases of the imaging-model issue (51 × 37 × 87 mm, d = 4/8 mm, 0.2 mm
# voxels, 20.5 M voxels), plus rims's own renderer for comparison. Prints a markdown table: F1, 3D
# centre RMSE and worst-axis |bias| in voxels per size, per-particle diameter RMSE (mm), the fitted PSF
# widths, whole-process time and peak memory of `rims locate` (one run each, this machine).
#   scripts/accuracy_independent.sh            # OUT=out/independent
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/independent}
mkdir -p "$OUT"
cargo build --release --quiet --example refscan
cargo build --release --quiet
RIMS=${RIMS:-target/release/rims}
REF=target/release/examples/refscan
echo "| case | F1 small / large | RMSE 3D small / large (voxel) | worst |bias| (voxel) | diameter RMSE (mm) | fitted PSF σ x, y, z (mm) | time (s) | peak (MB) |"
echo "|---|---|---|---|---|---|---|---|"
row() {
  local name=$1 voxel=$2
  local dir="$OUT/$name"
  /usr/bin/time -f "%e %M" -o "$dir/time" $RIMS locate "$dir/stack.tif" --diameters 4,8 --out "$dir/positions.csv" --timings >"$dir/log" 2>&1 || { cat "$dir/log"; return 1; }
  grep -o "PSF σ x, y, z = [0-9., ]*mm" "$dir/log" >"$dir/psf" || true
  $RIMS score "$dir/truth.csv" "$dir/positions.csv" --voxel "$voxel" --json >"$dir/score.json"
  python3 - "$name" "$dir" <<'PY'
import csv, json, math, sys
name, d = sys.argv[1], sys.argv[2]
s = {x["species"]: x for x in json.load(open(d + "/score.json"))["species"]}
def r3(k):
    v = s[k]["rmse_voxels"]; return math.sqrt(sum(x * x for x in v))
bias = max(abs(v) for k in s for v in s[k]["bias_voxels"])
# Per-particle diameters: nearest truth within half a small diameter.
truth = [(float(r["x"]), float(r["y"]), float(r["z"]), float(r["diameter"])) for r in csv.DictReader(open(d + "/truth.csv"))]
found = [(float(r["x"]), float(r["y"]), float(r["z"]), float(r["diameter"])) for r in csv.DictReader(open(d + "/positions.csv"))]
cell = {}
for t in truth:
    cell.setdefault(tuple(int(c // 4) for c in t[:3]), []).append(t)
err = []
for f in found:
    key = tuple(int(c // 4) for c in f[:3]); best = None
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                for t in cell.get((key[0] + dx, key[1] + dy, key[2] + dz), []):
                    dd = sum((a - b) ** 2 for a, b in zip(f[:3], t[:3]))
                    if dd < 4.0 and (best is None or dd < best[0]):
                        best = (dd, t)
    if best:
        err.append((f[3] - best[1][3]) ** 2)
drmse = math.sqrt(sum(err) / len(err)) if err else float("nan")
t, m = open(d + "/time").read().split()
psf = open(d + "/psf").read().strip().replace("PSF σ x, y, z = ", "").replace(" mm", "")
print("| %s | %.4f / %.4f | %.4f / %.4f | %.4f | %.4f | %s | %.1f | %d |" % (name, s["small"]["f1"], s["large"]["f1"], r3("small"), r3("large"), bias, drmse, psf, float(t), int(m) // 1024))
PY
}
ref() {
  local name=$1 voxel=$2
  shift 2
  [ -f "$OUT/$name/stack.tif" ] || $REF "$OUT/$name" voxel="$voxel" "$@" 2>/dev/null
  row "$name" "$voxel"
}
ref "sheet 0.6 mm (default)" 0.2,0.2,0.2
ref "sheet off" 0.2,0.2,0.2 psf=0.14,0.14,0.14
ref "sheet off, no blur, no noise" 0.2,0.2,0.2 psf=0,0,0 noise=0
ref "3 % diameter spread" 0.2,0.2,0.2 spread=0.03
ref "dy = 2 dx, 1 mm sheet, noise 12 %" 0.2,0.4,0.2 psf=0.14,1.0,0.14 noise=0.12
# The same settings drawn again: the fragile case (chains touching along the thick sheet) by seed.
ref "dy = 2 dx, 1 mm sheet, noise 12 %, seed 2" 0.2,0.4,0.2 psf=0.14,1.0,0.14 noise=0.12 seed=2
ref "dy = 2 dx, 1 mm sheet, noise 12 %, seed 3" 0.2,0.4,0.2 psf=0.14,1.0,0.14 noise=0.12 seed=3
ref "exact partial volume, blur 0.8 voxel, noise 5 %" 0.2,0.2,0.2 edge=pv:4 psf=0.16,0.16,0.16 noise=0.05 falloff=0 streaks=0
own="$OUT/own renderer (rims render, default effects)"
[ -f "$own/stack.tif" ] || $RIMS render "$own" --box 51,37,87 --voxel 0.2,0.2,0.2 --diameters 4,8 --phi 0.5 --seed 1 --quiet
row "own renderer (rims render, default effects)" 0.2,0.2,0.2
