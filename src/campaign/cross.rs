//! The cross-experiment stage: each finished experiment's tracks, statistics and fit read back from
//! its output folder, and the results that compare experiments — the segregation time t_s(Φ) with
//! error bars and its linear fit, the segregation velocities w_s(Φ), w_l(Φ), σ(τ) of every
//! experiment, and the theory's t_s(Φ) fitted to the measured times (and, for synthetic
//! experiments, predicted from the kinematics they were drawn with).

use super::config::{CrossParams, Experiment};
use crate::io::tables::{read_profiles, read_tracks};
use crate::pipeline::config::Source;
use crate::stats::{RmsdFit, RmsdRow};
use crate::table::{Positions, Profiles, Species};
use crate::theory::fit::{
    ModelFit, ModelRecord, TimesFitParams, band_entry, choose, fit_segregation_times, segregation_times,
};
use crate::theory::{Flux, FluxKind, Normalisation};
use indicatif::ProgressBar;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// An experiment's results that cannot be read back (it did not finish, or its files are damaged).
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{}: {source}", path.display())]
    Table { path: PathBuf, source: crate::io::tables::TableError },
    #[error("{}: {source}", path.display())]
    Csv { path: PathBuf, source: csv::Error },
    #[error("{}: cannot read", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: not a fit record: {source}", path.display())]
    Json { path: PathBuf, source: serde_json::Error },
}

/// The kinematics a synthetic experiment was drawn with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Imposed {
    pub sr: f64,
    pub dr: f64,
    pub flux: FluxKind,
    pub kappa: Option<f64>,
    /// The cubic's normalisation (the fit's).
    pub norm: Normalisation,
}

/// An experiment's fitted model as its `fit.json` holds it; a σ the fit could not find (a singular
/// Jacobian) is written as null, read here as None.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FittedModel {
    pub model: FluxKind,
    pub sr: Option<f64>,
    pub sr_sigma: Option<f64>,
    pub dr: Option<f64>,
    pub dr_sigma: Option<f64>,
    pub kappa: Option<f64>,
}

/// The part of an experiment's `fit.json` the campaign uses.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct FitRead {
    #[serde(default)]
    pub fits: Vec<FittedModel>,
    pub chosen: Option<usize>,
}

impl FitRead {
    pub fn best(&self) -> Option<&FittedModel> {
        self.chosen.and_then(|i| self.fits.get(i))
    }
}

/// One experiment's results, read from its output folder.
pub struct ExperimentData {
    pub name: String,
    pub label: String,
    /// Φ used: as given, else measured.
    pub phi: f64,
    /// Φ of the first cycle's located spheres (volume share of the small ones).
    pub phi_measured: f64,
    /// Domain height Ĥ = h/A of its fit.
    pub height_hat: f64,
    pub tracks: Positions,
    pub profiles: Profiles,
    pub rmsd: Vec<RmsdRow>,
    pub rmsd_fit: Vec<RmsdFit>,
    pub fit: FitRead,
    pub imposed: Option<Imposed>,
    /// True trajectories of a synthetic experiment.
    pub truth: Option<Positions>,
}

fn csv_rows<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<T>, ReadError> {
    let mut r =
        csv::Reader::from_path(path).map_err(|source| ReadError::Csv { path: path.into(), source })?;
    r.deserialize()
        .collect::<Result<Vec<T>, _>>()
        .map_err(|source| ReadError::Csv { path: path.into(), source })
}

/// The files an experiment's results are read from, relative to its output folder.
pub const NEEDED: [&str; 5] =
    ["tracks.csv", "profiles.csv", "stats/rmsd.csv", "stats/rmsd_fit.csv", "fit.json"];

