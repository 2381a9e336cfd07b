#!/usr/bin/env bash
# A scan bigger than the memory budget, located in parts (`rims locate` switches to parts when a
# stack exceeds --memory-gb): peak memory and time against the raw read of the same stack, scored
# against the truth. Default: a 2.0 G-voxel 8-bit scan (box 100 × 250 × 80 mm at 0.1 mm voxels,
# d = 2 / 4 mm, i.e. 20 voxels per small diameter as the paper's 4 mm at 0.2 mm; mixed, Φ = 0.5;
# rims render's default effects) located within a 4 GiB budget. Rendering it takes ~16 GB and
# ~15 min on two cores; locating it ~30 min.
#
#   scripts/bench_parts.sh                       # OUT=out/bench_parts BUDGET=4
#   BOX=100,40,80 BUDGET=0.4 scripts/bench_parts.sh   # a 320 M-voxel scan, same budget per voxel
#
# Whole-process figures from /usr/bin/time (one run each). The comparison with the whole scan
# located at once needs a size where both fit: SMALL=1 also locates the scan whole (needs
# 10 B/voxel) and scores both against the truth and against each other.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/bench_parts}
BOX=${BOX:-100,250,80}
VOXEL=${VOXEL:-0.1,0.1,0.1}
DIAM=${DIAM:-2,4}
BUDGET=${BUDGET:-4}
SMALL=${SMALL:-0}
mkdir -p "$OUT"
cargo build --release --quiet
RIMS=${RIMS:-target/release/rims}
timed() { # label, command...: runs it under /usr/bin/time, prints wall s and peak MB
  local label=$1
  shift
  /usr/bin/time -f "%e %M" -o "$OUT/$label.time" "$@" > "$OUT/$label.log" 2>&1
  read -r wall kb < "$OUT/$label.time"
  echo "$label: $wall s wall, peak $((kb / 1024)) MB"
}
if [ ! -f "$OUT/scene/stack.tif" ]; then
  timed render "$RIMS" render "$OUT/scene" --box "$BOX" --voxel "$VOXEL" --diameters "$DIAM" --phi 0.5 \
    --mixed --bits 8 --seed 1 --quiet
fi
STACK="$OUT/scene/stack.tif"
ls -l "$STACK"
timed read "$RIMS" inspect "$STACK" --memory-gb 64
timed parts "$RIMS" locate "$STACK" --diameters "$DIAM" --memory-gb "$BUDGET" --timings \
  --out "$OUT/parts.csv"
grep -E "located in|timings" "$OUT/parts.log" || true
"$RIMS" score "$OUT/scene/truth.csv" "$OUT/parts.csv" --voxel "$VOXEL" | tee "$OUT/parts.score"
if [ "$SMALL" = 1 ]; then
  timed whole "$RIMS" locate "$STACK" --diameters "$DIAM" --memory-gb 64 --timings --out "$OUT/whole.csv"
  "$RIMS" score "$OUT/scene/truth.csv" "$OUT/whole.csv" --voxel "$VOXEL" | tee "$OUT/whole.score"
  # The two tables against each other: the whole scan's positions as the truth.
  "$RIMS" score "$OUT/whole.csv" "$OUT/parts.csv" --voxel "$VOXEL" | tee "$OUT/parts_vs_whole.score"
fi
