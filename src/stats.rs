//! Statistics of segregation from positions and tracks (SCIENCE.md §5): centres of mass per
//! species, the segregation time, per-cycle displacements with the local φ at their start, the
//! conditional statistics P(Δz | φ) and ⟨Δz⟩(φ), the RMSD σ(τ) with its fit σ² = D₀τ + w²τ²
//! (bootstrap over particles), and the per-cycle RMSD ς of each particle and of its neighbours.
//!
//! Every statistic is a plain table (a `Vec` of row structs) so figures and scripts can use it;
//! [`write_report`] writes one CSV per statistic, a row struct's fields its columns in order. A
//! statistic without enough data is left empty and a line in [`StatsReport::warnings`] says why;
//! the others are still computed.

use crate::fields::{FieldError, FrameProfile, ProfileSettings, frame_profiles};
use crate::io::atomic::write_atomic;
use crate::io::csvfmt::{display, opt_display, write_table};
use crate::io::tables::{TableError, write_profiles};
use crate::settings::{self, Invalid};
use crate::table::{Particle, Positions, Profiles, Species};
use indicatif::ProgressBar;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{RngExt, SeedableRng};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::io;
use std::path::{Path, PathBuf};

/// Errors of the statistics stage: bad settings (named) and failures writing a table (named file).
#[derive(Debug, thiserror::Error)]
pub enum StatsError {
    #[error(transparent)]
    Fields(#[from] FieldError),
    #[error(transparent)]
    Invalid(#[from] Invalid),
    #[error("{}: cannot write: {source}", path.display())]
    Write { path: PathBuf, source: io::Error },
    #[error(transparent)]
    Table(#[from] TableError),
}

/// Settings of the statistics (the pipeline's `[stats]` table), checked by [`StatsParams::validate`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StatsParams {
    /// Segregation time: both centres of mass within this fraction of their total change from
    /// their final values.
    pub tolerance: f64,
    /// Number of last frames averaged for the final centre of mass.
    pub final_window: usize,
    /// Equal-count φ bins for the conditional statistics.
    pub phi_bins: usize,
    /// Δz bins of the P(Δz | φ) histogram.
    pub dz_bins: usize,
    /// Largest lag (cycles) for σ(τ); default half the span of frames.
    pub tau_max: Option<u32>,
    /// Bootstrap resamples (over particles) for the σ(τ) confidence intervals.
    pub bootstrap: usize,
    pub seed: u64,
    /// Neighbour radius (mm) for ς; default 1.5 × the largest diameter.
    pub neighbour_radius: Option<f64>,
}

impl Default for StatsParams {
    fn default() -> Self {
        Self {
            tolerance: 0.1,
            final_window: 3,
            phi_bins: 10,
            dz_bins: 40,
            tau_max: None,
            bootstrap: 200,
            seed: 1,
            neighbour_radius: None,
        }
    }
}

impl StatsParams {
    pub fn validate(&self) -> Result<(), Invalid> {
        settings::fraction("tolerance", self.tolerance, true, false)?;
        settings::at_least("final_window", self.final_window, 1)?;
        settings::at_least("phi_bins", self.phi_bins, 1)?;
        settings::at_least("dz_bins", self.dz_bins, 1)?;
        if let Some(t) = self.tau_max {
            settings::at_least("tau_max", t as usize, 1)?;
        }
        if let Some(r) = self.neighbour_radius {
            settings::positive("neighbour_radius", r)?;
        }
        Ok(())
    }
}

/// Validated statistics settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StatsSettings {
    profile: ProfileSettings,
    opts: StatsParams,
}

impl StatsSettings {
    pub fn new(profile: ProfileSettings, opts: StatsParams) -> Result<Self, StatsError> {
        opts.validate()?;
        Ok(Self { profile, opts })
    }
    pub fn profile(&self) -> &ProfileSettings {
        &self.profile
    }
    pub fn options(&self) -> &StatsParams {
        &self.opts
    }
}

/// Volume-weighted mean height of one species in one frame: a row of `com.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ComRow {
    pub frame: u32,
    pub species: Species,
    pub n: usize,
    /// mm.
    #[serde(serialize_with = "display")]
    pub z_com: f64,
}