/// Read one finished experiment.
pub fn read_experiment(e: &Experiment, dir: &Path) -> Result<ExperimentData, ReadError> {
    let table = |name: &str| dir.join(name);
    let tracks = read_tracks(&table("tracks.csv"))
        .map_err(|source| ReadError::Table { path: table("tracks.csv"), source })?;
    let profiles = read_profiles(&table("profiles.csv"))
        .map_err(|source| ReadError::Table { path: table("profiles.csv"), source })?;
    let rmsd = csv_rows(&table("stats/rmsd.csv"))?;
    let rmsd_fit = csv_rows(&table("stats/rmsd_fit.csv"))?;
    let fit_path = table("fit.json");
    let bytes =
        std::fs::read(&fit_path).map_err(|source| ReadError::Io { path: fit_path.clone(), source })?;
    let fit: FitRead = serde_json::from_slice(&bytes)
        .map_err(|source| ReadError::Json { path: fit_path.clone(), source })?;
    let p = &e.pipeline;
    let lz = p.box_mm.lz();
    let height_hat = lz / p.fit.params().amplitude_for(lz);
    let (imposed, truth) = match &p.source {
        Source::Demo(d) if d.sr > 0.0 => {
            let series = d.series(p.fit.params(), p.locate.diameters);
            let a = series.amplitude(p.box_mm);
            let dr = crate::synth::series::continuum_diffusivity(&series) / (a * a);
            let kappa = (d.flux == FluxKind::Cubic).then_some(d.kappa);
            let path = dir.join("demo").join("truth.csv");
            let truth = read_tracks(&path).map_err(|source| ReadError::Table { path, source })?;
            (
                Some(Imposed { sr: d.sr, dr, flux: d.flux, kappa, norm: p.fit.params().normalisation }),
                Some(truth),
            )
        }
        _ => (None, None),
    };
    let phi_measured = volume_share(&tracks);
    Ok(ExperimentData {
        name: e.name.clone(),
        label: e.label.clone(),
        phi: e.phi.unwrap_or(phi_measured),
        phi_measured,
        height_hat,
        tracks,
        profiles,
        rmsd,
        rmsd_fit,
        fit,
        imposed,
        truth,
    })
}

/// The small spheres' share of the solid volume in the first frame.
fn volume_share(t: &Positions) -> f64 {
    let Some((_, rows)) = t.frames().next() else { return f64::NAN };
    let (mut s, mut all) = (0.0, 0.0);
    for p in rows {
        let v = p.diameter.powi(3);
        all += v;
        if p.species == Species::Small {
            s += v;
        }
    }
    if all > 0.0 { s / all } else { f64::NAN }
}

// ------------------------------------------------------------ segregation time

/// One track's heights and volumes by frame index.
struct Track {
    species: Species,
    /// (frame index, z mm, volume weight).
    points: Vec<(usize, f64, f64)>,
}

fn tracks_of(t: &Positions, frames: &[u32]) -> Vec<Track> {
    let index: BTreeMap<u32, usize> = frames.iter().enumerate().map(|(i, f)| (*f, i)).collect();
    let mut by_id: BTreeMap<u64, Track> = BTreeMap::new();
    for p in &t.rows {
        let Some(id) = p.particle else { continue };
        let k = index[&p.frame];
        by_id.entry(id).or_insert_with(|| Track { species: p.species, points: Vec::new() }).points.push((
            k,
            p.z,
            p.diameter.powi(3),
        ));
    }
    by_id.into_values().collect()
}

/// Volume-weighted mean height per frame of the given tracks (None where none is present).
fn com(tracks: &[&Track], n: usize) -> Vec<Option<f64>> {
    let mut sum = vec![(0.0, 0.0); n];
    for t in tracks {
        for &(k, z, w) in &t.points {
            sum[k].0 += w * z;
            sum[k].1 += w;
        }
    }
    sum.into_iter().map(|(zw, w)| (w > 0.0).then(|| zw / w)).collect()
}

