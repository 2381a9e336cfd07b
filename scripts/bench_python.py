#!/usr/bin/env python3
"""Overhead of the Python package over the Rust library on the paper-scale locate (issue 14's
target: ≤ 5 %). One scan from the independent reference renderer (51 × 37 × 87 mm at 0.2 mm, 20.5 M
voxels), then, alternating in one run so the shared machine's noise hits all alike, N times each:

  cli      `rims locate stack.tif` (the whole process: read, locate, write)
  py-path  `rims.locate("stack.tif")` (the package reads the file in Rust)
  py-array `rims.locate(array, voxel)` on a uint8 array already in memory (read excluded: shown
           against the CLI minus its own read, measured by `rims.read_stack`)

and checks that the positions are byte-identical to the CLI's. Usage (after `pip install ./python`):

  python3 scripts/bench_python.py [--runs 3] [--out out/bench_python]
"""

import argparse
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

import rims

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_python"))
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    stack = out / "stack.tif"
    cli = ROOT / "target" / "release" / "rims"
    subprocess.run(["cargo", "build", "--release", "--quiet"], cwd=ROOT, check=True)
    if not stack.exists():
        subprocess.run(["cargo", "run", "--release", "--quiet", "--example", "refscan", "--", str(out)], cwd=ROOT, check=True)
    times = {"cli": [], "py-path": [], "read": [], "py-array": []}
    for _ in range(a.runs):
        t = time.perf_counter()
        subprocess.run([str(cli), "locate", str(stack), "--diameters", "4,8", "--out", str(out / "cli.csv"), "--quiet"], check=True)
        times["cli"].append(time.perf_counter() - t)
        t = time.perf_counter()
        df = rims.locate(stack, diameters=(4, 8))
        times["py-path"].append(time.perf_counter() - t)
        rims.write_positions(df, out / "py.csv")
        t = time.perf_counter()
        arr, voxel = rims.read_stack(stack)
        times["read"].append(time.perf_counter() - t)
        arr = arr.astype(np.uint8)
        t = time.perf_counter()
        df = rims.locate(arr, voxel=voxel, diameters=(4, 8))
        times["py-array"].append(time.perf_counter() - t)
        rims.write_positions(df, out / "py_array.csv")
    same = (out / "py.csv").read_bytes() == (out / "cli.csv").read_bytes() == (out / "py_array.csv").read_bytes()
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{len(df)} spheres; positions byte-identical to the CLI's: {same}")
    print("| call | median of %d (s) | ratio |" % a.runs)
    print("|---|---|---|")
    print(f"| `rims locate` (CLI, whole process) | {med['cli']:.2f} | 1.000 |")
    print(f"| `rims.locate(path)` | {med['py-path']:.2f} | {med['py-path'] / med['cli']:.3f} |")
    base = med["cli"] - med["read"]
    print(f"| `rims.locate(array)` vs CLI minus its read ({med['read']:.2f} s) | {med['py-array']:.2f} | {med['py-array'] / base:.3f} |")


if __name__ == "__main__":
    main()
