#!/usr/bin/env bash
# Remake the statistics figures in docs/ (docs/stats_*.png) from a synthetic series with the
# paper's asymmetric kinematics: cubic flux κ = 0.89, S_r = 0.030, S_r/D_r = 29.6, A = 87 mm·tan 30°,
# 1,200 spheres (d = 4 and 8 mm) between a reflecting floor and lid, 60 cycles, seed 7.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cargo run --release --quiet --example segregating_tracks -- "$tmp/tracks.csv" 60 7 walls
cargo run --release --quiet --bin rims -- stats "$tmp/tracks.csv" --box 51,37,96 --out "$tmp/stats" \
    --amplitude 50.23 --theory cubic:0.03:0.89 --theory quadratic:0.016
mkdir -p docs
for f in phi_map com dz_given_phi_small dz_given_phi_large mean_dz_phi rmsd; do
    cp "$tmp/stats/$f.png" "docs/stats_$f.png"
done
echo "wrote docs/stats_*.png"
