#!/usr/bin/env python3
"""Peer sphere locators for the benchmarks, writing rims' positions CSV so `rims score` scores all alike.

  trackpy  : trackpy.locate (Crocker-Grier centroid with sub-pixel refinement), once per size,
             small features inside large ones dropped.
  dtpeak   : the threshold + Euclidean distance transform + peak recipe (integer positions; the size
             from the distance-transform value at the peak).

Usage: peers.py METHOD STACK.tif --voxel DX,DY,DZ --diameters DS,DL --out positions.csv [--bin B]

--bin B averages B × B × B blocks first (the way trackpy users make a scan this size affordable);
rows are dropped at the top of each slice so z is still measured from the bottom.
"""
import argparse
import sys

import numpy as np
import tifffile


def load(path):
    return tifffile.imread(path).astype(np.float32)  # pages = slices along y: (y, z-row, x)


def binned(img, b):
    ny, nz, nx = (n // b * b for n in img.shape)
    img = img[:ny, img.shape[1] - nz :, :nx]
    return img.reshape(ny // b, b, nz // b, b, nx // b, b).mean(axis=(1, 3, 5), dtype=np.float32)


def to_mm(idx, shape, voxel):
    """(slice j, row k, column i) fractional indices -> x, y, z mm (CONVENTIONS.md)."""
    dx, dy, dz = voxel
    j, k, i = idx[:, 0], idx[:, 1], idx[:, 2]
    return np.stack([(i + 0.5) * dx, (j + 0.5) * dy, (shape[1] - k - 0.5) * dz], axis=1)


def otsu(values):
    hist, edges = np.histogram(values, bins=256)
    centres = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    s0 = np.cumsum(hist * centres)
    m0 = s0 / np.maximum(w0, 1)
    m1 = (s0[-1] - s0) / np.maximum(w1, 1)
    return centres[np.argmax(w0 * w1 * (m0 - m1) ** 2)]


def odd(n):
    n = int(round(n))
    return n if n % 2 == 1 else n + 1


def trackpy_locate(img, voxel, diameters):
    import trackpy as tp

    tp.quiet()
    dx, dy, dz = voxel
    inv = img.max() - img  # trackpy wants bright features
    found = []
    for species, d in (("large", diameters[1]), ("small", diameters[0])):
        diam = (odd(d / dy), odd(d / dz), odd(d / dx))
        sep = tuple(max(1, int(0.8 * x)) for x in diam)
        f = tp.locate(inv, diam, separation=sep, preprocess=True)
        # Ghosts in the gaps between spheres are faint: keep features above half the median mass.
        if len(f):
            f = f[f["mass"] > 0.5 * np.median(f["mass"])]
        idx = np.stack([f["z"].to_numpy(), f["y"].to_numpy(), f["x"].to_numpy()], axis=1)
        found.append((species, d, idx))
    return resolve(found, img.shape, voxel, diameters)


def dtpeak_locate(img, voxel, diameters):
    from scipy import ndimage as ndi

    dx, dy, dz = voxel
    t = otsu(img[::3, ::3, ::3].ravel())
    mask = img < t  # dark particles
    dist = ndi.distance_transform_edt(mask, sampling=(dy, dz, dx))
    rs, rl = 0.5 * diameters[0], 0.5 * diameters[1]
    size = (odd(rs / dy), odd(rs / dz), odd(rs / dx))
    peaks = (dist == ndi.maximum_filter(dist, size=size)) & (dist > 0.6 * rs)
    idx = np.argwhere(peaks).astype(float)
    val = dist[peaks]
    large = val > 0.5 * (rs + rl)
    found = [("large", diameters[1], idx[large]), ("small", diameters[0], idx[~large])]
    return resolve(found, img.shape, voxel, diameters)


def resolve(found, shape, voxel, diameters):
    """Merge per-size detections: drop a small one near a kept large one, and one of any pair of
    same-size detections closer than half a diameter (flat peaks give several)."""
    from scipy.spatial import cKDTree

    rows = []
    kept_large = np.empty((0, 3))
    for species, d, idx in found:
        xyz = to_mm(idx, shape, voxel) if len(idx) else np.empty((0, 3))
        if species == "small" and len(kept_large) and len(xyz):
            dist, _ = cKDTree(kept_large).query(xyz)
            xyz = xyz[dist > 0.7 * 0.5 * (diameters[0] + diameters[1])]
        if len(xyz):
            drop = set()
            for a, b in sorted(cKDTree(xyz).query_pairs(0.5 * d)):
                if a not in drop:
                    drop.add(b)
            xyz = xyz[[n for n in range(len(xyz)) if n not in drop]]
        if species == "large":
            kept_large = xyz
        rows += [(p, d, species) for p in xyz]
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("method", choices=["trackpy", "dtpeak"])
    ap.add_argument("stack")
    ap.add_argument("--voxel", required=True)
    ap.add_argument("--diameters", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--bin", type=int, default=1)
    a = ap.parse_args()
    voxel = tuple(float(v) * a.bin for v in a.voxel.split(","))
    diameters = tuple(float(v) for v in a.diameters.split(","))
    img = load(a.stack)
    if a.bin > 1:
        img = binned(img, a.bin)
    rows = (trackpy_locate if a.method == "trackpy" else dtpeak_locate)(img, voxel, diameters)
    with open(a.out, "w") as f:
        f.write("frame,x,y,z,diameter,species\n")
        for p, d, s in rows:
            f.write(f"0,{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{d},{s}\n")
    print(f"{a.method}: {len(rows)} spheres", file=sys.stderr)


if __name__ == "__main__":
    main()
