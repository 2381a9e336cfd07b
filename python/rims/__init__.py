"""rims for notebooks: sphere centres, tracks and segregation physics from refractive-index-matched
laser-sheet scans, over the same Rust library as the ``rims`` command line.

Every function mirrors a stage of the command line and takes its settings as keyword arguments with
the library's defaults (``rims.defaults("locate")`` lists them); they are checked by the library, so
a bad value raises ``ValueError`` with the command line's message (``max_chi2: must be > 0 (got
-1)``) and a file that cannot be read raises ``OSError``.

Conventions (CONVENTIONS.md): a stack is indexed ``(slices, rows, columns)`` = ``(y, z, x)``; row 0
is the top of the image; positions are in mm with ``z`` the height above the bottom of the imaged
volume; tables have the columns ``frame, [particle,] x, y, z, diameter, species[, residual,
uncertainty]`` with ``species`` ``"small"`` or ``"large"``.

Heavy calls release the GIL and run on Rust threads (rayon); Ctrl-C interrupts them.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import pandas as pd

from . import _rims


class RimsWarning(UserWarning):
    """Something in a result the user should act on (the CLI's ``rims: warning:`` lines)."""


__version__ = _rims.__version__

__all__ = [
    "read_stack",
    "write_stack",
    "render",
    "locate",
    "link",
    "profile",
    "stats",
    "solve",
    "fit",
    "run",
    "defaults",
    "read_positions",
    "write_positions",
    "read_profiles",
    "write_profiles",
    "RimsWarning",
]

PathLike = Union[str, "os.PathLike[str]"]

_SPECIES = np.array(["small", "large"], dtype=object)


def _kwargs(settings: Dict[str, Any]) -> str:
    return json.dumps(settings)


def _frame(cols: Dict[str, np.ndarray]) -> pd.DataFrame:
    """Columns from the library as a DataFrame in CONVENTIONS order."""
    df = pd.DataFrame({k: v for k, v in cols.items()})
    if "species" in df:
        df["species"] = _SPECIES[df["species"].to_numpy()]
    if "particle" in df:
        p = df["particle"]
        if (p < 0).any():
            df["particle"] = pd.array(np.where(p < 0, None, p), dtype="Int64")
    return df


def _columns(df: pd.DataFrame, diameter: Optional[float] = None) -> Dict[str, np.ndarray]:
    """A DataFrame (rims's, or trackpy's own) as the library's columns.

    trackpy tables have no ``diameter`` or ``species``: give ``diameter`` (mm) and every row is one
    small-species sphere of that size; a 2D table (no ``z``) gets ``z = 0``.
    """
    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"expected a pandas DataFrame, got {type(df).__name__}")
    for c in ("frame", "x", "y"):
        if c not in df:
            raise ValueError(f"missing column `{c}`")
    n = len(df)
    cols: Dict[str, np.ndarray] = {
        "frame": df["frame"].to_numpy(dtype=np.int64),
        "x": df["x"].to_numpy(dtype=np.float64),
        "y": df["y"].to_numpy(dtype=np.float64),
        "z": df["z"].to_numpy(dtype=np.float64) if "z" in df else np.zeros(n),
    }
    if "diameter" in df:
        cols["diameter"] = df["diameter"].to_numpy(dtype=np.float64)
    elif diameter is not None:
        cols["diameter"] = np.full(n, float(diameter))
    else:
        raise ValueError("missing column `diameter`: give diameter= (mm) for a table without one (trackpy's)")
    if "species" in df:
        s = df["species"]
        if s.dtype.kind in "iu":
            codes = s.to_numpy(dtype=np.int8)
        else:
            text = s.astype(str).str.strip().str.lower()
            bad = ~text.isin(["small", "large"])
            if bad.any():
                raise ValueError(f"row {int(np.argmax(bad.to_numpy())) + 1}: species {s[bad].iloc[0]!r} (small or large)")
            codes = np.where(text == "large", 1, 0).astype(np.int8)
        cols["species"] = codes
    else:
        cols["species"] = np.zeros(n, dtype=np.int8)
    if "particle" in df:
        p = pd.to_numeric(df["particle"], errors="coerce")
        cols["particle"] = p.fillna(-1).to_numpy(dtype=np.int64)
    for c in ("residual", "uncertainty"):
        if c in df:
            cols[c] = pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=np.float64)
    return cols


