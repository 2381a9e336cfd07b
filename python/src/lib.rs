//! `rims._rims`: the native half of the Python package. Each function is one call into the same
//! library the command line uses, with the same settings types (keyword arguments arrive as a JSON
//! object and are read by the stage's own serde type, so unknown keys and bad values get the
//! library's messages) and the same table readers and writers. Tables cross as dicts of numpy
//! columns; `rims/__init__.py` turns them into pandas DataFrames.
//!
//! Heavy calls run on a worker thread with the GIL released; the calling thread polls for Ctrl-C
//! every 50 ms, so an interrupt returns at once (the worker finishes in the background and its
//! result is dropped). A panic in the worker becomes a `RuntimeError`, never a crash.

use indicatif::{ProgressBar, ProgressStyle};
use ndarray::Array3;
use numpy::{IntoPyArray, PyArray1, PyArray3, PyReadonlyArray1, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rims::fields::ProfileParams;
use rims::geometry::{BoxMm, VoxelSize};
use rims::link::LinkParams;
use rims::locate::{LocateSettings, Locator};
use rims::preprocess::PreprocessSettings;
use rims::stats::{StatsParams, StatsSettings};
use rims::table::{Particle, Positions, ProfileRow, Profiles, Species};
use rims::theory::fit::FitParams;
use rims::volume::Volume;
use serde_json::{Map, Value};
use std::path::PathBuf;
use std::sync::mpsc::{RecvTimeoutError, channel};
use std::time::Duration;

/// A library error as Python sees it: the command line's one-line message (the error and its causes, each once,
/// joined by `: `), and whether it is the operating system's (`OSError`: a cause is an I/O error or
/// the file is missing) or the input's (`ValueError`).
struct Failure {
    os: bool,
    message: String,
}

impl Failure {
    fn of(e: &(dyn std::error::Error + 'static)) -> Self {
        let mut message = e.to_string();
        let mut os = is_os(e);
        let mut src = e.source();
        while let Some(s) = src {
            os |= is_os(s);
            let t = s.to_string();
            if !message.contains(&t) {
                message.push_str(": ");
                message.push_str(&t);
            }
            src = s.source();
        }
        Self { os, message }
    }

    fn into_py(self) -> PyErr {
        if self.os { PyOSError::new_err(self.message) } else { PyValueError::new_err(self.message) }
    }
}

fn is_os(e: &(dyn std::error::Error + 'static)) -> bool {
    e.is::<std::io::Error>()
        || matches!(
            e.downcast_ref::<rims::io::stack::StackError>(),
            Some(rims::io::stack::StackError::Missing { .. })
        )
}

fn py_err<E: std::error::Error + 'static>(e: E) -> PyErr {
    Failure::of(&e).into_py()
}

fn fail<E: std::error::Error + 'static>(e: E) -> Failure {
    Failure::of(&e)
}

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// Run `work` off the GIL on a worker thread, answering Ctrl-C while it runs.
fn interruptible<T: Send + 'static>(
    py: Python<'_>,
    work: impl FnOnce() -> T + Send + 'static,
) -> PyResult<T> {
    let (tx, rx) = channel();
    std::thread::spawn(move || {
        let _ = tx.send(work());
    });
    py.detach(move || {
        loop {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(v) => return Ok(v),
                Err(RecvTimeoutError::Timeout) => Python::attach(|py| py.check_signals())?,
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(PyRuntimeError::new_err(
                        "rims: the computation failed unexpectedly (a bug: please report it)",
                    ));
                }
            }
        }
    })
}

/// Progress drawn through Python's own `sys.stderr`, one line rewritten with `\r`: what a Jupyter
/// notebook shows (its stderr is a Python object, not the process's file 2, and it is no terminal,
/// so indicatif's own stderr target would stay hidden), and what a terminal shows too.
#[derive(Debug, Default)]
struct PyStderr {
    line: std::sync::Mutex<String>,
}

impl indicatif::TermLike for PyStderr {
    fn width(&self) -> u16 {
        100
    }
    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        self.write_str(s)
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        if let Ok(mut l) = self.line.lock() {
            l.push_str(s);
        }
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        let text = match self.line.lock() {
            Ok(mut l) => std::mem::take(&mut *l),
            Err(_) => return Ok(()),
        };
        if text.is_empty() {
            return Ok(());
        }
        Python::attach(|py| {
            if let Ok(err) = py.import("sys").and_then(|sys| sys.getattr("stderr")) {
                let _ = err.call_method1("write", (format!("\r{}", text.trim_end()),));
                let _ = err.call_method0("flush");
            }
        });
        Ok(())
    }
}