/// t_s of centre-of-mass curves (one per species used) on frame times `t` (cycles): the last time
/// any curve is farther than `tol` × its travel from its final value (mean of the last `window`
/// frames), interpolated to the crossing with the next frame — the definition of the theory's
/// `segregation_times`. None when a curve is not settled: outside the band within the final
/// window, or spreading over more than the band across it.
pub fn segregation_time(curves: &[Vec<Option<f64>>], t: &[f64], tol: f64, window: usize) -> Option<f64> {
    let n = t.len();
    if n < window + 2 {
        return None;
    }
    let mut last_out: Option<f64> = None;
    for c in curves {
        let tail: Vec<f64> = c[n - window..].iter().flatten().copied().collect();
        let start = c.iter().flatten().next().copied()?;
        if tail.is_empty() {
            return None;
        }
        let end = tail.iter().sum::<f64>() / tail.len() as f64;
        let band = tol * (start - end).abs();
        // Still moving across the final window (the band is then reached only because the final
        // value is an average of moving frames): not settled.
        let (lo, hi) =
            tail.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        if hi - lo > band {
            return None;
        }
        let Some(i) = (0..n).rev().find(|&i| c[i].is_some_and(|z| (z - end).abs() > band)) else { continue };
        if i + 1 >= n - window + 1 {
            return None;
        }
        let f = band_entry(c[i].unwrap_or(end), c[i + 1].unwrap_or(end), end, band);
        let ti = t[i] + f * (t[i + 1] - t[i]);
        last_out = Some(last_out.map_or(ti, |t0: f64| t0.max(ti)));
    }
    Some(last_out.unwrap_or(t[0]))
}

/// A measured segregation time with its error: a row of `segregation_times.csv`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TimeRow {
    pub experiment: String,
    pub label: String,
    pub phi: f64,
    pub phi_measured: f64,
    /// Cycles; None: not settled within the experiment.
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub t_s: Option<f64>,
    /// 1σ (cycles).
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub sigma: Option<f64>,
    /// 95 % interval (cycles).
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub lo: Option<f64>,
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub hi: Option<f64>,
    /// How the error was found: `bootstrap` (wild, of the spheres' random motion), or `first_passage` of a single intruder.
    pub error: String,
    /// Species whose centres of mass define t_s (`both`, `small`, `large`).
    pub species: String,
    /// t_s the imposed kinematics predict (synthetic experiments), same definition.
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub predicted: Option<f64>,
}

/// Most cycles per displacement when an intruder's diffusivity is measured.
const INTRUDER_LAG: usize = 4;

/// The intruder species of an experiment: at most `max` spheres of it in every frame.
fn intruder(tracks: &Positions, max: usize) -> Option<Species> {
    let mut most = [0usize; 2];
    for (_, rows) in tracks.frames() {
        let mut n = [0usize; 2];
        for p in rows {
            n[p.species.index()] += 1;
        }
        most = [most[0].max(n[0]), most[1].max(n[1])];
    }
    match (most[0] <= max && most[0] > 0, most[1] <= max && most[1] > 0) {
        (true, false) => Some(Species::Small),
        (false, true) => Some(Species::Large),
        _ => None,
    }
}

/// The measured t_s of one experiment, its error and the prediction of its imposed kinematics.
pub fn time_row(d: &ExperimentData, c: &CrossParams) -> TimeRow {
    let mut row = measure_time(&d.tracks, c);
    row.experiment = d.name.clone();
    row.label = d.label.clone();
    row.phi = d.phi;
    row.phi_measured = d.phi_measured;
    if let Some(im) = d.imposed
        && d.phi_measured > 0.0
        && d.phi_measured < 1.0
    {
        let flux = imposed_flux(&im);
        let mut p = TimesFitParams::new(im.flux, im.sr / im.dr, d.height_hat);
        p.tol = c.tolerance;
        if let Ok(s) = p.validate() {
            row.predicted = segregation_times(&[d.phi_measured], &flux, im.sr, &s).ok().map(|v| v[0]);
        }
    }
    row
}