/// z(t) = z_inf + amplitude · exp(−(t − t₀)/τ), t in cycles from the first frame t₀.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpFit {
    pub species: Species,
    /// Cycles.
    pub tau: f64,
    /// mm.
    pub z_inf: f64,
    /// mm.
    pub amplitude: f64,
    /// RMS residual (mm).
    pub rms: f64,
}

/// Segregation time by the tolerance definition, and exponential fits of the centres of mass.
#[derive(Debug, Clone, PartialEq)]
pub struct SegregationTime {
    pub tolerance: f64,
    /// First frame at which both centres of mass are within `tolerance` × their total change of
    /// their final values.
    pub t_s: Option<u32>,
    /// Final centre of mass (mean of the last frames), mm, per species index.
    pub final_com: [Option<f64>; 2],
    pub fits: Vec<ExpFit>,
}

/// One particle's displacement over one cycle (frame → frame + 1): a row of `displacements.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Displacement {
    pub particle: u64,
    /// Start frame.
    pub frame: u32,
    pub species: Species,
    /// Start position (mm).
    #[serde(serialize_with = "display")]
    pub x: f64,
    #[serde(serialize_with = "display")]
    pub y: f64,
    #[serde(serialize_with = "display")]
    pub z: f64,
    /// Local φ at the start height in the start frame.
    #[serde(serialize_with = "opt_display")]
    pub phi: Option<f64>,
    #[serde(serialize_with = "display")]
    pub dx: f64,
    #[serde(serialize_with = "display")]
    pub dy: f64,
    #[serde(serialize_with = "display")]
    pub dz: f64,
}

impl Displacement {
    pub fn dr2(&self) -> f64 {
        self.dx * self.dx + self.dy * self.dy + self.dz * self.dz
    }
}

/// ⟨Δz⟩ in one equal-count φ bin: a row of `mean_dz_phi.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PhiBinStat {
    pub species: Species,
    #[serde(serialize_with = "display")]
    pub phi_lo: f64,
    #[serde(serialize_with = "display")]
    pub phi_hi: f64,
    #[serde(serialize_with = "display")]
    pub phi_mean: f64,
    pub n: usize,
    /// mm per cycle.
    #[serde(serialize_with = "display")]
    pub dz_mean: f64,
    /// Standard error of `dz_mean` (None with a single sample).
    #[serde(serialize_with = "opt_display")]
    pub dz_sem: Option<f64>,
}

/// One cell of the P(Δz | φ) histogram, density normalised within each φ bin (1/mm): a row of
/// `dz_given_phi.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct DzHistRow {
    pub species: Species,
    #[serde(serialize_with = "display")]
    pub phi_lo: f64,
    #[serde(serialize_with = "display")]
    pub phi_hi: f64,
    #[serde(serialize_with = "display")]
    pub dz_lo: f64,
    #[serde(serialize_with = "display")]
    pub dz_hi: f64,
    pub count: usize,
    #[serde(serialize_with = "display")]
    pub density: f64,
}

/// σ(τ) = √⟨Δr²⟩ of one species at lag τ, with a bootstrap 95 % interval: a row of `rmsd.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct RmsdRow {
    pub species: Species,
    pub tau: u32,
    /// Number of displacement pairs.
    pub n: usize,
    /// mm.
    #[serde(serialize_with = "display")]
    pub sigma: f64,
    #[serde(serialize_with = "display")]
    pub sigma_lo: f64,
    #[serde(serialize_with = "display")]
    pub sigma_hi: f64,
}

/// Least-squares fit σ² = D₀τ + w²τ² with bootstrap 95 % intervals: a row of `rmsd_fit.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct RmsdFit {
    pub species: Species,
    /// mm² per cycle.
    #[serde(serialize_with = "display")]
    pub d0: f64,
    #[serde(serialize_with = "display")]
    pub d0_lo: f64,
    #[serde(serialize_with = "display")]
    pub d0_hi: f64,
    /// mm² per cycle².
    #[serde(serialize_with = "display")]
    pub w2: f64,
    #[serde(serialize_with = "display")]
    pub w2_lo: f64,
    #[serde(serialize_with = "display")]
    pub w2_hi: f64,
    /// Drift speed w = √w² (mm per cycle); None when the fitted w² < 0.
    #[serde(serialize_with = "opt_display")]
    pub w: Option<f64>,
}

