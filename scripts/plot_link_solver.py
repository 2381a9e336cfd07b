#!/usr/bin/env python3
"""Charts of the Rust-side sweeps (ignored tests, run by scripts/sweeps.sh): linking (tests/link.rs
`sweep`: correct links against step size over spacing, rims' assignment linker vs greedy nearest
neighbour and the best any linker could do) and the solver (tests/sweeps.rs: steady-state error
against Péclet number, transient error against the Courant number, rims vs a naive centred scheme).

  scripts/.venv/bin/python scripts/plot_link_solver.py LINK.csv PE.csv DT.csv DOCS_DIR
"""
import csv
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def first_below(xs, ys, limit):
    for x, y in zip(xs, ys):
        if y < limit:
            return x
    return None


def link_chart(path, docs):
    data = rows(path)
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    styles = {"0.45": "-", "0.55": "--"}
    for solid, ls in styles.items():
        rs = [r for r in data if r["solid_fraction"] == solid]
        if not rs:
            continue
        x = [float(r["rms_step_over_spacing"]) for r in rs]
        for key, c, name in (("rims_correct", "tab:blue", "rims"), ("greedy_correct", "tab:red", "greedy NN"),
                             ("best_possible", "grey", "best possible")):
            y = [float(r[key]) for r in rs]
            ax.plot(x, y, "o" + ls, color=c, ms=4, label=f"{name}, solid fraction {solid}")
            if key != "best_possible":
                b = first_below(x, y, 0.95)
                if b is not None and solid == "0.55":
                    ax.axvline(b, color=c, ls=":", lw=1.2)
    ax.axhline(0.95, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("RMS step per cycle / mean small-sphere spacing")
    ax.set_ylabel("fraction of correct links")
    ax.set_title("Linking stability (1,500 particles, 6 frames): fails below 95 % correct (dotted)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(docs, "sweep_link.png"), dpi=100)
    plt.close(fig)


def solver_chart(pe_path, dt_path, docs):
    colours = {"rims order 1": "tab:cyan", "rims order 2": "tab:blue", "naive centred": "tab:red"}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.6))
    pe = rows(pe_path)
    for m, c in colours.items():
        rs = [r for r in pe if r["method"] == m]
        x = [float(r["peclet"]) for r in rs]
        y = [max(float(r["max_error"]), 1e-16) for r in rs]
        a1.plot(x, y, "o-", color=c, label=m)
        bad = [(xx, yy) for xx, yy, r in zip(x, y, rs) if r["bounded"] != "true"]
        if bad:
            a1.scatter(*zip(*bad), marker="x", s=80, color="k", zorder=5,
                       label="φ leaves [0, 1] (error capped at 1)" if m == "naive centred" else None)
    a1.axvline(200, color="grey", ls=":", lw=1)
    a1.annotate("cell Péclet 2", (200, 1e-5), fontsize=8, xytext=(3, 0), textcoords="offset points")
    a1.set_xscale("log")
    a1.set_yscale("log")
    a1.set_xlabel("Péclet number S H / D (100 cells)")
    a1.set_ylabel("max |φ − closed-form steady state|")
    a1.set_title("steady state vs Péclet number", fontsize=9)
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=7)
    dt = rows(dt_path)
    for m, c in colours.items():
        rs = [r for r in dt if r["method"] == m and r["bounded"] != "refused"]
        x = [float(r["courant"]) for r in rs]
        y = [float(r["l1_error"]) for r in rs]
        a2.plot(x, y, "o-", color=c, label=m)
        bad = [(xx, yy) for xx, yy, r in zip(x, y, rs) if r["bounded"] != "true"]
        if bad:
            a2.scatter(*zip(*bad), marker="x", s=80, color="k", zorder=5)
        ref = [float(r["cfl"]) for r in dt if r["method"] == m and r["bounded"] == "refused"]
        if ref:
            a2.axvline(min(ref), color=c, ls=":", lw=1.2)
            a2.annotate(f"{m}: refused from here", (min(ref), 1e-3 * (3 if "2" in m else 1)), color=c, fontsize=7,
                        xytext=(3, 0), textcoords="offset points")
    a2.set_yscale("log")
    a2.set_xlabel("Courant number S Δt / Δz run (time step; 1,000 cells)")
    a2.set_ylabel("mean |φ − exact inviscid fan| at cycle 30")
    a2.set_title("transient vs time step (D = 0, layered start)", fontsize=9)
    a2.grid(True, which="both", alpha=0.3)
    a2.legend(fontsize=7)
    fig.suptitle("Solver stability: rims (Godunov / MUSCL) against a naive centred scheme on the same grid",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(os.path.join(docs, "sweep_solver.png"), dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    link, pe, dt, docs = sys.argv[1:5]
    link_chart(link, docs)
    solver_chart(pe, dt, docs)
    print(f"wrote {docs}/sweep_link.png, {docs}/sweep_solver.png", file=sys.stderr)