/// End a bar drawn by [`PyStderr`]: the last state stays, the next output starts on a new line.
fn done(b: &ProgressBar) {
    if b.is_hidden() {
        return;
    }
    b.finish();
    Python::attach(|py| {
        if let Ok(err) = py.import("sys").and_then(|sys| sys.getattr("stderr")) {
            let _ = err.call_method1("write", ("\n",));
        }
    });
}

fn bar(progress: bool, len: u64, what: &str) -> ProgressBar {
    if !progress {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::with_draw_target(
        Some(len),
        indicatif::ProgressDrawTarget::term_like_with_hz(Box::new(PyStderr::default()), 5),
    );
    if let Ok(style) = ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} {per_sec} eta {eta}") {
        b.set_style(style.progress_chars("=> "));
    }
    b.set_message(what.to_string());
    b
}

/// Keyword arguments (a JSON object) as one stage's settings type: its `Default` for what is not
/// given, unknown keys refused by the type itself.
fn settings<T: serde::de::DeserializeOwned>(stage: &str, json: &str) -> PyResult<T> {
    serde_json::from_str(json).map_err(|e| {
        // serde_json names no key for a bad value: find the keyword at fault by reading each alone.
        let key = serde_json::from_str::<Map<String, Value>>(json).ok().and_then(|m| {
            m.into_iter().find_map(|(k, v)| {
                let one = Value::Object(Map::from_iter([(k.clone(), v)]));
                serde_json::from_value::<T>(one)
                    .err()
                    .map(|e| format!("{k}: {}", strip_position(&e.to_string())))
            })
        });
        value_err(key.unwrap_or_else(|| format!("{stage}: {}", strip_position(&e.to_string()))))
    })
}

/// serde_json's "at line 1 column 13" points into JSON the user never wrote.
fn strip_position(msg: &str) -> String {
    match msg.rfind(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.to_string(),
    }
}

fn voxel_of(v: [f64; 3]) -> PyResult<VoxelSize> {
    VoxelSize::new(v[0], v[1], v[2]).map_err(py_err)
}

fn box_of(b: [f64; 3]) -> PyResult<BoxMm> {
    BoxMm::new(b[0], b[1], b[2]).map_err(py_err)
}

// ------------------------------------------------------------------ tables

fn col<'py, T: numpy::Element>(
    d: &Bound<'py, PyDict>,
    name: &str,
) -> PyResult<Option<PyReadonlyArray1<'py, T>>> {
    match d.get_item(name)? {
        Some(v) => Ok(Some(v.extract().map_err(|_| value_err(format!("column `{name}`: wrong type")))?)),
        None => Ok(None),
    }
}

fn need<'py, T: numpy::Element>(d: &Bound<'py, PyDict>, name: &str) -> PyResult<PyReadonlyArray1<'py, T>> {
    col(d, name)?.ok_or_else(|| value_err(format!("missing column `{name}`")))
}

/// The species of table row `i` (0-based) from its int8 code: 0 small, 1 large.
fn species_of_code(code: i8, i: usize) -> PyResult<Species> {
    match code {
        0 => Ok(Species::Small),
        1 => Ok(Species::Large),
        s => Err(value_err(format!("row {}: species code {s} (0 small, 1 large)", i + 1))),
    }
}