/// t_s of a tracks table with its error: the `t_s`, `sigma`, `lo`, `hi`, `error` and `species`
/// of a [`TimeRow`] (the rest left empty).
pub fn measure_time(tracks_table: &Positions, c: &CrossParams) -> TimeRow {
    let frames: Vec<u32> = tracks_table.frames().map(|(f, _)| f).collect();
    if frames.is_empty() {
        return TimeRow::default();
    }
    let t: Vec<f64> = frames.iter().map(|f| (f - frames[0]) as f64).collect();
    let n = frames.len();
    let tracks = tracks_of(tracks_table, &frames);
    let intruder = intruder(tracks_table, c.intruder_max);
    let used: Vec<Species> = match intruder {
        Some(s) => vec![s],
        None => Species::BOTH.into_iter().filter(|s| tracks.iter().any(|t| t.species == *s)).collect(),
    };
    let groups: Vec<Vec<&Track>> =
        used.iter().map(|s| tracks.iter().filter(|t| t.species == *s).collect()).collect();
    let curves: Vec<Vec<Option<f64>>> = groups.iter().map(|g| com(g, n)).collect();
    let t_s = segregation_time(&curves, &t, c.tolerance, c.final_window);
    let mut row = TimeRow {
        t_s,
        species: if used.len() == 2 { "both".into() } else { used.iter().map(|s| s.as_str()).collect() },
        ..TimeRow::default()
    };
    if let Some(ts) = t_s {
        if intruder.is_some() {
            // One sphere: its arrival time scatters as the first passage of a drifting random walk,
            // variance 2 D L / v³ with its own vertical diffusivity and speed. D is read from
            // displacements over LAG cycles, not single cycles: a packing pushes a sphere partly back
            // after each step (successive steps anti-correlate), and the arrival feels the
            // long-time diffusivity (single-cycle steps gave σ twice the spread over seeds).
            row.error = "first_passage".into();
            let z = &curves[0];
            let moving = (0..n).take_while(|&k| t[k] <= ts.ceil()).count();
            let lag = (moving / 4).clamp(1, INTRUDER_LAG);
            // Displacements over `lag` frames, per cycle of their own span (frames may skip cycles).
            let steps: Vec<(f64, f64)> = (0..moving.saturating_sub(lag))
                .step_by(lag)
                .filter_map(|k| Some((z[k + lag]? - z[k]?, t[k + lag] - t[k])))
                .collect();
            let start = z.iter().flatten().next();
            let tail: Vec<f64> = z[n - c.final_window..].iter().flatten().copied().collect();
            if let (Some(&s), false) = (start, tail.is_empty())
                && steps.len() >= 3
                && ts > 0.0
            {
                let end = tail.iter().sum::<f64>() / tail.len() as f64;
                let span: f64 = steps.iter().map(|x| x.1).sum();
                let v_all = steps.iter().map(|x| x.0).sum::<f64>() / span;
                // Variance per cycle of the displacements about the mean drift.
                let var = steps.iter().map(|&(dz, dt)| (dz - v_all * dt).powi(2)).sum::<f64>()
                    / (span * (steps.len() - 1) as f64 / steps.len() as f64);
                // The walk has to reach the band's edge, (1 − tol) of the travel, at t_s.
                let l = (1.0 - c.tolerance) * (s - end).abs();
                let v = l / ts;
                let sigma = (var * l / v.powi(3)).sqrt();
                row.sigma = Some(sigma);
                row.lo = Some(ts - 1.96 * sigma);
                row.hi = Some(ts + 1.96 * sigma);
            }
        } else {
            row.error = "bootstrap".into();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(c.seed);
            let mut reps = Vec::with_capacity(c.bootstrap);
            let noise: Vec<Vec<Vec<f64>>> = groups.iter().map(|g| noise_paths(g, n)).collect();
            for _ in 0..c.bootstrap {
                let curves: Vec<Vec<Option<f64>>> = groups
                    .iter()
                    .zip(&noise)
                    .map(|(g, paths)| {
                        let signs: Vec<f64> =
                            (0..g.len()).map(|_| if rng.random_bool(0.5) { 1.0 } else { -1.0 }).collect();
                        wild_com(g, paths, &signs, n)
                    })
                    .collect();
                if let Some(v) = segregation_time(&curves, &t, c.tolerance, c.final_window) {
                    reps.push(v);
                }
            }
            // Replicates that never settle count against the estimate: too many and no error is given.
            if reps.len() * 10 >= c.bootstrap * 9 {
                reps.sort_by(f64::total_cmp);
                let m = reps.iter().sum::<f64>() / reps.len() as f64;
                let sd = (reps.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (reps.len() - 1) as f64).sqrt();
                row.sigma = Some(sd);
                row.lo = Some(crate::stats::percentile(&reps, 2.5));
                row.hi = Some(crate::stats::percentile(&reps, 97.5));
            }
        }
    }
    row
}