def _profile_columns(df: pd.DataFrame) -> Dict[str, np.ndarray]:
    for c in ("frame", "z", "phi"):
        if c not in df:
            raise ValueError(f"missing column `{c}`")
    cols = {
        "frame": df["frame"].to_numpy(dtype=np.int64),
        "z": df["z"].to_numpy(dtype=np.float64),
        "phi": pd.to_numeric(df["phi"], errors="coerce").to_numpy(dtype=np.float64),
    }
    for c in ("nu_small", "nu_large"):
        if c in df:
            cols[c] = pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=np.float64)
    return cols


def _triple(v: Sequence[float], name: str) -> Tuple[float, float, float]:
    t = tuple(float(x) for x in v)
    if len(t) != 3:
        raise ValueError(f"{name}: expected 3 values, got {len(t)}")
    return t  # type: ignore[return-value]


def _pair(v: Union[float, Sequence[float]], name: str) -> Tuple[float, float]:
    if np.isscalar(v):
        return (float(v), float(v))  # type: ignore[arg-type]
    t = tuple(float(x) for x in v)  # type: ignore[union-attr]
    if len(t) != 2:
        raise ValueError(f"{name}: expected (small, large), got {len(t)} values")
    return t  # type: ignore[return-value]


def defaults(stage: str, **settings: Any) -> Dict[str, Any]:
    """The library's settings of ``stage`` ("locate", "preprocess", "link", "profile", "stats",
    "fit") with ``settings`` applied: what a call would use."""
    return json.loads(_rims.settings_for(stage, _kwargs(settings)))


def read_stack(
    path: PathLike,
    voxel: Optional[Sequence[float]] = None,
    channel: Optional[int] = None,
    memory_gb: Optional[float] = None,
) -> Tuple[np.ndarray, Tuple[float, float, float]]:
    """Read a stack (multi-page TIFF or folder of slices).

    Returns the intensities as float32 ``(slices, rows, columns)`` and the voxel size ``(dx, dy,
    dz)`` in mm (``voxel`` overrides the size recorded by rims, ImageJ/Fiji or an OME-TIFF writer).
    ``channel`` (from 1) picks one channel of a multi-channel hyperstack, which is refused without
    it; a stack whose grey levels would need more than ``memory_gb`` GiB (default: three quarters of
    the machine's memory) is refused before anything is allocated.
    """
    return _rims.read_stack(
        os.fspath(path), None if voxel is None else _triple(voxel, "voxel"), channel, memory_gb
    )


def write_stack(path: PathLike, stack: np.ndarray, voxel: Sequence[float], bits: int = 16) -> None:
    """Write a stack ``(slices, rows, columns)`` as a multi-page TIFF with its voxel size."""
    _rims.write_stack(os.fspath(path), np.ascontiguousarray(stack, dtype=np.float32), _triple(voxel, "voxel"), bits)


def render(
    box: Sequence[float],
    voxel: Sequence[float],
    diameters: Union[float, Sequence[float]],
    phi: float,
    seed: int = 0,
    clean: bool = False,
    cnr: Optional[float] = None,
    mixed: bool = False,
) -> Tuple[np.ndarray, pd.DataFrame]:
    """Render a synthetic scan of a packing in ``box`` (LX, LY, LZ mm): small share ``phi`` of the
    solid volume, layered (large at the bottom) unless ``mixed``, drawn with the realistic imaging
    effects of ``rims render`` (``clean=True``: none). Returns the float32 stack and the truth."""
    stack, truth = _rims.render(_triple(box, "box"), _triple(voxel, "voxel"), _pair(diameters, "diameters"), float(phi), int(seed), bool(clean), cnr, bool(mixed))
    return stack, _frame(truth)


def locate(
    stack: Union[np.ndarray, PathLike],
    voxel: Optional[Sequence[float]] = None,
    diameters: Union[float, Sequence[float]] = (4.0, 8.0),
    frame: int = 0,
    progress: bool = False,
    **settings: Any,
) -> pd.DataFrame:
    """Locate the sphere centres of one stack: a path (TIFF or folder of slices) or an array
    ``(slices, rows, columns)`` of uint8, uint16, float32 or float64 with its ``voxel`` size.

    ``settings`` are locate's and the preprocessing's keys (``max_chi2``, ``iterations``,
    ``polarity="dark"``, …; see ``rims.defaults("locate")``). The table's ``attrs["rims"]`` holds
    what the locator measured (PSF widths, fitted diameters, CNR, warnings).
    """
    if isinstance(stack, np.ndarray):
        if stack.ndim != 3:
            raise ValueError(f"stack: expected 3 axes (slices, rows, columns), got {stack.ndim}")
        source: Any = stack if stack.flags.c_contiguous else np.ascontiguousarray(stack)
    else:
        source = os.fspath(stack)
    v = None if voxel is None else _triple(voxel, "voxel")
    cols, meta = _rims.locate(source, v, _pair(diameters, "diameters"), int(frame), _kwargs(settings), bool(progress))
    df = _frame(cols)
    df.attrs["rims"] = json.loads(meta)
    return df