/// A positions table from columns: `frame` (int64), `x, y, z, diameter` (float64, mm), `species`
/// (int8: 0 small, 1 large), optional `particle` (int64, −1 for none), `residual`, `uncertainty`
/// (float64, NaN for none).
fn positions_of(d: &Bound<'_, PyDict>) -> PyResult<Positions> {
    let frame = need::<i64>(d, "frame")?;
    let (x, y, z) = (need::<f64>(d, "x")?, need::<f64>(d, "y")?, need::<f64>(d, "z")?);
    let diameter = need::<f64>(d, "diameter")?;
    let species = need::<i8>(d, "species")?;
    let particle = col::<i64>(d, "particle")?;
    let residual = col::<f64>(d, "residual")?;
    let uncertainty = col::<f64>(d, "uncertainty")?;
    let n = frame.len();
    let lens = [x.len(), y.len(), z.len(), diameter.len(), species.len()];
    if lens.iter().any(|&l| l != n) {
        return Err(value_err("columns differ in length"));
    }
    let (frame, x, y, z, diameter, species) = (
        frame.as_slice()?,
        x.as_slice()?,
        y.as_slice()?,
        z.as_slice()?,
        diameter.as_slice()?,
        species.as_slice()?,
    );
    let opt_f = |c: &Option<PyReadonlyArray1<f64>>, i: usize| {
        c.as_ref().and_then(|a| a.get(i).copied()).filter(|v| !v.is_nan())
    };
    let mut rows = Vec::with_capacity(n);
    for i in 0..n {
        let f = u32::try_from(frame[i])
            .map_err(|_| value_err(format!("row {}: frame {} is not a cycle number ≥ 0", i + 1, frame[i])))?;
        let sp = species_of_code(species[i], i)?;
        let mut p = Particle::new(f, [x[i], y[i], z[i]], diameter[i], sp);
        p.particle = match particle.as_ref().and_then(|a| a.get(i).copied()) {
            Some(id) if id >= 0 => Some(id as u64),
            _ => None,
        };
        p.residual = opt_f(&residual, i);
        p.uncertainty = opt_f(&uncertainty, i);
        rows.push(p);
    }
    Ok(Positions::new(rows))
}

fn columns_of<'py>(py: Python<'py>, t: &Positions) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let r = &t.rows;
    d.set_item("frame", PyArray1::from_iter(py, r.iter().map(|p| i64::from(p.frame))))?;
    if r.iter().any(|p| p.particle.is_some()) {
        d.set_item(
            "particle",
            PyArray1::from_iter(py, r.iter().map(|p| p.particle.map_or(-1, |v| v as i64))),
        )?;
    }
    d.set_item("x", PyArray1::from_iter(py, r.iter().map(|p| p.x)))?;
    d.set_item("y", PyArray1::from_iter(py, r.iter().map(|p| p.y)))?;
    d.set_item("z", PyArray1::from_iter(py, r.iter().map(|p| p.z)))?;
    d.set_item("diameter", PyArray1::from_iter(py, r.iter().map(|p| p.diameter)))?;
    d.set_item("species", PyArray1::from_iter(py, r.iter().map(|p| p.species.index() as i8)))?;
    if r.iter().any(|p| p.residual.is_some() || p.uncertainty.is_some()) {
        d.set_item("residual", PyArray1::from_iter(py, r.iter().map(|p| p.residual.unwrap_or(f64::NAN))))?;
        d.set_item(
            "uncertainty",
            PyArray1::from_iter(py, r.iter().map(|p| p.uncertainty.unwrap_or(f64::NAN))),
        )?;
    }
    Ok(d)
}

/// `rims stats`'s ⟨Δz⟩(φ) table from columns: `species` (int8: 0 small, 1 large), `phi_mean`,
/// `dz_mean`, `dz_sem` (float64, NaN for none).
fn mean_dz_of(d: &Bound<'_, PyDict>) -> PyResult<Vec<(Species, f64, f64, Option<f64>)>> {
    let species = need::<i8>(d, "species")?;
    let (phi, dz, sem) = (need::<f64>(d, "phi_mean")?, need::<f64>(d, "dz_mean")?, need::<f64>(d, "dz_sem")?);
    let n = species.len();
    if phi.len() != n || dz.len() != n || sem.len() != n {
        return Err(value_err("columns differ in length"));
    }
    let (species, phi, dz, sem) = (species.as_slice()?, phi.as_slice()?, dz.as_slice()?, sem.as_slice()?);
    (0..n)
        .map(|i| Ok((species_of_code(species[i], i)?, phi[i], dz[i], Some(sem[i]).filter(|v| !v.is_nan()))))
        .collect()
}