/// Each track's accumulated random motion: its per-cycle Δz less the mean Δz of the tracks of its
/// species starting within the same height bin (two diameters) of the same cycle, summed from its
/// first cycle — the part of its path a new realisation would draw afresh. Indexed like its points.
fn noise_paths(g: &[&Track], n: usize) -> Vec<Vec<f64>> {
    let width =
        2.0 * g.iter().flat_map(|t| t.points.first()).map(|p| p.2.cbrt()).fold(0.0, f64::max).max(1e-6);
    // Per cycle k and height bin: (sum of Δz, count) of steps k → k + 1.
    let mut bins: Vec<BTreeMap<i64, (f64, usize)>> = vec![BTreeMap::new(); n];
    let steps = |t: &Track| -> Vec<Option<(usize, i64, f64)>> {
        t.points
            .windows(2)
            .map(|w| {
                (w[1].0 == w[0].0 + 1).then(|| (w[0].0, (w[0].1 / width).floor() as i64, w[1].1 - w[0].1))
            })
            .collect()
    };
    let per_track: Vec<Vec<Option<(usize, i64, f64)>>> = g.iter().map(|t| steps(t)).collect();
    for st in &per_track {
        for &(k, b, dz) in st.iter().flatten() {
            let e = bins[k].entry(b).or_insert((0.0, 0));
            e.0 += dz;
            e.1 += 1;
        }
    }
    per_track
        .iter()
        .map(|st| {
            let mut acc = 0.0;
            let mut path = vec![0.0];
            for step in st {
                if let &Some((k, b, dz)) = step {
                    let (sum, count) = bins[k][&b];
                    // A bin of one step has no mean apart from it: no noise seen there.
                    if count > 1 {
                        acc += dz - sum / count as f64;
                    }
                }
                path.push(acc);
            }
            path
        })
        .collect()
}

/// Centres of mass with each track's random motion replaced by ± itself (a wild bootstrap).
fn wild_com(g: &[&Track], paths: &[Vec<f64>], signs: &[f64], n: usize) -> Vec<Option<f64>> {
    let mut sum = vec![(0.0, 0.0); n];
    for ((t, path), s) in g.iter().zip(paths).zip(signs) {
        for (&(k, z, w), noise) in t.points.iter().zip(path) {
            // The sign flips the noise about the deterministic path: z − N + s·N.
            let z = z - noise + s * noise;
            sum[k].0 += w * z;
            sum[k].1 += w;
        }
    }
    sum.into_iter().map(|(zw, w)| (w > 0.0).then(|| zw / w)).collect()
}

fn imposed_flux(im: &Imposed) -> Flux {
    match (im.flux, im.kappa) {
        (FluxKind::Cubic, Some(k)) => Flux::cubic(k, im.norm).unwrap_or(Flux::Quadratic),
        _ => Flux::Quadratic,
    }
}

// ------------------------------------------------------------ velocities and σ(τ)

