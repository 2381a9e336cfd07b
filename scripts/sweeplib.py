"""Shared helpers of the speed/accuracy chart and the stability sweeps: render a scene with `rims render`,
run a locator as a whole process under /usr/bin/time, score it with `rims score --json`, and read the
warnings rims printed. Everything is a subprocess, so the numbers are what a user would see."""
import json
import math
import os
import re
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RIMS = os.path.join(ROOT, "target", "release", "rims")
PY = os.path.join(ROOT, "scripts", ".venv", "bin", "python")
PEERS = os.path.join(ROOT, "scripts", "peers.py")
# trackpy needs ~900 B/voxel; above this the machine (shared, 24 GB) is not risked.
TRACKPY_MAX_VOXELS = 3_000_000

# Warnings of `Locator::report` that flag a failed or doubtful result (the ghost/duplicate notes are
# informational and not counted).
WARNING_KEYS = ("poor fit", "fit poorly", "low contrast", "no spheres", "species")


def machine():
    load = os.getloadavg()
    return f"{os.cpu_count()} cores, load {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f} (1/5/15 min)"


def render(out, args):
    os.makedirs(out, exist_ok=True)
    cmd = [RIMS, "render", out, "--quiet"] + args
    subprocess.run(cmd, check=True)
    return os.path.join(out, "stack.tif"), os.path.join(out, "truth.csv")


def voxels(stack):
    """Voxel count from `rims inspect` (x × y × z)."""
    line = subprocess.run([RIMS, "inspect", stack], check=True, capture_output=True, text=True).stdout
    dims = line.split(": ", 1)[1].split(" voxels")[0].split(" × ")
    return math.prod(int(d) for d in dims)


def timed(cmd, tag):
    """Run cmd once under /usr/bin/time; returns (wall s, peak RSS MB, stderr text)."""
    tfile = f"/tmp/rims_sweep_{os.getpid()}_{tag}.time"
    p = subprocess.run(["/usr/bin/time", "-f", "%e %M", "-o", tfile] + cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stderr}")
    with open(tfile) as f:
        wall, rss = f.read().split()[-2:]
    os.remove(tfile)
    return float(wall), float(rss) / 1024.0, p.stderr


def locate_cmd(method, stack, voxel, diameters, out, extra=()):
    d = f"{diameters[0]},{diameters[1]}"
    v = ",".join(str(x) for x in voxel)
    if method == "rims":
        return [RIMS, "locate", stack, "--voxel", v, "--diameters", d, "--out", out] + list(extra)
    return [PY, PEERS, method, stack, "--voxel", v, "--diameters", d, "--out", out]


def run_method(method, stack, voxel, diameters, out, runs=1, extra=()):
    """Median wall time and max peak RSS over `runs` whole-process runs, plus rims' warnings."""
    cmd = locate_cmd(method, stack, voxel, diameters, out, extra)
    walls, rss, err = [], 0.0, ""
    for r in range(runs):
        w, m, err = timed(cmd, f"{method}{r}")
        walls.append(w)
        rss = max(rss, m)
    warnings = [ln for ln in err.splitlines() if "warning" in ln and any(k in ln for k in WARNING_KEYS)]
    # rims' summary line: "... RMS residual 0.126 of contrast; CNR 6.0; ..."
    res = re.search(r"RMS residual ([0-9.]+)", err)
    cnr = re.search(r"CNR ([0-9.]+)", err)
    return {"time_s": statistics.median(walls), "peak_mb": rss, "warnings": warnings, "runs": runs,
            "rms_residual": float(res.group(1)) if res else float("nan"),
            "measured_cnr": float(cnr.group(1)) if cnr else float("nan")}


def score(truth, positions, voxel):
    """Pooled F1 over both species and pooled 3D centre RMSE in voxels (per-axis RMSE in voxels, so
    anisotropic voxels count each axis in its own unit)."""
    v = ",".join(str(x) for x in voxel)
    out = subprocess.run(
        [RIMS, "score", truth, positions, "--voxel", v, "--json"], check=True, capture_output=True, text=True
    ).stdout
    species = json.loads(out)["species"]
    t = sum(s["truth"] for s in species)
    f = sum(s["found"] for s in species)
    m = sum(s["matched"] for s in species)
    f1 = 2 * m / (t + f) if t + f else 0.0
    sq = sum(s["matched"] * sum(r * r for r in s["rmse_voxels"]) for s in species if s["matched"])
    rmse = math.sqrt(sq / m) if m else float("nan")
    return {
        "f1": f1,
        "f1_small": species[0]["f1"],
        "f1_large": species[-1]["f1"],
        "rmse_vox": rmse,
        "truth": t,
        "found": f,
        "wrong_size": sum(s.get("wrong_size", 0) for s in species),
    }


def log(msg):
    print(time.strftime("%H:%M:%S"), msg, file=sys.stderr, flush=True)


def pareto(points):
    """Indices of the points not dominated in (time, error), both minimised."""
    front = []
    for i, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for j, (t2, e2) in enumerate(points) if j != i):
            front.append(i)
    return sorted(front, key=lambda i: points[i][0])