fn profiles_of(d: &Bound<'_, PyDict>) -> PyResult<Profiles> {
    let frame = need::<i64>(d, "frame")?;
    let z = need::<f64>(d, "z")?;
    let phi = need::<f64>(d, "phi")?;
    let (ns, nl) = (col::<f64>(d, "nu_small")?, col::<f64>(d, "nu_large")?);
    let n = frame.len();
    if z.len() != n || phi.len() != n {
        return Err(value_err("columns differ in length"));
    }
    let opt = |c: &Option<PyReadonlyArray1<f64>>, i: usize| {
        c.as_ref().and_then(|a| a.get(i).copied()).filter(|v| !v.is_nan())
    };
    let mut rows = Vec::with_capacity(n);
    for i in 0..n {
        let f = *frame.get(i).unwrap_or(&0);
        rows.push(ProfileRow {
            frame: u32::try_from(f)
                .map_err(|_| value_err(format!("row {}: frame {f} is not a cycle number ≥ 0", i + 1)))?,
            z: *z.get(i).unwrap_or(&f64::NAN),
            phi: phi.get(i).copied().filter(|v| !v.is_nan()),
            nu_small: opt(&ns, i),
            nu_large: opt(&nl, i),
        });
    }
    Ok(Profiles::new(rows))
}

fn profile_columns<'py>(py: Python<'py>, t: &Profiles) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let r = &t.rows;
    let nan = |v: Option<f64>| v.unwrap_or(f64::NAN);
    d.set_item("frame", PyArray1::from_iter(py, r.iter().map(|p| i64::from(p.frame))))?;
    d.set_item("z", PyArray1::from_iter(py, r.iter().map(|p| p.z)))?;
    d.set_item("phi", PyArray1::from_iter(py, r.iter().map(|p| nan(p.phi))))?;
    d.set_item("nu_small", PyArray1::from_iter(py, r.iter().map(|p| nan(p.nu_small))))?;
    d.set_item("nu_large", PyArray1::from_iter(py, r.iter().map(|p| nan(p.nu_large))))?;
    Ok(d)
}

// ------------------------------------------------------------------ stacks

/// Read a stack (multi-page TIFF or folder of slices): intensities `(slices, rows, columns)` as
/// float32 and the voxel size `(dx, dy, dz)` in mm (given, or from rims, ImageJ or OME metadata).
/// `channel` (from 1) picks one channel of a multi-channel hyperstack; `memory_gb` bounds the
/// memory the grey levels may take.
#[pyfunction]
#[pyo3(signature = (path, voxel=None, channel=None, memory_gb=None))]
fn read_stack<'py>(
    py: Python<'py>,
    path: PathBuf,
    voxel: Option<[f64; 3]>,
    channel: Option<usize>,
    memory_gb: Option<f64>,
) -> PyResult<(Bound<'py, PyArray3<f32>>, (f64, f64, f64))> {
    let voxel = voxel.map(voxel_of).transpose()?;
    let opts = rims::io::stack::ReadOptions::new(memory_gb, channel).map_err(|e| value_err(e.to_string()))?;
    let v = interruptible(py, move || rims::io::stack::read_volume_with(&path, voxel, &opts))?
        .map_err(py_err)?;
    let [dx, dy, dz] = v.voxel.xyz();
    Ok((v.data.into_pyarray(py), (dx, dy, dz)))
}

/// Write a stack as a multi-page TIFF (8 or 16 bits, the voxel size recorded), atomically.
#[pyfunction]
#[pyo3(signature = (path, stack, voxel, bits=16))]
fn write_stack(
    py: Python<'_>,
    path: PathBuf,
    stack: PyReadonlyArray3<f32>,
    voxel: [f64; 3],
    bits: u8,
) -> PyResult<()> {
    let depth = match bits {
        8 => rims::io::stack::BitDepth::Eight,
        16 => rims::io::stack::BitDepth::Sixteen,
        b => return Err(value_err(format!("bits must be 8 or 16 (got {b})"))),
    };
    let volume = Volume::new(stack.as_array().to_owned(), voxel_of(voxel)?);
    interruptible(py, move || rims::io::stack::write_tiff(&path, &volume, depth))?.map_err(py_err)
}