/// A species' segregation velocity in one experiment: a row of `velocities.csv`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VelocityRow {
    pub experiment: String,
    pub label: String,
    pub phi: f64,
    pub species: Species,
    /// Tracks of this species.
    pub tracks: usize,
    /// w from σ² = D₀τ + w²τ² (mm/cycle), with the 95 % bootstrap interval over particles (none for
    /// fewer than 10 tracks: a bootstrap over so few says nothing).
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub w: Option<f64>,
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub w_lo: Option<f64>,
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub w_hi: Option<f64>,
    /// mm²/cycle.
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub d0: Option<f64>,
    /// The same fit on the true trajectories (synthetic experiments).
    #[serde(serialize_with = "crate::io::csvfmt::opt_display")]
    pub w_truth: Option<f64>,
}

fn track_count(t: &Positions, s: Species) -> usize {
    let mut ids: Vec<u64> = t.rows.iter().filter(|p| p.species == s).filter_map(|p| p.particle).collect();
    ids.sort_unstable();
    ids.dedup();
    ids.len()
}

/// σ(τ) fit of the true trajectories, per species [small, large].
fn truth_w(truth: &Positions, e: &Experiment) -> [Option<f64>; 2] {
    let mut out = [None, None];
    for f in crate::stats::rmsd_with_fit(truth, e.pipeline.stats.options()).1 {
        out[f.species.index()] = f.w;
    }
    out
}

pub fn velocity_rows(d: &ExperimentData, e: &Experiment) -> Vec<VelocityRow> {
    let truth = d.truth.as_ref().map(|t| truth_w(t, e));
    d.rmsd_fit
        .iter()
        .map(|f| {
            let tracks = track_count(&d.tracks, f.species);
            let interval = tracks >= 10;
            let root = |v: f64| v.max(0.0).sqrt();
            VelocityRow {
                experiment: d.name.clone(),
                label: d.label.clone(),
                phi: d.phi,
                species: f.species,
                tracks,
                w: f.w,
                w_lo: interval.then(|| root(f.w2_lo)),
                w_hi: interval.then(|| root(f.w2_hi)),
                d0: Some(f.d0),
                w_truth: truth.and_then(|t| t[f.species.index()]),
            }
        })
        .collect()
}

// ------------------------------------------------------------ fits across experiments

/// t_s = a + b Φ, weighted by 1/σ²; the σ of a and b from the times' errors, widened by
/// √(χ²/dof) where the scatter about the line exceeds them (as the theory's fit to the times).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinearFit {
    pub intercept: f64,
    pub intercept_sigma: f64,
    pub slope: f64,
    pub slope_sigma: f64,
    pub chi2_red: f64,
    pub points: usize,
}

pub fn linear_fit(rows: &[TimeRow]) -> Option<LinearFit> {
    let pts: Vec<(f64, f64, f64)> =
        rows.iter().filter_map(|r| Some((r.phi, r.t_s?, r.sigma.filter(|s| *s > 0.0)?))).collect();
    if pts.len() < 3 {
        return None;
    }
    let (mut s, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for &(x, y, e) in &pts {
        let w = 1.0 / (e * e);
        s += w;
        sx += w * x;
        sy += w * y;
        sxx += w * x * x;
        sxy += w * x * y;
    }
    let det = s * sxx - sx * sx;
    if det.abs() < 1e-300 {
        return None;
    }
    let (a, b) = ((sxx * sy - sx * sxy) / det, (s * sxy - sx * sy) / det);
    let chi2: f64 = pts.iter().map(|&(x, y, e)| ((y - a - b * x) / e).powi(2)).sum();
    let chi2_red = chi2 / (pts.len() - 2) as f64;
    let widen = chi2_red.max(1.0);
    Some(LinearFit {
        intercept: a,
        intercept_sigma: (widen * sxx / det).sqrt(),
        slope: b,
        slope_sigma: (widen * s / det).sqrt(),
        chi2_red,
        points: pts.len(),
    })
}

/// The theory fitted to t_s(Φ): every model tried, the chosen one, and its curve.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TimesFit {
    pub fits: Vec<ModelRecord>,
    pub chosen: Option<usize>,
    /// S_r/D_r held, and where it came from.
    pub ratio: f64,
    pub ratio_from: String,
    pub height_hat: f64,
    /// (Φ, t_s) of the chosen model.
    pub curve: Vec<(f64, f64)>,
    /// Why there is no fit.
    pub error: Option<String>,
    /// Experiments left out of the fit: no t_s, no error, or Φ not inside (0, 1).
    pub left_out: usize,
}

