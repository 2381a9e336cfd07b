#!/usr/bin/env python3
"""Stability sweeps of the locators: one rendered scene per value of one effect (everything else at
the renderer's realistic preset), rims and the peers on the same stack, scored against the truth.
One chart per sweep (F1 and centre RMSE against the swept value; where a method breaks down —
F1 < 0.9 or RMSE > 0.5 voxel — is marked, and so are the scenes where rims printed a quality warning).
Writes OUT/stability.csv and docs/sweep_<name>.png.

  scripts/.venv/bin/python scripts/stability_sweeps.py [--quick] [--only cnr,sheet] [--out out/sweeps]
"""
import argparse
import csv
import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import sweeplib as sl  # noqa: E402

BOX = "25,25,30"
V = 0.25
BASE = {"box": BOX, "voxel": (V, V, V), "diam": (2.0, 4.0), "extra": []}
F1_OK, RMSE_OK = 0.9, 1.0


def scene(**kw):
    s = dict(BASE)
    s.update(kw)
    return s


def sizes(n_vox):
    """Diameter-in-voxels sweep: d = 2 and 3 mm in an 8 mm box, voxel = 2 mm / n."""
    v = round(2.0 / n_vox, 5)
    return scene(box="8,8,8", voxel=(v, v, v), diam=(2.0, 3.0))


# name: (axis label, values, scene maker, quick subset indices)
SWEEPS = {
    "cnr": ("contrast-to-noise ratio (log)", [20, 10, 6, 4, 3, 2, 1.5, 1],
            lambda x: scene(extra=["--cnr", str(x)]), [0, 4, 7]),
    "sheet": ("laser-sheet σ along y (mm; d_s = 2 mm)", [0, 0.1, 0.2, 0.35, 0.5, 0.8],
              lambda x: scene(extra=["--sheet", str(x)]), [0, 2, 5]),
    "anisotropy": ("voxel anisotropy dy/dx (dx = dz = 0.25 mm)", [1, 1.5, 2, 3, 4],
                   lambda x: scene(voxel=(V, V * x, V)), [0, 2, 4]),
    "packing": ("target solid fraction", [0.1, 0.3, 0.45, 0.55, 0.6],
                lambda x: scene(extra=["--fraction", str(x)]), [0, 2, 4]),
    "size_ratio": ("size ratio d_l/d_s (d_s = 2 mm)", [1.1, 1.2, 1.5, 2, 2.5, 3],
                   lambda x: scene(diam=(2.0, round(2.0 * x, 3))), [0, 2, 5]),
    "diameter_voxels": ("small-sphere diameter in voxels (d = 2/3 mm, voxel = 2 mm / n; log)",
                        [3, 4, 6, 8, 12, 20, 32, 45, 60], sizes, [1, 4, 6]),
    "illumination": ("intensity lost across the box along x, 1 − exp(−25 mm / L)",
                     [0, 400, 200, 100, 50, 25, 12],
                     lambda x: scene(extra=["--attenuation", str(x)]), [0, 3, 6]),
    "streaks": ("streak amplitude (rms of the multiplier)", [0, 0.04, 0.1, 0.2, 0.3, 0.5],
                lambda x: scene(extra=["--streaks", str(x)]), [0, 2, 5]),
}


def xvalue(name, x):
    if name == "illumination":
        return 0.0 if x == 0 else 1.0 - math.exp(-25.0 / x)
    return x


def run_point(name, x, out):
    s = SWEEPS[name][2](x)
    v = s["voxel"]
    d = s["diam"]
    args = ["--box", s["box"], "--voxel", ",".join(str(c) for c in v), "--diameters", f"{d[0]},{d[1]}",
            "--phi", "0.5", "--seed", "1"] + s["extra"]
    folder = os.path.join(out, f"{name}_{x}")
    stack, truth = sl.render(folder, args)
    nvox = sl.voxels(stack)
    rows = []
    for method in ("rims", "trackpy", "dtpeak"):
        if method == "trackpy" and nvox > sl.TRACKPY_MAX_VOXELS:
            continue
        pos = os.path.join(folder, f"{method}.csv")
        try:
            r = sl.run_method(method, stack, v, d, pos)
            sc = sl.score(truth, pos, v)
        except (RuntimeError, OSError) as e:  # a peer that crashes has broken down too
            sl.log(f"{name}={x} {method}: failed: {str(e).splitlines()[-1] if str(e) else e}")
            msg = str(e).strip().splitlines()[-1] if str(e).strip() else "failed"
            r = {"time_s": float("nan"), "peak_mb": float("nan"), "warnings": ["refused: " + msg]}
            sc = {"f1": 0.0, "f1_small": 0.0, "f1_large": 0.0, "rmse_vox": float("nan"), "truth": 0,
                  "found": 0, "wrong_size": 0}
        rows.append({"sweep": name, "value": x, "x": xvalue(name, x), "method": method, "voxels": nvox,
                     "time_s": r["time_s"], "peak_mb": r["peak_mb"], **sc,
                     "rms_residual": r.get("rms_residual", float("nan")),
                     "measured_cnr": r.get("measured_cnr", float("nan")),
                     "warned": int(bool(r["warnings"])), "warnings": " | ".join(r["warnings"])})
        sl.log(f"{name}={x} {method}: F1 {sc['f1']:.3f} RMSE {sc['rmse_vox']:.3f} vox, "
               f"{r['time_s']:.2f} s, warnings: {len(r['warnings'])}")
    return rows