/// A numpy stack of any supported dtype as a volume (one conversion to float32, as reading a
/// TIFF does).
fn volume_of(stack: &Bound<'_, PyAny>, voxel: VoxelSize) -> PyResult<Volume> {
    fn conv<'py, T: numpy::Element + Copy>(
        a: &Bound<'py, PyAny>,
        f: impl Fn(T) -> f32,
    ) -> Option<PyResult<Array3<f32>>> {
        let a = a.extract::<PyReadonlyArray3<T>>().ok()?;
        Some(Ok(a.as_array().mapv(f)))
    }
    let data = conv::<u8>(stack, f32::from)
        .or_else(|| conv::<u16>(stack, f32::from))
        .or_else(|| conv::<f32>(stack, |v| v))
        .or_else(|| conv::<f64>(stack, |v| v as f32))
        .unwrap_or_else(|| {
            Err(value_err(
                "stack: expected a 3D array (slices, rows, columns) of uint8, uint16, float32 or float64",
            ))
        })?;
    if data.iter().any(|v| !v.is_finite()) {
        return Err(value_err("stack: holds NaN or infinite values"));
    }
    Ok(Volume::new(data, voxel))
}

// ------------------------------------------------------------------ stages

/// The library's settings of a stage after applying the keyword arguments, validated (what a call
/// would use), as JSON.
#[pyfunction]
#[pyo3(signature = (stage, settings_json="{}"))]
fn settings_for(stage: &str, settings_json: &str) -> PyResult<String> {
    let v = match stage {
        "locate" => serde_json::to_value(split_locate([4.0, 8.0], settings_json)?),
        "preprocess" => serde_json::to_value(settings::<PreprocessSettings>(stage, settings_json)?),
        "link" => serde_json::to_value(settings::<LinkParams>(stage, settings_json)?),
        "profile" => serde_json::to_value(settings::<ProfileParams>(stage, settings_json)?),
        "stats" => serde_json::to_value(settings::<StatsParams>(stage, settings_json)?),
        "fit" => serde_json::to_value(settings::<FitParams>(stage, settings_json)?),
        other => {
            return Err(value_err(format!(
                "unknown stage {other:?} (locate, preprocess, link, profile, stats, fit)"
            )));
        }
    };
    v.map(|v| v.to_string()).map_err(py_err)
}

/// Locate's keyword arguments: its own keys, plus the preprocessing's (`polarity`, `flatten`,
/// `destreak`, `auto_threshold`), which the pipeline file keeps in `[preprocess]`.
fn split_locate(diameters: [f64; 2], json: &str) -> PyResult<LocateSettings> {
    let mut obj: Map<String, Value> = settings("locate", json)?;
    let mut pre = Map::new();
    if let Ok(Value::Object(keys)) = serde_json::to_value(PreprocessSettings::default()) {
        for k in keys.keys() {
            if let Some(v) = obj.remove(k) {
                pre.insert(k.clone(), v);
            }
        }
    }
    let mut s: LocateSettings = settings("locate", &Value::Object(obj).to_string())?;
    s.preprocess = settings("locate", &Value::Object(pre).to_string())?;
    s.diameters = diameters;
    s.validate().map_err(py_err)?;
    Ok(s)
}

/// Locate the spheres of one stack (a path, or an array with its voxel size); returns the positions
/// columns (frame set to `frame`) and, as JSON, what the locator measured (as `positions.csv.json`).
#[pyfunction]
#[pyo3(signature = (stack, voxel, diameters, frame=0, settings_json="{}", progress=false))]
fn locate<'py>(
    py: Python<'py>,
    stack: &Bound<'py, PyAny>,
    voxel: Option<[f64; 3]>,
    diameters: [f64; 2],
    frame: u32,
    settings_json: &str,
    progress: bool,
) -> PyResult<(Bound<'py, PyDict>, String)> {
    let s = split_locate(diameters, settings_json)?;
    let voxel = voxel.map(voxel_of).transpose()?;
    let source: Result<PathBuf, Volume> = match stack.extract::<PathBuf>() {
        Ok(p) => Ok(p),
        Err(_) => {
            Err(volume_of(stack, voxel.ok_or_else(|| value_err("voxel: needed with an array stack"))?)?)
        }
    };
    if source.is_err() && s.part_slices.is_some() {
        return Err(value_err("part_slices: parts are read from a stack file; an array is in memory already"));
    }
    let work = move || -> Result<(Positions, String), Failure> {
        let result = match source {
            Ok(path) => {
                // As `rims locate`: a stack too big for the memory budget is located in parts.
                let read = rims::io::stack::ReadOptions::default().for_locate();
                let shape = rims::io::stack::stack_shape(&path, &read).map_err(fail)?;
                let voxel = voxel
                    .or(shape.voxel)
                    .ok_or_else(|| fail(rims::io::stack::StackError::NoVoxelSize { path: path.clone() }))?;
                match rims::locate::parts::plan(&path, &shape, voxel, &s, &read).map_err(fail)? {
                    Some(plan) => {
                        let b = bar(progress, plan.cores.len() as u64 + 1, "locate in parts");
                        let r = rims::locate::parts::locate_in_parts(&path, voxel, &plan, &s, &read, &b)
                            .map_err(fail)?;
                        done(&b);
                        r
                    }
                    None => {
                        let volume = rims::io::stack::read_volume_with(&path, Some(voxel), &read).map_err(fail)?;
                        let loc = Locator::new(volume.grid(), s).map_err(fail)?;
                        let b = bar(progress, 5, "locate");
                        let r = loc.locate(volume, &b).map_err(fail)?;
                        done(&b);
                        r
                    }
                }
            }
            Err(volume) => {
                let loc = Locator::new(volume.grid(), s).map_err(fail)?;
                let b = bar(progress, 5, "locate");
                let r = loc.locate(volume, &b).map_err(fail)?;
                done(&b);
                r
            }
        };
        let meta = result.report.summary_json(frame);
        let rows = result.particles.into_iter().map(|mut p| {
            p.frame = frame;
            p
        });
        Ok((Positions::new(rows.collect()), meta.to_string()))
    };
    let (table, meta) = interruptible(py, work)?.map_err(Failure::into_py)?;
    Ok((columns_of(py, &table)?, meta))
}