/// Per-cycle RMSD of a particle (its displacement magnitude) and of its neighbours: a row of
/// `neighbour_rmsd.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct NeighbourRow {
    pub frame: u32,
    pub particle: u64,
    pub species: Species,
    #[serde(serialize_with = "display")]
    pub z: f64,
    #[serde(serialize_with = "opt_display")]
    pub phi: Option<f64>,
    /// |Δr| over the cycle (mm).
    #[serde(serialize_with = "display")]
    pub varsigma: f64,
    /// √(mean |Δr_j|²) over neighbours within the radius at the start (mm); None without any.
    #[serde(serialize_with = "opt_display")]
    pub varsigma_neighbours: Option<f64>,
    pub n_neighbours: usize,
}

/// All statistics of one tracks table.
#[derive(Debug, Clone, PartialEq)]
pub struct StatsReport {
    pub profiles: Profiles,
    pub com: Vec<ComRow>,
    pub segregation: SegregationTime,
    pub displacements: Vec<Displacement>,
    pub mean_dz: Vec<PhiBinStat>,
    pub dz_given_phi: Vec<DzHistRow>,
    pub rmsd: Vec<RmsdRow>,
    pub rmsd_fit: Vec<RmsdFit>,
    pub neighbours: Vec<NeighbourRow>,
    /// Neighbour radius used for ς (mm).
    pub neighbour_radius: f64,
    /// Statistics that could not be computed from these data and why (the user should look).
    pub warnings: Vec<String>,
    /// What the data do not show yet, which is no fault (an exponential approach not reached within
    /// the frames): reported beside the results.
    pub notes: Vec<String>,
}

/// What the statistics found, in brief, beside their tables: one record for the pipeline's run
/// records and report and the Python package's `stats` (`["summary"]`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StatsSummary {
    /// Segregation time, cycles (None: not reached).
    pub t_s: Option<u32>,
    pub tolerance: f64,
    /// Final centre of mass per species [small, large], mm.
    pub final_com: [Option<f64>; 2],
    /// (species, τ cycles, z∞ mm) of the exponential fits of the centres of mass.
    pub com_fits: Vec<(String, f64, f64)>,
    /// (species, D₀ mm²/cycle, w² mm²/cycle²) of the σ(τ) fits.
    pub rmsd_fits: Vec<(String, f64, f64)>,
    /// Per-cycle displacements measured.
    pub displacements: usize,
    /// The tables written (file names).
    pub files: Vec<String>,
    pub warnings: Vec<String>,
    #[serde(default)]
    pub notes: Vec<String>,
}

impl StatsReport {
    /// The summary of these statistics, with the tables written to `files`.
    pub fn summary(&self, files: &[PathBuf]) -> StatsSummary {
        StatsSummary {
            t_s: self.segregation.t_s,
            tolerance: self.segregation.tolerance,
            final_com: self.segregation.final_com,
            com_fits: self.segregation.fits.iter().map(|f| (f.species.to_string(), f.tau, f.z_inf)).collect(),
            rmsd_fits: self.rmsd_fit.iter().map(|f| (f.species.to_string(), f.d0, f.w2)).collect(),
            displacements: self.displacements.len(),
            files: files
                .iter()
                .filter_map(|f| f.file_name())
                .map(|n| n.to_string_lossy().into_owned())
                .collect(),
            warnings: self.warnings.clone(),
            notes: self.notes.clone(),
        }
    }
}

/// Centre of mass (volume-weighted mean z) of each species in each frame.
pub fn centres_of_mass(positions: &Positions) -> Vec<ComRow> {
    let mut out = Vec::new();
    for (frame, rows) in positions.frames() {
        for s in Species::BOTH {
            let (mut w, mut wz, mut n) = (0.0, 0.0, 0);
            for p in rows.iter().filter(|p| p.species == s) {
                let v = p.diameter.powi(3);
                w += v;
                wz += v * p.z;
                n += 1;
            }
            if n > 0 && w > 0.0 {
                out.push(ComRow { frame, species: s, n, z_com: wz / w });
            }
        }
    }
    out
}