/// Φ values at which theory curves are drawn.
pub fn phi_grid() -> Vec<f64> {
    // Out to the intruders' Φ at both ends.
    let mut g = vec![0.001, 0.005];
    g.extend((1..50).map(|i| i as f64 / 50.0));
    g.extend([0.995, 0.999]);
    g
}

pub fn times_fit(data: &[ExperimentData], rows: &[TimeRow], c: &CrossParams) -> TimesFit {
    let mut out = TimesFit::default();
    let h = data.first().map_or(f64::NAN, |d| d.height_hat);
    if data.iter().any(|d| (d.height_hat - h).abs() > 1e-9 * h) {
        out.error = Some(
            "the experiments differ in h/A (box height or θ_max): one t_s(Φ) curve does not fit them".into(),
        );
        return out;
    }
    out.height_hat = h;
    let (ratio, from) = match c.ratio {
        Some(r) => (r, "cross.ratio".to_string()),
        None => {
            let mut rs: Vec<f64> = data
                .iter()
                .filter_map(|d| d.fit.best())
                .filter_map(|f| Some((f.sr?, f.dr?, f.dr_sigma?)))
                .filter(|&(sr, dr, e)| e.is_finite() && dr > 2.0 * e && sr > 0.0)
                .map(|(sr, dr, _)| sr / dr)
                .collect();
            if rs.is_empty() {
                out.error = Some(
                    "no experiment's profile fit determines D_r: set cross.ratio (S_r/D_r) to fit t_s(Φ)"
                        .into(),
                );
                return out;
            }
            rs.sort_by(f64::total_cmp);
            let m = rs.len() / 2;
            let median = if rs.len() % 2 == 0 { 0.5 * (rs[m - 1] + rs[m]) } else { rs[m] };
            (median, format!("median of {} experiments' profile fits", rs.len()))
        }
    };
    out.ratio = ratio;
    out.ratio_from = from;
    // Weighted by each time's error: a single intruder's arrival scatters far more than a mixture's.
    let (points, sigma): (Vec<(f64, f64)>, Vec<f64>) = rows
        .iter()
        .filter_map(|r| Some(((r.phi, r.t_s?), r.sigma?)))
        .filter(|&((p, t), e)| p > 0.0 && p < 1.0 && t > 0.0 && e > 0.0 && e.is_finite())
        .unzip();
    let skipped = rows.len() - points.len();
    if skipped > 0 {
        out.left_out = skipped;
    }
    let mut fits: Vec<ModelFit> = Vec::new();
    let mut last_err = None;
    for &kind in c.model.kinds() {
        let mut p = TimesFitParams::new(kind, ratio, h);
        p.tol = c.tolerance;
        let result = p
            .validate()
            .and_then(|s| fit_segregation_times(&points, Some(&sigma), &s, &ProgressBar::hidden()));
        match result {
            Ok(f) => fits.push(f),
            Err(e) => last_err = Some(e.to_string()),
        }
    }
    if fits.is_empty() {
        out.error = last_err.or(Some("no model fitted".into()));
        return out;
    }
    let chosen = choose(&fits);
    let best = &fits[chosen];
    let mut p = TimesFitParams::new(best.kind, ratio, h);
    p.tol = c.tolerance;
    if let Ok(s) = p.validate() {
        let grid = phi_grid();
        if let Ok(ts) = segregation_times(&grid, &best.flux, best.sr.value, &s) {
            out.curve = grid.into_iter().zip(ts).collect();
        }
    }
    out.fits = fits.iter().map(ModelRecord::from).collect();
    out.chosen = Some(chosen);
    out
}