/// Link positions into tracks; returns the tracks columns (`particle` added, rows in the input's
/// order), the link statistics and the warnings, as JSON.
#[pyfunction]
#[pyo3(signature = (table, settings_json="{}", progress=false))]
fn link<'py>(
    py: Python<'py>,
    table: &Bound<'py, PyDict>,
    settings_json: &str,
    progress: bool,
) -> PyResult<(Bound<'py, PyDict>, String)> {
    let params: LinkParams = settings("link", settings_json)?;
    let s = params.validate().map_err(py_err)?;
    let positions = positions_of(table)?;
    let work = move || {
        let b = bar(progress, positions.n_frames().saturating_sub(1) as u64, "link");
        let r = rims::link::link(&positions, &s, &b);
        done(&b);
        r.map_err(fail)
    };
    let linked = interruptible(py, work)?.map_err(Failure::into_py)?;
    let report = serde_json::to_string(&linked.report()).unwrap_or_default();
    Ok((columns_of(py, &linked.tracks)?, report))
}

/// φ(z) profiles per frame in the box `(LX, LY, LZ)` mm; returns the profile columns and, as JSON,
/// the bin used (and the note when the asked bin did not divide the box).
#[pyfunction]
#[pyo3(signature = (table, box_mm, settings_json="{}"))]
fn profile<'py>(
    py: Python<'py>,
    table: &Bound<'py, PyDict>,
    box_mm: [f64; 3],
    settings_json: &str,
) -> PyResult<(Bound<'py, PyDict>, String)> {
    let params: ProfileParams = settings("profile", settings_json)?;
    let positions = positions_of(table)?;
    let s = params.resolve_for_table(box_of(box_mm)?, &positions).map_err(py_err)?;
    let note = serde_json::json!({ "bin_mm": s.bin(), "note": s.bin_note() }).to_string();
    let work = move || rims::fields::profiles(&positions, &s, &ProgressBar::hidden()).map_err(fail);
    let p = interruptible(py, work)?.map_err(Failure::into_py)?;
    Ok((profile_columns(py, &p)?, note))
}

