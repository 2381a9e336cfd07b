"""The Python package against the command line on the same inputs (bit for bit where the CLI writes
a file), dtype and axis-order cases, bad input, and trackpy's own tables.

The CLI binary is `RIMS_BIN`, or `target/release/rims` of the repository (built by the Rust tests
that `.ci/run` runs first)."""

import json
import warnings
import sys
import os
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import rims

ROOT = Path(__file__).resolve().parents[2]
STACK = ROOT / "testdata" / "layered_default" / "stack.tif"
DIAMETERS = "2,4"


def cli():
    b = Path(os.environ.get("RIMS_BIN", ROOT / "target" / "release" / "rims"))
    if not b.exists():
        pytest.fail(f"{b}: no rims binary; build it (cargo build --release) or set RIMS_BIN")
    return str(b)


def run_cli(*args, ok=True):
    r = subprocess.run([cli(), *map(str, args), "--quiet"], capture_output=True, text=True)
    if ok:
        assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def located_cli(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "positions.csv"
    run_cli("locate", STACK, "--diameters", DIAMETERS, "--out", out)
    return out


def test_import_and_library_defaults():
    assert rims.__version__
    d = rims.defaults("link")
    assert d["memory"] is None and d["learn"] is True and d["method"] == "assignment" and d["search_radius"] is None
    assert rims.defaults("fit")["theta_max"] == 30.0
    assert rims.defaults("locate", max_chi2=0.5)["max_chi2"] == 0.5
    with pytest.raises(ValueError, match="unknown field `nope`"):
        rims.defaults("link", nope=1)


def test_locate_from_a_path_gives_the_cli_bytes(located_cli, tmp_path):
    df = rims.locate(STACK, diameters=(2, 4))
    assert list(df.columns) == ["frame", "x", "y", "z", "diameter", "species", "residual", "uncertainty"]
    assert set(df["species"]) == {"small", "large"}
    assert df.attrs["rims"]["polarity"] == "dark"
    out = tmp_path / "py.csv"
    rims.write_positions(df, out)
    assert out.read_bytes() == located_cli.read_bytes()


def test_locate_from_arrays_of_every_dtype(located_cli, tmp_path):
    stack, voxel = rims.read_stack(STACK)
    assert stack.dtype == np.float32 and stack.ndim == 3
    assert voxel == pytest.approx((0.2, 0.2, 0.2))
    # (slices, rows, columns) = (y, z, x): 16 × 20 × 16 mm at 0.2 mm.
    assert stack.shape == (80, 100, 80)
    want = located_cli.read_bytes()
    for dtype in (np.uint8, np.uint16, np.float32, np.float64):
        df = rims.locate(stack.astype(dtype), voxel=voxel, diameters=(2, 4))
        out = tmp_path / f"{np.dtype(dtype).name}.csv"
        rims.write_positions(df, out)
        assert out.read_bytes() == want, dtype
    # A view that is not C-contiguous is the same scan.
    fortran = np.asfortranarray(stack)
    df = rims.locate(fortran, voxel=voxel, diameters=(2, 4), frame=7)
    assert (df["frame"] == 7).all()
    rims.write_positions(df.assign(frame=0), tmp_path / "f.csv")
    assert (tmp_path / "f.csv").read_bytes() == want
    # Axes in the wrong order are another scan (rows ↔ columns): not silently the same answer.
    swapped = rims.locate(np.ascontiguousarray(stack.transpose(0, 2, 1)), voxel=voxel, diameters=(2, 4))
    z_true = rims.locate(stack, voxel=voxel, diameters=(2, 4))["z"].sort_values().to_numpy()
    assert not np.allclose(np.sort(swapped["z"].to_numpy())[: len(z_true)], z_true[: len(swapped)])


def walks(n=60, frames=6, step=0.3, seed=3):
    """Random walks of well-separated spheres on a grid in a 40 × 40 × 40 mm box."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(4) * 9.0 + 6.0] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    rows = []
    pos = g.copy()
    for f in range(frames):
        for i, p in enumerate(pos):
            rows.append((f, *p, 4.0 if i % 3 else 8.0, "small" if i % 3 else "large"))
        pos = pos + rng.normal(0, step, pos.shape)
    return pd.DataFrame(rows, columns=["frame", "x", "y", "z", "diameter", "species"])


def test_link_profile_fit_and_solve_match_the_cli(tmp_path):
    pos = tmp_path / "positions.csv"
    rims.write_positions(walks(), pos)
    run_cli("link", pos, "--out", tmp_path / "cli_tracks.csv")
    tracks = rims.link(rims.read_positions(pos))
    rims.write_positions(tracks, tmp_path / "py_tracks.csv")
    assert (tmp_path / "py_tracks.csv").read_bytes() == (tmp_path / "cli_tracks.csv").read_bytes()
    assert tracks["particle"].nunique() == 60 and tracks.attrs["rims"]["links"] == 300

    run_cli("profile", pos, "--box", "40,40,40", "--bin", "4", "--out", tmp_path / "cli_prof.csv")
    prof = rims.profile(rims.read_positions(pos), box=(40, 40, 40), bin=4)
    rims.write_profiles(prof, tmp_path / "py_prof.csv")
    assert (tmp_path / "py_prof.csv").read_bytes() == (tmp_path / "cli_prof.csv").read_bytes()

    run_cli("solve", "--flux", "quadratic", "--sr", "0.05", "--dr", "0.004", "--phi", "0.5", "--height", "40", "--cycles", "30", "--cells", "40", "--out", tmp_path / "cli_sol.csv")
    sol = rims.solve("quadratic", 0.05, 0.004, 0.5, 40, 30, cells=40)
    rims.write_profiles(sol, tmp_path / "py_sol.csv")
    assert (tmp_path / "py_sol.csv").read_bytes() == (tmp_path / "cli_sol.csv").read_bytes()

    r = subprocess.run([cli(), "fit", tmp_path / "cli_sol.csv", "--flux", "auto", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # A solver's table has no solid fractions to count spheres from: no bootstrap, and Python warns
    # as the CLI does (unless the sandwich is asked for).
    human = subprocess.run([cli(), "fit", tmp_path / "cli_sol.csv", "--flux", "auto"], capture_output=True, text=True)
    assert "no bootstrap of the dynamics" in human.stderr
    with pytest.warns(rims.RimsWarning, match="no bootstrap of the dynamics"):
        assert rims.fit(rims.read_profiles(tmp_path / "cli_sol.csv"), flux="auto") == json.loads(r.stdout)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert rims.fit(rims.read_profiles(tmp_path / "cli_sol.csv"), error_bars="sandwich")["error_model"]["covariance"] != "bootstrap"


def test_fit_with_the_displacement_statistics_matches_the_cli(tmp_path):
    # The second estimate of S_r (from stats' mean Δz per φ bin) as `rims fit --mean-dz`.
    pos = tmp_path / "tracks.csv"
    rims.write_positions(rims.link(walks(frames=8)), pos)
    run_cli("stats", pos, "--box", "40,40,40", "--bootstrap", "20", "--no-figures", "--out", tmp_path / "st")
    run_cli("profile", pos, "--box", "40,40,40", "--bin", "4", "--out", tmp_path / "prof.csv")
    r = subprocess.run([cli(), "fit", tmp_path / "prof.csv", "--json", "--mean-dz", tmp_path / "st" / "mean_dz_phi.csv"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    want = json.loads(r.stdout)
    s = rims.stats(rims.read_positions(pos), box=(40, 40, 40), bootstrap=20)
    with pytest.warns(rims.RimsWarning, match="no bootstrap"):
        got = rims.fit(rims.read_profiles(tmp_path / "prof.csv"), mean_dz=pd.read_csv(tmp_path / "st" / "mean_dz_phi.csv"))
    assert got == want
    assert set(want["drift"]) == {"sr", "sr_sigma", "chi2_red", "bins", "disagrees"}
    assert len(s["mean_dz_phi"]) == len(pd.read_csv(tmp_path / "st" / "mean_dz_phi.csv"))
    with pytest.raises(ValueError, match="mean_dz: missing column `dz_sem`"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rims.fit(rims.read_profiles(tmp_path / "prof.csv"), mean_dz=s["mean_dz_phi"].drop(columns=["dz_sem"]))


def test_stats_are_the_cli_tables(tmp_path):
    pos = tmp_path / "tracks.csv"
    rims.write_positions(rims.link(walks(frames=8)), pos)
    run_cli("stats", pos, "--box", "40,40,40", "--bootstrap", "20", "--no-figures", "--out", tmp_path / "cli")
    s = rims.stats(rims.read_positions(pos), box=(40, 40, 40), bootstrap=20)
    for name in ("com", "displacements", "rmsd", "neighbour_rmsd", "profiles"):
        cli_table = pd.read_csv(tmp_path / "cli" / f"{name}.csv")
        pd.testing.assert_frame_equal(s[name], cli_table)
    assert isinstance(s["warnings"], list) and isinstance(s["notes"], list)
    # The pipeline's record of the stage, with the profile bin used.
    summary = s["summary"]
    assert summary["displacements"] == len(s["displacements"]) and summary["bin_mm"] > 0
    assert "com.csv" in summary["files"] and summary["warnings"] == s["warnings"]


def test_render_locates_to_its_truth():
    stack, truth = rims.render(box=(12, 12, 14), voxel=(0.25, 0.25, 0.25), diameters=(2, 3.2), phi=0.5, seed=4)
    assert stack.shape == (48, 56, 48) and stack.dtype == np.float32
    found = rims.locate(stack, voxel=(0.25, 0.25, 0.25), diameters=(2, 3.2))
    assert len(found) == len(truth)
    assert (found.groupby("species").size() == truth.groupby("species").size()).all()


def test_run_a_pipeline(tmp_path):
    file = tmp_path / "demo.toml"
    file.write_text(
        'name = "py demo"\nout = "out"\n[demo]\ncycles = 3\nseed = 2\nphi = 0.5\n'
        "[geometry]\nvoxel = [0.4, 0.4, 0.4]\nbox = [12.0, 12.0, 16.0]\ndiameters = [2.4, 4.0]\n[stats]\nbootstrap = 10\n"
    )
    summary = rims.run(file)
    assert summary["cycles"] == 3 and summary["located"] == [0, 1, 2]
    assert (tmp_path / "out" / "tracks.csv").exists()
    again = rims.run(file)
    assert again["located"] == [] and again["reused"] == [0, 1, 2]


def test_bad_input_raises_the_cli_message(tmp_path):
    missing = tmp_path / "nothing.tif"
    with pytest.raises(OSError, match="nothing.tif"):
        rims.locate(missing, diameters=(2, 4))
    r = run_cli("locate", missing, "--diameters", DIAMETERS, "--out", tmp_path / "x.csv", ok=False)
    with pytest.raises(OSError) as e:
        rims.read_stack(missing)
    assert str(e.value) in r.stderr
    with pytest.raises(ValueError, match=r"^max_chi2: must be > 0 \(got -1\)$"):
        rims.locate(STACK, diameters=(2, 4), max_chi2=-1)
    with pytest.raises(ValueError, match="unknown field `max_chi`"):
        rims.locate(STACK, diameters=(2, 4), max_chi=1)
    with pytest.raises(ValueError, match="diameters"):
        rims.locate(STACK, diameters=(4, 2))
    with pytest.raises(ValueError, match="voxel"):
        rims.locate(np.zeros((10, 10, 10), np.float32), diameters=(2, 4))
    with pytest.raises(ValueError, match="uint8, uint16, float32 or float64"):
        rims.locate(np.zeros((10, 10, 10), np.int32), voxel=(1, 1, 1), diameters=(2, 4))
    with pytest.raises(ValueError, match="missing column `x`"):
        rims.link(pd.DataFrame({"frame": [0]}))
    with pytest.raises(ValueError, match=r"search_radius: must be > 0 \(got 0\)"):
        rims.link(walks(), search_radius=0)
    with pytest.raises(ValueError, match="memory"):
        rims.link(walks(), memory=-1)
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,x,y,z,diameter,species\n0,1,1,1,4,small\n0,1,1,nan,4,small\n")
    r = run_cli("link", bad, "--out", tmp_path / "t.csv", ok=False)
    with pytest.raises(ValueError) as e:
        rims.read_positions(bad)
    assert r.returncode != 0 and str(e.value) in r.stderr


def test_trackpy_tables_are_linked():
    trackpy = pytest.importorskip("trackpy")
    # Blobs on a 2D image moving a little per frame, found by trackpy itself.
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:128, 0:128]
    centres = np.stack(np.meshgrid(np.arange(16, 128, 24), np.arange(16, 128, 24)), -1).reshape(-1, 2).astype(float)
    frames = []
    for _ in range(5):
        img = np.zeros((128, 128))
        for cy, cx in centres:
            img += np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * 2.0**2))
        frames.append((img * 200).astype(np.uint8))
        centres = centres + rng.normal(0, 0.8, centres.shape)
    found = trackpy.batch(np.array(frames), 9, minmass=50, processes=1)
    assert len(found) == 5 * len(centres)
    ours = rims.link(found, diameter=9, search_radius=5, memory=0)
    theirs = trackpy.link(found, 5, memory=0)
    assert ours["particle"].notna().all() and ours["particle"].nunique() == len(centres)
    # The same partition of the rows into tracks.
    a = ours.groupby("particle").apply(lambda t: tuple(sorted(t.index))).sort_values().tolist()
    b = theirs.groupby("particle").apply(lambda t: tuple(sorted(t.index))).sort_values().tolist()
    assert a == b


def test_progress_goes_to_python_stderr(capsys):
    rims.locate(STACK, diameters=(2, 4), progress=True)
    err = capsys.readouterr().err
    assert "locate" in err and "\r" in err and err.endswith("\n"), repr(err[-200:])
    rims.locate(STACK, diameters=(2, 4))
    assert capsys.readouterr().err == ""


def test_ctrl_c_interrupts_a_long_call(tmp_path):
    # A scan that takes seconds to locate, interrupted after half a second: KeyboardInterrupt at once.
    script = tmp_path / "long.py"
    script.write_text(
        "import os, signal, threading, time, rims\n"
        "stack, truth = rims.render(box=(24, 24, 30), voxel=(0.15, 0.15, 0.15), diameters=(2, 4), phi=0.5, seed=1)\n"
        "threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT)).start()\n"
        "t = time.perf_counter()\n"
        "try:\n"
        "    rims.locate(stack, voxel=(0.15, 0.15, 0.15), diameters=(2, 4))\n"
        "    print('finished', time.perf_counter() - t)\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted', time.perf_counter() - t)\n"
    )
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    word, seconds = r.stdout.split()
    assert word == "interrupted", r.stdout + r.stderr
    assert float(seconds) < 1.5, r.stdout


def test_render_writes_the_cli_bytes(tmp_path):
    run_cli("render", tmp_path / "cli", "--box", "12,12,14", "--voxel", "0.25,0.25,0.25", "--diameters", "2,3.2", "--phi", "0.5", "--seed", "4")
    stack, truth = rims.render(box=(12, 12, 14), voxel=(0.25, 0.25, 0.25), diameters=(2, 3.2), phi=0.5, seed=4)
    rims.write_stack(tmp_path / "py.tif", stack, (0.25, 0.25, 0.25), bits=8)
    rims.write_positions(truth, tmp_path / "truth.csv")
    assert (tmp_path / "py.tif").read_bytes() == (tmp_path / "cli" / "stack.tif").read_bytes()
    assert (tmp_path / "truth.csv").read_bytes() == (tmp_path / "cli" / "truth.csv").read_bytes()


def test_read_stack_budget_and_channel_give_the_cli_message():
    r = run_cli("inspect", STACK, "--memory-gb", "0.0001", ok=False)
    with pytest.raises(ValueError, match="--memory-gb") as e:
        rims.read_stack(STACK, memory_gb=0.0001)
    assert str(e.value) in r.stderr
    with pytest.raises(ValueError, match=r"--channel 2 asked for, but the stack has 1 channel\(s\)"):
        rims.read_stack(STACK, channel=2)
    with pytest.raises(ValueError, match=r"memory_gb: must be > 0 \(got 0\)"):
        rims.read_stack(STACK, memory_gb=0)
    data, voxel = rims.read_stack(STACK, channel=1)
    assert data.ndim == 3 and len(voxel) == 3


def test_locate_in_parts_from_a_path_gives_the_cli_bytes(tmp_path):
    cli_out = tmp_path / "cli.csv"
    run_cli("locate", STACK, "--diameters", DIAMETERS, "--part-slices", 40, "--part-overlap", 1, "--out", cli_out)
    df = rims.locate(STACK, diameters=(2, 4), part_slices=40, part_overlap=1)
    assert df.attrs["rims"]["parts"]["parts"] == 2
    out = tmp_path / "py.csv"
    rims.write_positions(df, out)
    assert out.read_bytes() == cli_out.read_bytes()
    stack, voxel = rims.read_stack(STACK)
    with pytest.raises(ValueError, match="part_slices: parts are read from a stack file"):
        rims.locate(stack, voxel=voxel, diameters=(2, 4), part_slices=40)
