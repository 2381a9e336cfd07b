#!/usr/bin/env bash
# Paper-like synthetic experiment end to end: render → locate → link → score. Run from the repository root.
#   scripts/bench_series.sh [OUT] [CYCLES]      (default target/bench_series, 12 cycles)
# 1,500 spheres (d = 4 and 8 mm, Φ = 0.5, layered) in 51 × 37 × 87 mm at 0.2 mm voxels, realistic
# imaging effects; θ_max = ±10° kinematics: quadratic flux, S_r = 0.008, RMS step 0.2 mm (0.05 d_s).
# RMS_STEP sets the RMS step in mm (default 0.2). Extra flags: RENDER_FLAGS for `rims render` (e.g.
# "--tail-fraction 0.05", "--mixed" or "--drive local"),
# LINK_FLAGS for `rims link` (e.g. "--search-radius 4").
set -euo pipefail
out="${1:-target/bench_series}"
cycles="${2:-12}"
cargo build --release --quiet
rims=target/release/rims
rm -rf "$out"
t0=$(date +%s)
# shellcheck disable=SC2086
"$rims" render "$out" --box 51,37,87 --voxel 0.2,0.2,0.2 --diameters 4,8 --phi 0.5 --fraction 0.545 --seed 1 \
  --cycles "$cycles" --flux quadratic --sr 0.008 --theta-max 10 --rms-step "${RMS_STEP:-0.2}" ${RENDER_FLAGS:-}
t1=$(date +%s)
"$rims" locate "$out"/cycle_*.tif --diameters 4,8 --out "$out/positions.csv"
t2=$(date +%s)
# shellcheck disable=SC2086
"$rims" link "$out/positions.csv" --out "$out/tracks.csv" ${LINK_FLAGS:-}
t3=$(date +%s)
"$rims" score "$out/truth.csv" "$out/positions.csv" --voxel 0.2,0.2,0.2
RIMS_SERIES_DIR="$out" cargo test --release --quiet --test series paper_series_from_disk -- --ignored --nocapture \
  2>/dev/null | grep -v '^$\|^running\|^test \|^test result'
echo "wall time: render $((t1 - t0)) s, locate $((t2 - t1)) s, link $((t3 - t2)) s ($cycles cycles)"