/// Every statistic of a tracks table, written as the CLI's CSVs into `folder` (the Python side reads
/// them back into DataFrames); returns the warnings and notes as JSON.
#[pyfunction]
#[pyo3(signature = (table, box_mm, folder, profile_json="{}", settings_json="{}", progress=false))]
fn stats(
    py: Python<'_>,
    table: &Bound<'_, PyDict>,
    box_mm: [f64; 3],
    folder: PathBuf,
    profile_json: &str,
    settings_json: &str,
    progress: bool,
) -> PyResult<String> {
    let pp: ProfileParams = settings("stats", profile_json)?;
    let sp: StatsParams = settings("stats", settings_json)?;
    let positions = positions_of(table)?;
    if positions.is_empty() {
        return Err(value_err("the table has no rows; nothing to compute"));
    }
    let profile = pp.resolve_for_table(box_of(box_mm)?, &positions).map_err(py_err)?;
    // Checks the statistics' settings too (the library's one validate).
    let s = StatsSettings::new(profile, sp).map_err(py_err)?;
    let work = move || -> Result<String, Failure> {
        let b = bar(progress, positions.n_frames() as u64, "stats");
        let r = rims::stats::compute(&positions, &s, &b).map_err(fail)?;
        done(&b);
        let files = rims::stats::write_report(&folder, &r).map_err(fail)?;
        // The pipeline's record, and the bin the profiles used.
        let mut summary = serde_json::to_value(r.summary(&files)).unwrap_or_default();
        summary["bin_mm"] = s.profile().bin().into();
        summary["bin_note"] = s.profile().bin_note().into();
        Ok(summary.to_string())
    };
    interruptible(py, work)?.map_err(Failure::into_py)
}

/// Fit the segregation equation to profiles; returns the JSON object of `rims fit --json`.
#[pyfunction]
#[pyo3(signature = (table, settings_json="{}", diameters=None, progress=false, mean_dz=None))]
fn fit(
    py: Python<'_>,
    table: &Bound<'_, PyDict>,
    settings_json: &str,
    diameters: Option<[f64; 2]>,
    progress: bool,
    mean_dz: Option<&Bound<'_, PyDict>>,
) -> PyResult<String> {
    let mut p: FitParams = settings("fit", settings_json)?;
    if let Some(d) = diameters {
        p = p.for_diameters(d);
    }
    let iterations = (p.max_iter * p.model.kinds().len()) as u64;
    let s = p.validate().map_err(py_err)?;
    let profiles = profiles_of(table)?;
    let bins = mean_dz.map(mean_dz_of).transpose()?;
    let work = move || {
        let b = bar(progress, iterations, "fit");
        let r = rims::theory::fit::fit_profiles(&profiles, &s, &b);
        done(&b);
        r.map(|r| {
            let drift = bins
                .as_ref()
                .and_then(|bins| rims::theory::fit::drift_estimate(bins, r.best().flux, r.amplitude));
            rims::theory::fit::report_json(r.best(), &r.fits, drift.as_ref()).to_string()
        })
        .map_err(fail)
    };
    interruptible(py, work)?.map_err(Failure::into_py)
}

/// Solve the segregation equation from the layered start (small on top); returns profile columns
/// (heights in the unit of `height`, one frame per cycle from 0 to `cycles`).
#[pyfunction]
#[pyo3(signature = (flux, sr, dr, phi, height, cycles, kappa=None, theta_max=None, amplitude=None, normalisation="amplitude", cells=200))]
#[allow(clippy::too_many_arguments)]
fn solve<'py>(
    py: Python<'py>,
    flux: &str,
    sr: f64,
    dr: f64,
    phi: f64,
    height: f64,
    cycles: u32,
    kappa: Option<f64>,
    theta_max: Option<f64>,
    amplitude: Option<f64>,
    normalisation: &str,
    cells: usize,
) -> PyResult<Bound<'py, PyDict>> {
    use rims::theory::{Flux, FluxKind, Normalisation, SolveParams};
    let kind: FluxKind = flux.parse().map_err(value_err)?;
    let norm: Normalisation = normalisation.parse().map_err(value_err)?;
    let f = match kind {
        FluxKind::Quadratic => Flux::quadratic(),
        FluxKind::Cubic => {
            Flux::new(kind, kappa.ok_or_else(|| value_err("kappa: needed for the cubic flux"))?, norm)
                .map_err(py_err)?
        }
    };
    let mut fp = FitParams { fill_height: Some(height), amplitude, ..FitParams::default() };
    if let Some(t) = theta_max {
        fp.theta_max = t;
    }
    let a = fp.validate().map_err(py_err)?.params().amplitude_for(height);
    let mut sp = SolveParams::new(f, sr, dr, height / a, phi, cycles);
    sp.cells = cells;
    let s = sp.validate().map_err(py_err)?;
    let sol = interruptible(py, move || rims::theory::solve(&s, &ProgressBar::hidden()))?;
    profile_columns(py, &sol.table(a))
}