/// Solve the 2×2 least-squares problem min Σ (y − a·f − b·g)²; None when singular.
fn lsq2(f: &[f64], g: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    let (mut ff, mut fg, mut gg, mut fy, mut gy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for ((&fi, &gi), &yi) in f.iter().zip(g).zip(y) {
        ff += fi * fi;
        fg += fi * gi;
        gg += gi * gi;
        fy += fi * yi;
        gy += gi * yi;
    }
    let det = ff * gg - fg * fg;
    if det.is_nan() || det.abs() <= 1e-12 * (ff * gg).max(f64::MIN_POSITIVE) {
        return None;
    }
    Some(((fy * gg - gy * fg) / det, (ff * gy - fg * fy) / det))
}

/// Fit z = z_inf + A·exp(−t/τ): linear in (z_inf, A) for each τ, τ by a log-grid search over
/// 0.01–100 × the time span refined by golden sections. Returns `(τ, z_inf, A, rms)`; None with
/// fewer than 3 points or when the best τ sits at an end of the search range.
pub fn fit_exponential(t: &[f64], z: &[f64]) -> Option<(f64, f64, f64, f64)> {
    if t.len() < 3 {
        return None;
    }
    let span = t.iter().cloned().fold(f64::MIN, f64::max) - t.iter().cloned().fold(f64::MAX, f64::min);
    if span <= 0.0 {
        return None;
    }
    let ones = vec![1.0; t.len()];
    let sse = |tau: f64| -> Option<(f64, f64, f64)> {
        let e: Vec<f64> = t.iter().map(|&ti| (-ti / tau).exp()).collect();
        let (c0, c1) = lsq2(&ones, &e, z)?;
        let s = t.iter().zip(z).zip(&e).map(|((_, &zi), &ei)| (zi - c0 - c1 * ei).powi(2)).sum::<f64>();
        Some((s, c0, c1))
    };
    let (lo, hi) = ((0.01 * span).ln(), (100.0 * span).ln());
    let n = 200;
    let grid: Vec<f64> = (0..=n).map(|i| lo + (hi - lo) * i as f64 / n as f64).collect();
    let cost = |lt: f64| sse(lt.exp()).map_or(f64::INFINITY, |v| v.0);
    let best = (0..=n).min_by(|&a, &b| cost(grid[a]).total_cmp(&cost(grid[b])))?;
    if best == 0 || best == n {
        // τ runs off the search range: the data show no levelling off (or a jump), no fit.
        return None;
    }
    let (mut a, mut b) = (grid[best.saturating_sub(1)], grid[(best + 1).min(n)]);
    let phi = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..80 {
        let c = b - phi * (b - a);
        let d = a + phi * (b - a);
        if cost(c) < cost(d) {
            b = d;
        } else {
            a = c;
        }
    }
    let tau = (0.5 * (a + b)).exp();
    let (s, c0, c1) = sse(tau)?;
    Some((tau, c0, c1, (s / t.len() as f64).sqrt()))
}

fn segregation_time(
    com: &[ComRow],
    opts: &StatsParams,
    warnings: &mut Vec<String>,
    notes: &mut Vec<String>,
) -> SegregationTime {
    let mut series: [Vec<(u32, f64)>; 2] = [Vec::new(), Vec::new()];
    for r in com {
        series[r.species.index()].push((r.frame, r.z_com));
    }
    let mut final_com = [None, None];
    let mut fits = Vec::new();
    for s in Species::BOTH {
        let ser = &series[s.index()];
        if ser.is_empty() {
            continue;
        }
        let k = opts.final_window.min(ser.len());
        final_com[s.index()] = Some(ser[ser.len() - k..].iter().map(|v| v.1).sum::<f64>() / k as f64);
        let t0 = f64::from(ser[0].0);
        let t: Vec<f64> = ser.iter().map(|v| f64::from(v.0) - t0).collect();
        let z: Vec<f64> = ser.iter().map(|v| v.1).collect();
        match fit_exponential(&t, &z) {
            Some((tau, z_inf, amplitude, rms)) => {
                fits.push(ExpFit { species: s, tau, z_inf, amplitude, rms })
            }
            None => notes.push(format!(
                "exponential fit of the {s} centre of mass: no exponential approach found in {} frames \
                 (needs at least 3 frames and a change that levels off)",
                ser.len()
            )),
        }
    }
    let mut t_s = None;
    if series[0].len() < 2 || series[1].len() < 2 {
        warnings.push("segregation time: needs both species in at least 2 frames".into());
    } else {
        let within = |s: usize, frame: u32| -> Option<bool> {
            let ser = &series[s];
            let fin = final_com[s]?;
            let change = (ser[0].1 - fin).abs();
            let z = ser.iter().find(|v| v.0 == frame)?.1;
            Some((z - fin).abs() <= opts.tolerance * change)
        };
        t_s =
            series[0].iter().map(|v| v.0).find(|&f| within(0, f) == Some(true) && within(1, f) == Some(true));
    }
    SegregationTime { tolerance: opts.tolerance, t_s, final_com, fits }
}

/// Per-cycle displacements of every track (consecutive frames only), with the local φ of the
/// start frame's profile at the start height.
pub fn displacements(positions: &Positions, profiles: &[FrameProfile]) -> Vec<Displacement> {
    let by_frame: HashMap<u32, &FrameProfile> = profiles.iter().map(|p| (p.frame, p)).collect();
    let mut tracks: BTreeMap<u64, Vec<&Particle>> = BTreeMap::new();
    for p in &positions.rows {
        if let Some(id) = p.particle {
            tracks.entry(id).or_default().push(p);
        }
    }
    let mut out = Vec::new();
    for (&id, rows) in &tracks {
        for w in rows.windows(2) {
            let (a, b) = (w[0], w[1]);
            if a.frame.checked_add(1) != Some(b.frame) {
                continue;
            }
            out.push(Displacement {
                particle: id,
                frame: a.frame,
                species: a.species,
                x: a.x,
                y: a.y,
                z: a.z,
                phi: by_frame.get(&a.frame).and_then(|f| f.phi_at(a.z)),
                dx: b.x - a.x,
                dy: b.y - a.y,
                dz: b.z - a.z,
            });
        }
    }
    out.sort_by_key(|d| (d.frame, d.particle));
    out
}

fn mean_sem(v: &[f64]) -> (f64, Option<f64>) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, None);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, Some((var / n).sqrt()))
}