def link(df: pd.DataFrame, progress: bool = False, diameter: Optional[float] = None, **settings: Any) -> pd.DataFrame:
    """Link positions into tracks: a copy of ``df`` with a ``particle`` column (rows in the input's
    order). Works on trackpy's own tables too (give ``diameter`` in the table's length unit, or
    ``search_radius``). ``settings``: ``search_radius``, ``memory``, ``predict``, ``drift``,
    ``method``, ``learn``, ``coverage``, … (``rims.defaults("link")``). By default the motion model
    (per-axis step widths, search radius, drift, gap closing) is measured from the data first; a
    value given overrides it. ``attrs["rims"]`` holds the link statistics, the learned model
    (``learned``) and the expected wrong links (overall and per pair of cycles, ``pairs``)."""
    if diameter is None and "diameter" not in df and "search_radius" in settings:
        # The diameter only sets the default radius, and a radius is given.
        diameter = float(settings["search_radius"]) / 0.6
    cols = _columns(df, diameter)
    order = np.argsort(cols["frame"], kind="stable")
    if (np.diff(cols["frame"]) < 0).any():
        cols = {k: v[order] for k, v in cols.items()}
    else:
        order = None
    tracks, report = _rims.link(cols, _kwargs(settings), bool(progress))
    out = df.copy()
    particle = tracks["particle"]
    if order is not None:
        back = np.empty_like(particle)
        back[order] = particle
        particle = back
    out["particle"] = particle
    out.attrs["rims"] = json.loads(report)
    return out


def profile(df: pd.DataFrame, box: Sequence[float], bin: Optional[float] = None, **settings: Any) -> pd.DataFrame:
    """Volume-fraction profiles φ(z) of each frame: columns ``frame, z, phi, nu_small, nu_large``.
    ``bin`` (mm) that does not divide the box height becomes the nearest equal bins (said in
    ``attrs["rims"]["note"]``); default: the smallest diameter. ``settings``: ``kernel``, ``width``."""
    if bin is not None:
        settings["bin"] = bin
    cols, note = _rims.profile(_columns(df), _triple(box, "box"), _kwargs(settings))
    out = _frame(cols)
    out.attrs["rims"] = json.loads(note)
    return out


def stats(tracks: pd.DataFrame, box: Sequence[float], bin: Optional[float] = None, progress: bool = False, kernel: str = "slab", width: Optional[float] = None, **settings: Any) -> Dict[str, Any]:
    """Every statistic of a tracks table, as ``rims stats`` computes them: a dict of DataFrames named
    after the CLI's CSVs (``com``, ``segregation_time``, ``displacements``, ``mean_dz_phi``,
    ``dz_given_phi``, ``rmsd``, ``rmsd_fit``, ``neighbour_rmsd``, ``profiles``) plus ``warnings``
    and ``notes``, and ``summary`` (the pipeline's record of the stage: ``t_s``, ``final_com``, the
    fits, the profile bin ``bin_mm``, …). ``settings``: ``tolerance``, ``phi_bins``, ``bootstrap``, … (``rims.defaults("stats")``)."""
    prof: Dict[str, Any] = {"kernel": kernel}
    if bin is not None:
        prof["bin"] = bin
    if width is not None:
        prof["width"] = width
    with tempfile.TemporaryDirectory(prefix="rims-stats-") as folder:
        report = json.loads(_rims.stats(_columns(tracks), _triple(box, "box"), folder, _kwargs(prof), _kwargs(settings), bool(progress)))
        out: Dict[str, Any] = {}
        for name in sorted(os.listdir(folder)):
            if name.endswith(".csv"):
                path = os.path.join(folder, name)
                out[name[:-4]] = pd.read_csv(path) if os.path.getsize(path) > 0 else pd.DataFrame()
    out["warnings"] = report["warnings"]
    out["notes"] = report["notes"]
    out["summary"] = report
    return out