/// The imposed kinematics' t_s(Φ) curve when every synthetic experiment shares them.
pub fn imposed_curve(data: &[ExperimentData], c: &CrossParams) -> Option<Vec<(f64, f64)>> {
    let first = data.first()?;
    let im = first.imposed?;
    if data.iter().any(|d| d.imposed != Some(im) || (d.height_hat - first.height_hat).abs() > 1e-9) {
        return None;
    }
    let mut p = TimesFitParams::new(im.flux, im.sr / im.dr, first.height_hat);
    p.tol = c.tolerance;
    let s = p.validate().ok()?;
    let grid = phi_grid();
    let ts = segregation_times(&grid, &imposed_flux(&im), im.sr, &s).ok()?;
    Some(grid.into_iter().zip(ts).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segregation_time_is_the_last_exit_from_the_band_interpolated() {
        // Falls from 10 to 0 over 10 cycles, then stays: the 10 % band (±1) is entered at t = 9.
        let z: Vec<Option<f64>> = (0..20).map(|t| Some((10.0 - t as f64).max(0.0))).collect();
        let t: Vec<f64> = (0..20).map(f64::from).collect();
        assert_eq!(segregation_time(&[z.clone()], &t, 0.1, 3), Some(9.0));
        // A second curve settling later sets t_s; halfway between cycles 11 and 12 here.
        let late: Vec<Option<f64>> = (0..20)
            .map(|t| {
                Some(match t {
                    0 => 10.0,
                    1..=11 => 2.0,
                    _ => 0.0,
                })
            })
            .collect();
        let ts = segregation_time(&[z.clone(), late], &t, 0.1, 3).unwrap();
        assert!((ts - 11.5).abs() < 1e-12, "{ts}");
        // Still moving in the final window: not settled.
        let moving: Vec<Option<f64>> = (0..20).map(|t| Some(-(t as f64))).collect();
        assert_eq!(segregation_time(&[moving], &t, 0.1, 3), None);
        // A missing frame is skipped, not read as the final value.
        let mut gap = z.clone();
        gap[5] = None;
        assert_eq!(segregation_time(&[gap], &t, 0.1, 3), Some(9.0));
    }

    #[test]
    fn linear_fit_recovers_a_line_and_its_errors_scale_with_the_points() {
        let row =
            |phi: f64, t: f64, s: f64| TimeRow { phi, t_s: Some(t), sigma: Some(s), ..TimeRow::default() };
        let rows: Vec<TimeRow> =
            [0.1, 0.3, 0.5, 0.7, 0.9].iter().map(|&p| row(p, 20.0 + 30.0 * p, 1.0)).collect();
        let f = linear_fit(&rows).unwrap();
        assert!((f.intercept - 20.0).abs() < 1e-9 && (f.slope - 30.0).abs() < 1e-9, "{f:?}");
        assert!(f.chi2_red < 1e-12);
        // Slope error of an unweighted line: σ/√Σ(x − x̄)² = 1/√0.4.
        assert!((f.slope_sigma - 1.0 / 0.4f64.sqrt()).abs() < 1e-9, "{f:?}");
        assert!(linear_fit(&rows[..2]).is_none());
        // Points scattered by ±3σ about the line: the errors are widened by √(χ²/dof).
        let scattered: Vec<TimeRow> = [0.1, 0.3, 0.5, 0.7, 0.9]
            .iter()
            .zip([3.0, -3.0, 3.0, -3.0, 3.0])
            .map(|(&p, e)| row(p, 20.0 + 30.0 * p + e, 1.0))
            .collect();
        let g = linear_fit(&scattered).unwrap();
        assert!(g.chi2_red > 1.0, "{g:?}");
        assert!((g.slope_sigma / f.slope_sigma - g.chi2_red.sqrt()).abs() < 1e-9, "{g:?}");
    }
}