/// ⟨Δz⟩(φ) in equal-count φ bins and the histogram P(Δz | φ), per species.
pub fn conditional_dz(
    disp: &[Displacement],
    phi_bins: usize,
    dz_bins: usize,
    warnings: &mut Vec<String>,
    notes: &mut Vec<String>,
) -> (Vec<PhiBinStat>, Vec<DzHistRow>) {
    let (mut means, mut hist) = (Vec::new(), Vec::new());
    for s in Species::BOTH {
        let mut pts: Vec<(f64, f64)> =
            disp.iter().filter(|d| d.species == s).filter_map(|d| d.phi.map(|phi| (phi, d.dz))).collect();
        if pts.len() < 2 {
            if disp.iter().any(|d| d.species == s) {
                warnings
                    .push(format!("P(dz|phi) for {s} spheres: fewer than 2 displacements with a local phi"));
            }
            continue;
        }
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let bins = phi_bins.min(pts.len() / 2).max(1);
        if bins < phi_bins {
            notes.push(format!(
                "P(dz|phi) for {s} spheres: only {} displacements, so {bins} phi bins instead of {phi_bins}",
                pts.len()
            ));
        }
        let dz_min = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let dz_max = pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let pad = ((dz_max - dz_min) * 0.01).max(1e-9);
        let (h_lo, h_hi) = (dz_min - pad, dz_max + pad);
        let width = (h_hi - h_lo) / dz_bins as f64;
        let n = pts.len();
        for b in 0..bins {
            let group = &pts[b * n / bins..(b + 1) * n / bins];
            let dz: Vec<f64> = group.iter().map(|p| p.1).collect();
            let (dz_mean, dz_sem) = mean_sem(&dz);
            let (phi_lo, phi_hi) = (group[0].0, group[group.len() - 1].0);
            let phi_mean = group.iter().map(|p| p.0).sum::<f64>() / group.len() as f64;
            means.push(PhiBinStat { species: s, phi_lo, phi_hi, phi_mean, n: group.len(), dz_mean, dz_sem });
            let mut counts = vec![0usize; dz_bins];
            for &v in &dz {
                let k = (((v - h_lo) / width) as usize).min(dz_bins - 1);
                counts[k] += 1;
            }
            for (k, &count) in counts.iter().enumerate() {
                hist.push(DzHistRow {
                    species: s,
                    phi_lo,
                    phi_hi,
                    dz_lo: h_lo + k as f64 * width,
                    dz_hi: h_lo + (k + 1) as f64 * width,
                    count,
                    density: count as f64 / (group.len() as f64 * width),
                });
            }
        }
    }
    (means, hist)
}

