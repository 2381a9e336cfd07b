#!/usr/bin/env python3
"""Issue 12's linking sweep chart: fraction of correct links against RMS step / spacing for rims at
its learned defaults, at its fixed old defaults, tuned by hand, trackpy (tuned the same way, and
with its adaptive search), and the optimal assignment of the true positions. Reads the table and
the series written by the ignored test `learned_sweep` (tests/link.rs); scores trackpy's tracks
with `rims score` against the same truth. Run by scripts/link_learned_sweep.sh.

  python scripts/link_learned_sweep.py TABLE.csv SERIES_DIR RIMS_BIN OUT.png OUT_TRACKPY.csv
"""
import csv
import os
import re
import subprocess
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
import trackpy as tp  # noqa: E402

tp.quiet()


def correct_fraction(rims, truth, tracks):
    r = subprocess.run([rims, "score", truth, tracks], capture_output=True, text=True, check=True)
    m = re.search(r"links: ([0-9.]+) % of", r.stdout + r.stderr)
    return float(m.group(1)) / 100 if m else float("nan")


def trackpy_tracks(det_path, out_path, search_range, adaptive):
    df = pd.read_csv(det_path)
    t0 = time.perf_counter()
    parts = []
    # rims links each species on its own: so does trackpy here, with its own particle ids.
    offset = 0
    for _, g in df.groupby("species"):
        kw = dict(search_range=search_range, memory=0, pos_columns=["x", "y", "z"], t_column="frame")
        if adaptive:
            kw.update(adaptive_stop=0.2 * search_range, adaptive_step=0.9)
        linked = tp.link(g.copy(), **kw)
        linked["particle"] += offset
        offset = linked["particle"].max() + 1
        parts.append(linked)
    secs = time.perf_counter() - t0
    out = pd.concat(parts).sort_values(["frame"], kind="stable")
    out[["frame", "particle", "x", "y", "z", "diameter", "species"]].to_csv(out_path, index=False)
    return secs


def main(table, series_dir, rims, png, out_csv):
    rows = list(csv.DictReader(open(table)))
    tp_rows = []
    for r in rows:
        d = os.path.join(series_dir, f"step_{r['step_over_spacing']}")
        truth, det = os.path.join(d, "truth.csv"), os.path.join(d, "detections.csv")
        res = {"step_over_spacing": r["step_over_spacing"]}
        for name, adaptive in (("trackpy_tuned", False), ("trackpy_adaptive", True)):
            tracks = os.path.join(d, f"{name}.csv")
            try:
                secs = trackpy_tracks(det, tracks, float(r["tuned_radius_mm"]), adaptive)
                res[name] = correct_fraction(rims, truth, tracks)
                res[name + "_s"] = secs
            except Exception as e:  # trackpy gives up on too many candidates (SubnetOversizeException)
                print(f"{d}: {name}: {type(e).__name__}: {e}", file=sys.stderr)
                res[name] = float("nan")
                res[name + "_s"] = float("nan")
        print(res, file=sys.stderr)
        tp_rows.append(res)
    with open(out_csv, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(tp_rows[0]))
        w.writeheader()
        w.writerows(tp_rows)
    x = [float(r["step_over_spacing"]) for r in rows]
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for key, c, name in (("best_possible", "grey", "optimal assignment of the true positions"),
                         ("rims_learned", "tab:blue", "rims, learned defaults"),
                         ("rims_tuned", "tab:cyan", "rims, tuned (R = 3 × RMS step, ≥ 0.6 d; memory 0)"),
                         ("rims_fixed_defaults", "tab:purple", "rims, fixed old defaults (R = 0.6 d, memory 2)")):
        ax.plot(x, [float(r[key]) for r in rows], "o-", color=c, ms=4, label=name)
    for key, c, name in (("trackpy_tuned", "tab:red", "trackpy, same R, memory 0 (gives up: SubnetOversizeException, beyond 0.2)"),
                         ("trackpy_adaptive", "tab:orange", "trackpy, same R, adaptive search")):
        ax.plot(x, [r[key] for r in tp_rows], "s--", color=c, ms=4, label=name)
    ax.set_xlabel("RMS 3D step per cycle / median small-sphere spacing")
    ax.set_ylabel("fraction of true links found")
    ax.set_title("Linking against step size: dense 4/8 mm packing, 1,500 spheres, 6 cycles, true positions",
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    print(f"wrote {png}, {out_csv}", file=sys.stderr)


if __name__ == "__main__":
    main(*sys.argv[1:6])