/// Render a synthetic scan: a packing of the two sizes in the box, drawn with the realistic imaging
/// effects (or clean); returns the stack `(slices, rows, columns)` float32 and the truth columns.
#[pyfunction]
#[pyo3(signature = (box_mm, voxel, diameters, phi, seed=0, clean=false, cnr=None, mixed=false))]
#[allow(clippy::too_many_arguments)]
fn render<'py>(
    py: Python<'py>,
    box_mm: [f64; 3],
    voxel: [f64; 3],
    diameters: [f64; 2],
    phi: f64,
    seed: u64,
    clean: bool,
    cnr: Option<f64>,
    mixed: bool,
) -> PyResult<(Bound<'py, PyArray3<f32>>, Bound<'py, PyDict>)> {
    use rims::synth::{Effects, PackSettings, SceneSettings};
    let mut packing = PackSettings::new(box_of(box_mm)?, diameters[0], diameters[1], phi);
    packing.mixed = mixed;
    let mut effects = if clean { Effects::clean() } else { Effects::realistic() };
    if let Some(c) = cnr {
        effects = effects.with_cnr(c);
    }
    let scene = SceneSettings { seed, voxel: voxel_of(voxel)?, packing, effects };
    let made = interruptible(py, move || rims::synth::make_scene(&scene, &ProgressBar::hidden()))?
        .map_err(py_err)?;
    let truth = rims::synth::positions(&made.packing.spheres, 0);
    Ok((made.volume.data.into_pyarray(py), columns_of(py, &truth)?))
}

/// Run a pipeline file (the same as `rims run`); returns the run's summary as JSON.
#[pyfunction]
#[pyo3(signature = (pipeline, out=None, force=false, progress=false))]
fn run(
    py: Python<'_>,
    pipeline: PathBuf,
    out: Option<PathBuf>,
    force: bool,
    progress: bool,
) -> PyResult<String> {
    let p = rims::pipeline::config::Pipeline::load(&pipeline).map_err(py_err)?;
    let opts = rims::pipeline::RunOptions {
        out: out.unwrap_or_else(|| p.out.clone()),
        force,
        shard: None,
        merge: Vec::new(),
        merge_only: false,
    };
    let work = move || {
        let bars = |stage: &str, len: u64| bar(progress, len, stage);
        rims::pipeline::run(&p, &opts, &bars)
            .map_err(fail)
            .and_then(|s| serde_json::to_string(&s).map_err(fail))
    };
    interruptible(py, work)?.map_err(Failure::into_py)
}

// ------------------------------------------------------------------ files

#[pyfunction]
fn read_positions<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let t = rims::io::tables::read_positions(&path).map_err(py_err)?;
    columns_of(py, &t)
}

#[pyfunction]
fn write_positions(table: &Bound<'_, PyDict>, path: PathBuf) -> PyResult<()> {
    rims::io::tables::write_positions(&path, &positions_of(table)?).map_err(py_err)
}

#[pyfunction]
fn read_profiles<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let t = rims::io::tables::read_profiles(&path).map_err(py_err)?;
    profile_columns(py, &t)
}

#[pyfunction]
fn write_profiles(table: &Bound<'_, PyDict>, path: PathBuf) -> PyResult<()> {
    rims::io::tables::write_profiles(&path, &profiles_of(table)?).map_err(py_err)
}

#[pymodule]
fn _rims(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(read_stack, m)?)?;
    m.add_function(wrap_pyfunction!(write_stack, m)?)?;
    m.add_function(wrap_pyfunction!(settings_for, m)?)?;
    m.add_function(wrap_pyfunction!(locate, m)?)?;
    m.add_function(wrap_pyfunction!(link, m)?)?;
    m.add_function(wrap_pyfunction!(profile, m)?)?;
    m.add_function(wrap_pyfunction!(stats, m)?)?;
    m.add_function(wrap_pyfunction!(fit, m)?)?;
    m.add_function(wrap_pyfunction!(solve, m)?)?;
    m.add_function(wrap_pyfunction!(render, m)?)?;
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(read_positions, m)?)?;
    m.add_function(wrap_pyfunction!(write_positions, m)?)?;
    m.add_function(wrap_pyfunction!(read_profiles, m)?)?;
    m.add_function(wrap_pyfunction!(write_profiles, m)?)?;
    Ok(())
}