/// The `q`-th percentile (0–100) of sorted, non-empty values, interpolated linearly.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    let pos = q / 100.0 * (sorted.len() - 1) as f64;
    let (i, t) = (pos.floor() as usize, pos.fract());
    if i + 1 >= sorted.len() { sorted[sorted.len() - 1] } else { sorted[i] + t * (sorted[i + 1] - sorted[i]) }
}

/// Least-squares fit σ² = D₀τ + w²τ² to (τ, σ²).
pub fn fit_rmsd(tau: &[f64], sigma2: &[f64]) -> Option<(f64, f64)> {
    let t2: Vec<f64> = tau.iter().map(|t| t * t).collect();
    lsq2(tau, &t2, sigma2)
}

/// σ(τ) per species and its fit σ² = D₀τ + w²τ² with bootstrap intervals, alone (as
/// [`compute`] finds them), with the warnings it raised.
pub fn rmsd_with_fit(positions: &Positions, opts: &StatsParams) -> (Vec<RmsdRow>, Vec<RmsdFit>, Vec<String>) {
    let mut warnings = Vec::new();
    let (rows, fits) = rmsd(positions, opts, &mut warnings);
    (rows, fits, warnings)
}

/// σ(τ) per species, its fit and bootstrap intervals.
fn rmsd(
    positions: &Positions,
    opts: &StatsParams,
    warnings: &mut Vec<String>,
) -> (Vec<RmsdRow>, Vec<RmsdFit>) {
    let (mut rows, mut fits) = (Vec::new(), Vec::new());
    let frames: Vec<u32> = positions.frames().map(|(f, _)| f).collect();
    let (Some(&first), Some(&last)) = (frames.first(), frames.last()) else {
        return (rows, fits);
    };
    let span = last - first;
    let tau_max = opts.tau_max.unwrap_or((span / 2).max(1)).min(span);
    if tau_max == 0 {
        warnings.push("sigma(tau): needs at least 2 frames".into());
        return (rows, fits);
    }
    let mut tracks: BTreeMap<u64, Vec<&Particle>> = BTreeMap::new();
    for p in &positions.rows {
        if let Some(id) = p.particle {
            tracks.entry(id).or_default().push(p);
        }
    }
    let nt = tau_max as usize;
    for s in Species::BOTH {
        // Per particle: Σ Δr² and count at each lag, so a bootstrap resample is a cheap sum.
        let mut per: Vec<(Vec<f64>, Vec<usize>)> = Vec::new();
        for rows_of in tracks.values().filter(|r| r[0].species == s) {
            let (mut sum, mut cnt) = (vec![0.0; nt], vec![0usize; nt]);
            let by_frame: HashMap<u32, &Particle> = rows_of.iter().map(|p| (p.frame, *p)).collect();
            for a in rows_of {
                for tau in 1..=tau_max {
                    if let Some(b) = a.frame.checked_add(tau).and_then(|f| by_frame.get(&f)) {
                        let d2 = (b.x - a.x).powi(2) + (b.y - a.y).powi(2) + (b.z - a.z).powi(2);
                        sum[tau as usize - 1] += d2;
                        cnt[tau as usize - 1] += 1;
                    }
                }
            }
            if cnt.iter().any(|&c| c > 0) {
                per.push((sum, cnt));
            }
        }
        if per.is_empty() {
            continue;
        }
        let msd = |pick: &mut dyn Iterator<Item = usize>| -> (Vec<f64>, Vec<f64>, Vec<usize>) {
            let (mut sum, mut cnt) = (vec![0.0; nt], vec![0usize; nt]);
            for i in pick {
                for k in 0..nt {
                    sum[k] += per[i].0[k];
                    cnt[k] += per[i].1[k];
                }
            }
            let (mut tau, mut s2, mut n) = (Vec::new(), Vec::new(), Vec::new());
            for k in 0..nt {
                if cnt[k] > 0 {
                    tau.push((k + 1) as f64);
                    s2.push(sum[k] / cnt[k] as f64);
                    n.push(cnt[k]);
                }
            }
            (tau, s2, n)
        };
        let (tau, s2, n) = msd(&mut (0..per.len()));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed.wrapping_add(s.index() as u64));
        let mut boot_s2: Vec<Vec<f64>> = vec![Vec::new(); tau.len()];
        let (mut boot_d0, mut boot_w2) = (Vec::new(), Vec::new());
        for _ in 0..opts.bootstrap {
            let m = per.len();
            let (bt, bs2, _) = msd(&mut (0..m).map(|_| rng.random_range(0..m)));
            for (k, t) in tau.iter().enumerate() {
                if let Some(j) = bt.iter().position(|x| x == t) {
                    boot_s2[k].push(bs2[j]);
                }
            }
            if let Some((d0, w2)) = fit_rmsd(&bt, &bs2) {
                boot_d0.push(d0);
                boot_w2.push(w2);
            }
        }
        for (k, &t) in tau.iter().enumerate() {
            let sigma = s2[k].sqrt();
            let b = &mut boot_s2[k];
            b.sort_by(f64::total_cmp);
            let (lo, hi) = if b.is_empty() {
                (sigma, sigma)
            } else {
                (percentile(b, 2.5).sqrt(), percentile(b, 97.5).sqrt())
            };
            rows.push(RmsdRow { species: s, tau: t as u32, n: n[k], sigma, sigma_lo: lo, sigma_hi: hi });
        }
        if tau.len() < 3 {
            warnings.push(format!(
                "sigma(tau) fit for {s} spheres: only {} lag(s); need at least 3 (more cycles) for a meaningful fit",
                tau.len()
            ));
        }
        if tau.len() < 2 {
            continue;
        }
        if let Some((d0, w2)) = fit_rmsd(&tau, &s2) {
            boot_d0.sort_by(f64::total_cmp);
            boot_w2.sort_by(f64::total_cmp);
            let ci = |v: &[f64], x: f64| {
                if v.is_empty() { (x, x) } else { (percentile(v, 2.5), percentile(v, 97.5)) }
            };
            let ((d0_lo, d0_hi), (w2_lo, w2_hi)) = (ci(&boot_d0, d0), ci(&boot_w2, w2));
            let w = (w2 >= 0.0).then(|| w2.sqrt());
            fits.push(RmsdFit { species: s, d0, d0_lo, d0_hi, w2, w2_lo, w2_hi, w });
        }
    }
    (rows, fits)
}

