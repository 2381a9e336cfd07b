"""rims in a notebook (run as a script: `python3 examples/notebook.py`, after `pip install ./python`
and `pip install trackpy matplotlib`). Cells are separated by `# %%` (Jupyter, VS Code).

1. render a scan whose truth is known, locate it with rims and with trackpy, compare both to the truth;
2. run a small synthetic experiment (a pipeline file), link it, and plot φ(z, t).
"""

# %% A scan with known truth
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import rims

voxel = (0.2, 0.2, 0.2)
stack, truth = rims.render(box=(16, 16, 20), voxel=voxel, diameters=(2, 4), phi=0.5, seed=1)
print(f"stack {stack.shape} (slices, rows, columns), {len(truth)} spheres")

# %% rims: both sizes, sub-voxel
found = rims.locate(stack, voxel=voxel, diameters=(2, 4))


def errors(found: pd.DataFrame, truth: pd.DataFrame) -> np.ndarray:
    """Distance (mm) from each true centre to the nearest found one."""
    t = truth[["x", "y", "z"]].to_numpy()
    f = found[["x", "y", "z"]].to_numpy()
    return np.sqrt(((t[:, None, :] - f[None, :, :]) ** 2).sum(-1)).min(1)


e = errors(found, truth)
print(f"rims:    {len(found)} found of {len(truth)}; RMS error {np.sqrt((e**2).mean()) / voxel[0]:.3f} voxel")

# %% trackpy on the same stack (spheres are dark: invert; one size of feature)
try:
    import trackpy

    img = (stack.max() - stack).transpose(1, 0, 2)  # trackpy wants (z, y, x); rows run down in z
    # One feature size (odd, just above the small spheres' 10 voxels): trackpy has no second size, and
    # inside a large sphere (a flat ball 20 voxels across) its maxima wander off the centre.
    tp = trackpy.locate(img, diameter=(11, 11, 11), separation=(9, 9, 9))
    # Pixel coordinates to mm (CONVENTIONS: z is height, row 0 at the top).
    nz = img.shape[0]
    tpmm = pd.DataFrame({"x": (tp["x"] + 0.5) * voxel[0], "y": (tp["y"] + 0.5) * voxel[1], "z": (nz - tp["z"] - 0.5) * voxel[2]})
    for sp in ("small", "large"):
        e = errors(tpmm, truth[truth["species"] == sp])
        er = errors(found, truth[truth["species"] == sp])
        print(
            f"{sp} spheres: median distance to the nearest found centre, trackpy {np.median(e) / voxel[0]:.2f} voxel, "
            f"rims {np.median(er) / voxel[0]:.3f} voxel ({len(tp)} trackpy features for {len(truth)} spheres)"
        )
except ImportError:
    print("trackpy not installed: pip install trackpy")

# %% A small experiment: 6 cycles rendered, located, linked, profiled, fitted
work = Path(tempfile.mkdtemp(prefix="rims-example-"))
(work / "demo.toml").write_text(
    """name = "example"
out = "out"
[demo]
cycles = 6
seed = 3
phi = 0.5
sr = 0.08
rms_step = 0.6
fraction = 0.45
[geometry]
voxel = [0.3, 0.3, 0.3]
box = [18.0, 18.0, 24.0]
diameters = [2.0, 4.0]
[link]
memory = 0
search_radius = 2.5
predict = true
[stats]
bootstrap = 20
"""
)
summary = rims.run(work / "demo.toml")
print(f"{summary['particles']} spheres in {summary['cycles']} cycles; warnings: {summary['warnings'] or 'none'}")
tracks = rims.read_positions(work / "out" / "tracks.csv")
print(f"{tracks['particle'].nunique()} tracks")

# %% φ(z, t) from the tracks, and the fitted model
profiles = rims.profile(tracks, box=(18, 18, 24), bin=2.0)
phi = profiles.pivot(index="z", columns="frame", values="phi")
fig, ax = plt.subplots(figsize=(5, 3.5))
m = ax.imshow(phi.to_numpy(), origin="lower", aspect="auto", extent=(-0.5, phi.shape[1] - 0.5, 0, 24), vmin=0, vmax=1, cmap="viridis")
ax.set_xlabel("cycle")
ax.set_ylabel("z (mm)")
fig.colorbar(m, label="φ (small share of the solids)")
fig.tight_layout()
png = work / "phi_zt.png"
fig.savefig(png, dpi=120)
print(f"φ(z, t) drawn in {png}")
fit = rims.fit(profiles, flux="auto", diameters=(2, 4))
print(f"fit: {fit['model']} S_r = {fit['sr']:.4f} ± {fit['sr_sigma']:.4f} per cycle (imposed 0.08)")