def breakdown(xs, f1, rmse):
    """First swept value (in sweep order) where the method fails."""
    for x, f, e in zip(xs, f1, rmse):
        if f < F1_OK or not (e <= RMSE_OK):
            return x
    return None


def chart(name, rows, docs, machine):
    label, values = SWEEPS[name][0], SWEEPS[name][1]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.6))
    colours = {"rims": "tab:blue", "trackpy": "tab:red", "dtpeak": "tab:green"}
    for method, c in colours.items():
        rs = [r for r in rows if r["method"] == method]
        if not rs:
            continue
        order = sorted(rs, key=lambda r: values.index(r["value"]))
        xs = [r["x"] for r in order]
        f1 = [r["f1"] for r in order]
        e = [r["rmse_vox"] for r in order]
        a1.plot(xs, f1, "o-", color=c, label=method)
        a2.plot(xs, [v if v == v else float("nan") for v in e], "o-", color=c, label=method)
        b = breakdown(xs, f1, e)
        if b is not None:
            for ax in (a1, a2):
                ax.axvline(b, color=c, ls=":", lw=1.5)
            a1.annotate(f"{method} fails", (b, 0.05 + 0.08 * list(colours).index(method)), color=c, fontsize=8,
                        xytext=(3, 0), textcoords="offset points")
        if method == "rims":
            ref = [r for r in order if r["warnings"].startswith("refused")]
            for ax, y in ((a1, 0.0), (a2, None)):
                if y is not None and ref:
                    ax.scatter([r["x"] for r in ref], [0.0] * len(ref), marker="X", s=110, color="black",
                               zorder=6, label="rims refused (error)")
            w = [r for r in order if r["warned"] and not r["warnings"].startswith("refused")]
            for ax, key in ((a1, "f1"), (a2, "rmse_vox")):
                ax.scatter([r["x"] for r in w], [r[key] for r in w], s=150, facecolors="none",
                           edgecolors="black", linewidths=1.5, zorder=5,
                           label="rims warned" if ax is a1 else None)
    a1.axhline(F1_OK, color="grey", lw=0.8, ls="--")
    a2.axhline(RMSE_OK, color="grey", lw=0.8, ls="--")
    a1.set_ylim(-0.02, 1.05)
    a1.set_ylabel("F1 (both species pooled)")
    a2.set_ylabel("centre RMSE (voxels, 3D)")
    a2.set_yscale("log")
    for ax in (a1, a2):
        ax.set_xlabel(label)
        ax.grid(True, alpha=0.3)
        if "log" in label:
            ax.set_xscale("log")
    a1.legend(fontsize=8)
    if name == "cnr":
        for ax in (a1, a2):
            ax.invert_xaxis()
    fig.suptitle(f"Stability: {label.split(' (')[0]} — fails where F1 < {F1_OK} or RMSE > {RMSE_OK} voxel "
                 f"(dotted); one scene per point, seed 1; {machine}", fontsize=9)
    fig.tight_layout()
    png = os.path.join(docs, f"sweep_{name}.png")
    fig.savefig(png, dpi=100)
    plt.close(fig)
    sl.log(f"wrote {png}")


KEYS = ["sweep", "value", "x", "method", "voxels", "time_s", "peak_mb", "f1", "f1_small", "f1_large", "rmse_vox",
        "truth", "found", "wrong_size", "rms_residual", "measured_cnr", "warned", "warnings"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(sl.ROOT, "out", "sweeps"))
    ap.add_argument("--docs", default=os.path.join(sl.ROOT, "docs"))
    ap.add_argument("--quick", action="store_true", help="three values per sweep")
    ap.add_argument("--only", default="", help="comma-separated sweep names")
    a = ap.parse_args()
    names = [n for n in SWEEPS if not a.only or n in a.only.split(",")]
    os.makedirs(a.out, exist_ok=True)
    machine = sl.machine()
    allrows = []
    for name in names:
        values = SWEEPS[name][1]
        if a.quick:
            values = [values[i] for i in SWEEPS[name][3]]
        rows = []
        for x in values:
            rows += run_point(name, x, a.out)
        allrows += rows
        chart(name, rows, a.docs, machine)
        path = os.path.join(a.out, "stability.csv")
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=KEYS, extrasaction="ignore")
            w.writeheader()
            w.writerows(allrows)
    sl.log(f"wrote {path}")


if __name__ == "__main__":
    main()
