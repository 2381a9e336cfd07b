#!/usr/bin/env bash
# Remake the small synthetic scenes in testdata/ (each: stack.tif, truth.csv, scene.toml).
# Box 16 × 16 × 20 mm, spheres d = 2 and 4 mm, Φ = 0.5, 0.2 mm voxels (80 × 80 × 100), fixed seeds,
# so the output is the same on every machine. About 3 MB in all.
set -euo pipefail
cd "$(dirname "$0")/.."
render() { cargo run --quiet --release -- render "$@"; }
common=(--box 16,16,20 --diameters 2,4 --phi 0.5)
# Layered, realistic default effects (8-bit).
render testdata/layered_default "${common[@]}" --voxel 0.2,0.2,0.2 --seed 1
# The same packing, no effects at all (16-bit ideal partial-volume image).
render testdata/layered_clean "${common[@]}" --voxel 0.2,0.2,0.2 --seed 1 --clean
# Anisotropic: sheet step dy = 2 dx, default effects.
render testdata/anisotropic_dy2dx "${common[@]}" --voxel 0.2,0.4,0.2 --seed 2
# Mixed species, default effects.
render testdata/mixed_default "${common[@]}" --voxel 0.2,0.2,0.2 --seed 3 --mixed
du -sh testdata/*