def solve(flux: str, sr: float, dr: float, phi: float, height: float, cycles: int, kappa: Optional[float] = None, theta_max: Optional[float] = None, amplitude: Optional[float] = None, normalisation: str = "amplitude", cells: int = 200) -> pd.DataFrame:
    """Solve the segregation equation from the layered start (as ``rims solve``): profiles with
    heights in the unit of ``height``, one frame per cycle from 0 to ``cycles``."""
    return _frame(_rims.solve(flux, float(sr), float(dr), float(phi), float(height), int(cycles), kappa, theta_max, amplitude, normalisation, int(cells)))


def fit(profiles: pd.DataFrame, flux: str = "auto", diameters: Optional[Sequence[float]] = None, progress: bool = False, mean_dz: Optional[pd.DataFrame] = None, **settings: Any) -> Dict[str, Any]:
    """Fit S_r, D_r (and κ) to a profiles table: the dict of ``rims fit --json`` (``model, sr,
    sr_sigma, dr, dr_sigma, kappa, kappa_sigma, rss, n, aic, bic, undetermined, error_model,
    initial, candidates``). ``flux``: "quadratic", "cubic" or "auto"; ``diameters`` gives the default wall
    margin 1.5 d_l and the sphere volumes of the counting noise;
    ``mean_dz``: the ``mean_dz_phi`` table of :func:`stats` (as ``--mean-dz``), for a second estimate
    of S_r from the displacement statistics under ``drift``; ``settings``: ``theta_max``,
    ``amplitude``, ``fill_height``, ``wall_margin``, ``noise`` ("counts" or "constant"),
    ``initial`` ("auto", the default: a sharp layered start where the first frame is one binned,
    else the measured bins; "measured"; "layered"),
    ``error_bars`` ("bootstrap", the default, or "sandwich"), ``cross_section`` (the profiles'
    LX·LY in the unit of z², which with ``diameters`` the bootstrap needs), ``bootstrap_replicates``,
    ``bootstrap_seed``, …"""
    settings["model"] = flux
    d = None if diameters is None else _pair(diameters, "diameters")
    bins = None
    if mean_dz is not None:
        for c in ("species", "phi_mean", "dz_mean", "dz_sem"):
            if c not in mean_dz:
                raise ValueError(f"mean_dz: missing column `{c}`")
        sp = mean_dz["species"].astype(str)
        if not sp.isin(["small", "large"]).all():
            raise ValueError("mean_dz: species must be small or large")
        bins = {
            "species": (sp == "large").to_numpy(dtype=np.int8),
            "phi_mean": mean_dz["phi_mean"].to_numpy(dtype=np.float64),
            "dz_mean": mean_dz["dz_mean"].to_numpy(dtype=np.float64),
            "dz_sem": pd.to_numeric(mean_dz["dz_sem"], errors="coerce").to_numpy(dtype=np.float64),
        }
    out = json.loads(_rims.fit(_profile_columns(profiles), _kwargs(settings), d, bool(progress), bins))
    why = (out.get("error_model") or {}).get("bootstrap_skipped")
    if why:
        # As `rims fit` warns: the bars are then the sandwich's alone.
        warnings.warn(
            f"no bootstrap of the dynamics ({why}): the sigmas are the sandwich's, which on synthetic truth were "
            "2.3x narrower than the seeds' scatter of S_r (give diameters= and cross_section=, or "
            "error_bars=\"sandwich\" to silence this)",
            RimsWarning,
            stacklevel=2,
        )
    return out


def run(pipeline: PathLike, out: Optional[PathLike] = None, force: bool = False, progress: bool = False) -> Dict[str, Any]:
    """Run a pipeline file, as ``rims run``: returns the run's summary (cycles located, stages,
    warnings, timings); the results are in the output folder."""
    return json.loads(_rims.run(os.fspath(pipeline), None if out is None else os.fspath(out), bool(force), bool(progress)))


def read_positions(path: PathLike) -> pd.DataFrame:
    """Read a positions or tracks CSV with rims's own reader (and its checks)."""
    return _frame(_rims.read_positions(os.fspath(path)))


def write_positions(df: pd.DataFrame, path: PathLike) -> None:
    """Write a positions or tracks table as rims does (atomically, the same bytes as the CLI)."""
    _rims.write_positions(_columns(df), os.fspath(path))


def read_profiles(path: PathLike) -> pd.DataFrame:
    """Read a profiles CSV (``frame, z, phi, nu_small, nu_large``)."""
    return _frame(_rims.read_profiles(os.fspath(path)))


def write_profiles(df: pd.DataFrame, path: PathLike) -> None:
    """Write a profiles table as rims does."""
    _rims.write_profiles(_profile_columns(df), os.fspath(path))