/// Per-cycle ς of each particle and the RMS displacement of its neighbours within `radius` (mm)
/// at the start of the cycle.
pub fn neighbour_rmsd(disp: &[Displacement], radius: f64) -> Vec<NeighbourRow> {
    let mut out = Vec::new();
    for group in disp.chunk_by(|a, b| a.frame == b.frame) {
        let points: Vec<[f64; 3]> = group.iter().map(|d| [d.x, d.y, d.z]).collect();
        let tree: Option<ImmutableKdTree<f64, 3>> = ImmutableKdTree::new_from_slice(&points).ok();
        for (i, d) in group.iter().enumerate() {
            let (mut sum, mut n) = (0.0, 0usize);
            if let Some(tree) = &tree {
                for hit in tree
                    .query(&points[i])
                    .within::<SquaredEuclidean<f64>>(radius * radius)
                    .unsorted()
                    .execute()
                {
                    let j = hit.item as usize;
                    if j != i {
                        sum += group[j].dr2();
                        n += 1;
                    }
                }
            }
            out.push(NeighbourRow {
                frame: d.frame,
                particle: d.particle,
                species: d.species,
                z: d.z,
                phi: d.phi,
                varsigma: d.dr2().sqrt(),
                varsigma_neighbours: (n > 0).then(|| (sum / n as f64).sqrt()),
                n_neighbours: n,
            });
        }
    }
    out
}

