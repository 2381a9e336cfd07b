#!/usr/bin/env python3
"""Speed against accuracy: rims locate with each speed lever, and the peers (trackpy, dtpeak), on one
rendered scene; time per scan (whole-process median of RUNS runs) against centre RMSE and against F1,
one point per configuration, the Pareto front marked. Writes OUT/speed_accuracy.csv and
docs/speed_accuracy.png.

  scripts/.venv/bin/python scripts/speed_accuracy.py [--runs 3] [--out out/sweeps] [--quick]
"""
import argparse
import csv
import json
import os
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402

import sweeplib as sl  # noqa: E402

SCENE = ["--box", "25,25,30", "--voxel", "0.2,0.2,0.2", "--diameters", "2,4", "--phi", "0.5", "--seed", "3"]
VOXEL = (0.2, 0.2, 0.2)
DIAM = (2.0, 4.0)

CONFIGS = [
    ("rims default", []),
    ("coarsen 1", ["--coarsen", "1"]),
    ("coarsen 2", ["--coarsen", "2"]),
    ("coarsen 3", ["--coarsen", "3"]),
    ("coarsen 4", ["--coarsen", "4"]),
    ("iterations 2", ["--iterations", "2"]),
    ("iterations 4", ["--iterations", "4"]),
    ("no model fit", ["--no-model-fit"]),
    ("flatten+destreak off", ["--flatten", "off", "--destreak", "off"]),
    ("residual rounds 0", ["--residual-rounds", "0"]),
    (
        "fastest: c4 i2 fixed, pre off, r0",
        ["--coarsen", "4", "--iterations", "2", "--no-model-fit", "--flatten", "off", "--destreak", "off",
         "--residual-rounds", "0"],
    ),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(sl.ROOT, "out", "sweeps"))
    ap.add_argument("--docs", default=os.path.join(sl.ROOT, "docs"))
    ap.add_argument("--quick", action="store_true", help="one run each, fewer rims configurations")
    ap.add_argument("--replot", action="store_true", help="redraw the chart from OUT's table only")
    a = ap.parse_args()
    if a.replot:
        plot(*load(a.out), a.docs)
        return
    runs = 1 if a.quick else a.runs
    configs = CONFIGS[:1] + CONFIGS[4:5] + CONFIGS[-1:] if a.quick else CONFIGS
    os.makedirs(a.out, exist_ok=True)
    stack, truth = sl.render(os.path.join(a.out, "speed_scene"), SCENE)
    nvox = sl.voxels(stack)
    load_before = sl.machine()
    rows = []
    jobs = [("rims", name, extra) for name, extra in configs] + [("trackpy", "trackpy", []), ("dtpeak", "dtpeak", [])]
    for method, name, extra in jobs:
        if method == "trackpy" and nvox > sl.TRACKPY_MAX_VOXELS:
            continue
        pos = os.path.join(a.out, "speed_" + re.sub(r"[^a-z0-9]+", "_", name) + ".csv")
        sl.log(f"speed/accuracy: {name} ({runs} runs)")
        r = sl.run_method(method, stack, VOXEL, DIAM, pos, runs, extra)
        s = sl.score(truth, pos, VOXEL)
        rows.append({"config": name, "method": method, "flags": " ".join(extra), **r, **s,
                     "warnings": " | ".join(r["warnings"])})
    load_after = sl.machine()
    path = os.path.join(a.out, "speed_accuracy.csv")
    keys = ["config", "method", "flags", "time_s", "peak_mb", "runs", "f1", "f1_small", "f1_large", "rmse_vox",
            "truth", "found", "wrong_size", "rms_residual", "measured_cnr", "warnings"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    sl.log(f"wrote {path}")

    meta = {"voxels": nvox, "before": load_before, "after": load_after, "runs": runs}
    with open(os.path.join(a.out, "speed_accuracy.meta.json"), "w") as f:
        json.dump(meta, f)
    plot(rows, meta, a.docs)


def load(out):
    """Rows and machine notes of an earlier run (for --replot)."""
    with open(os.path.join(out, "speed_accuracy.csv")) as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in ("time_s", "peak_mb", "f1", "rmse_vox"):
            r[k] = float(r[k])
    with open(os.path.join(out, "speed_accuracy.meta.json")) as f:
        return rows, json.load(f)


def plot(rows, meta, docs):
    runs, nvox = meta["runs"], meta["voxels"]
    fig, axes = plt.subplots(1, 2, figsize=(14, 6.2))
    colours = {"rims": "tab:blue", "trackpy": "tab:red", "dtpeak": "tab:green"}
    for ax, key in ((axes[0], "rmse_vox"), (axes[1], "f1")):
        # Both fronts minimise time; RMSE is minimised, F1 maximised.
        pts = [(r["time_s"], r[key] if key == "rmse_vox" else 1.0 - r["f1"]) for r in rows]
        front = sl.pareto(pts)
        ys = [r[key] for r in rows]
        for n, (r, (t, _), y) in enumerate(zip(rows, pts, ys), 1):
            ax.scatter(t, y, color=colours[r["method"]], s=45, zorder=3, marker="o" if r["method"] == "rims" else "s")
            ax.annotate(str(n), (t, y), fontsize=8, xytext=(4, 4), textcoords="offset points")
        fx = [pts[i][0] for i in front]
        fy = [ys[i] for i in front]
        ax.step(fx, fy, where="post", color="k", lw=1, ls="--", label="Pareto front", zorder=2)
        ax.scatter(fx, fy, s=140, facecolors="none", edgecolors="k", zorder=4)
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xticks([0.3, 0.5, 1, 2, 3, 5, 10, 20, 50, 100])
        ax.set_xlim(0.7 * min(r["time_s"] for r in rows), 1.4 * max(r["time_s"] for r in rows))
        ax.set_xlabel(f"time per scan (s, whole process, median of {runs} runs)")
        if key == "rmse_vox":
            ax.set_yscale("log")
            ax.set_ylabel("centre RMSE (voxels, 3D; lower is better)")
        else:
            ax.set_ylabel("F1, both species pooled (higher is better)")
        ax.grid(True, which="both", alpha=0.3)
        for m, c in colours.items():
            ax.scatter([], [], color=c, label=m, marker="o" if m == "rims" else "s")
        ax.legend(fontsize=8, loc="center right")
    key_text = "\n".join(f"{n}  {r['config']}" for n, r in enumerate(rows, 1))
    fig.text(0.805, 0.5, key_text, fontsize=8, va="center", family="monospace")
    fig.suptitle(
        f"Speed against accuracy — scene 25×25×30 mm, d = 2/4 mm, 0.2 mm voxels ({nvox / 1e6:.1f} M voxels), "
        f"default effects (CNR 10)\nmachine: {meta['before']} before, {meta['after'].split(', ', 1)[1]} after; "
        f"{runs} run(s) per configuration",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0, 0.80, 1))
    png = os.path.join(docs, "speed_accuracy.png")
    fig.savefig(png, dpi=110)
    sl.log(f"wrote {png}")


if __name__ == "__main__":
    main()