/// Compute every statistic of a positions/tracks table. `bar` advances once per frame (profiles).
pub fn compute(
    positions: &Positions,
    settings: &StatsSettings,
    bar: &ProgressBar,
) -> Result<StatsReport, StatsError> {
    let opts = settings.opts;
    let mut warnings = Vec::new();
    let frame_profs = frame_profiles(positions, &settings.profile, bar)?;
    let profiles = Profiles::new(frame_profs.iter().flat_map(|f| f.rows()).collect());
    let com = centres_of_mass(positions);
    let mut notes = Vec::new();
    let segregation = segregation_time(&com, &opts, &mut warnings, &mut notes);
    let tracked = positions.has_tracks();
    if !tracked {
        warnings.push(
            "no track ids (`particle` column) on every row: displacements, P(dz|phi), sigma(tau) and \
             neighbour statistics need a tracks table from `rims link`"
                .into(),
        );
    }
    let displacements = if tracked { displacements(positions, &frame_profs) } else { Vec::new() };
    if tracked && displacements.is_empty() {
        warnings.push("no particle is tracked over two consecutive cycles: no displacements".into());
    }
    let (mean_dz, dz_given_phi) =
        conditional_dz(&displacements, opts.phi_bins, opts.dz_bins, &mut warnings, &mut notes);
    let (rmsd, rmsd_fit) =
        if tracked { rmsd(positions, &opts, &mut warnings) } else { (Vec::new(), Vec::new()) };
    let dmax = positions.rows.iter().map(|p| p.diameter).fold(0.0, f64::max);
    let neighbour_radius = opts.neighbour_radius.unwrap_or(1.5 * dmax);
    let neighbours = neighbour_rmsd(&displacements, neighbour_radius);
    Ok(StatsReport {
        profiles,
        com,
        segregation,
        displacements,
        mean_dz,
        dz_given_phi,
        rmsd,
        rmsd_fit,
        neighbours,
        neighbour_radius,
        warnings,
        notes,
    })
}

/// One line of `segregation_time.csv`: a quantity, the species it belongs to (if one), its value
/// (empty when unknown) and unit.
#[derive(Default, Serialize)]
struct SegregationRow {
    quantity: &'static str,
    species: Option<Species>,
    #[serde(serialize_with = "opt_display")]
    value: Option<f64>,
    unit: &'static str,
}

impl SegregationTime {
    fn rows(&self) -> Vec<SegregationRow> {
        let row = |quantity, species, value, unit| SegregationRow { quantity, species, value, unit };
        let mut rows = vec![
            row("tolerance", None, Some(self.tolerance), "fraction of the total centre-of-mass change"),
            // A whole number of cycles, which f64's Display writes without a decimal point.
            row("t_s", None, self.t_s.map(f64::from), "cycles"),
        ];
        for s in Species::BOTH {
            rows.push(row("final_com", Some(s), self.final_com[s.index()], "mm"));
        }
        for f in &self.fits {
            for (name, v, unit) in [
                ("exp_tau", f.tau, "cycles"),
                ("exp_z_inf", f.z_inf, "mm"),
                ("exp_amplitude", f.amplitude, "mm"),
                ("exp_rms", f.rms, "mm"),
            ] {
                rows.push(row(name, Some(f.species), Some(v), unit));
            }
        }
        rows
    }
}

/// Write one table atomically, its columns the fields of `R`.
fn write_csv<R: Serialize + Default>(
    path: &Path,
    rows: impl IntoIterator<Item = R>,
) -> Result<(), StatsError> {
    write_atomic(path, |w| write_table(w, R::default(), rows))
        .map_err(|source| StatsError::Write { path: path.to_path_buf(), source })
}

/// Write one CSV per statistic into `dir` (atomically); returns the paths written.
pub fn write_report(dir: &Path, r: &StatsReport) -> Result<Vec<PathBuf>, StatsError> {
    let mut paths = Vec::new();
    let mut file = |name: &str| {
        let p = dir.join(name);
        paths.push(p.clone());
        p
    };
    write_profiles(&file("profiles.csv"), &r.profiles)?;
    write_csv(&file("com.csv"), r.com.iter().copied())?;
    write_csv(&file("segregation_time.csv"), r.segregation.rows())?;
    write_csv(&file("displacements.csv"), r.displacements.iter().copied())?;
    write_csv(&file("mean_dz_phi.csv"), r.mean_dz.iter().copied())?;
    write_csv(&file("dz_given_phi.csv"), r.dz_given_phi.iter().copied())?;
    write_csv(&file("rmsd.csv"), r.rmsd.iter().copied())?;
    write_csv(&file("rmsd_fit.csv"), r.rmsd_fit.iter().copied())?;
    write_csv(&file("neighbour_rmsd.csv"), r.neighbours.iter().copied())?;
    Ok(paths)
}
