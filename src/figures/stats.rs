//! Figures of the statistics stage (SCIENCE.md §5, the paper's Figs. 2–4): the φ(z, t) map, the
//! centres of mass against cycle, P(Δz | φ) maps with the conditional mean over them, |⟨Δz⟩|(φ)
//! with error bars (optionally with the theory's curves), and σ(τ) on log–log axes with its fit
//! and the ¼ and ½ slopes. Each builder returns the figure or, when the statistic behind it has too
//! little data, a [`Skipped`] saying why; [`write_figures`] writes every figure it can as a PNG.

use crate::figures::theory::{DisplacementModel, MeasuredDisplacement, displacement_charts};
use crate::figures::{FigureError, Heatmap, LegendPosition, LineChart, Mark, Series, SlopeLine};
use crate::stats::{DzHistRow, PhiBinStat, StatsReport};
use crate::table::{Profiles, Species};
use std::path::{Path, PathBuf};

/// A figure that was not drawn because its statistic lacks data.
#[derive(Debug, Clone, PartialEq)]
pub struct Skipped {
    /// File name the figure would have had.
    pub figure: &'static str,
    pub reason: String,
}

/// Options of the statistics figures.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StatsFigureOptions {
    /// Bed height h (mm) for the z/h axis; default: estimated from the first frame's profile.
    pub bed_height: Option<f64>,
    /// Grain displacement amplitude A (mm): when given, |⟨Δz⟩| is drawn in units of A with the
    /// theory curves of `models`; otherwise in mm per cycle, without theory.
    pub amplitude: Option<f64>,
    pub models: Vec<DisplacementModel>,
}

/// What [`write_figures`] did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FiguresWritten {
    pub written: Vec<PathBuf>,
    pub skipped: Vec<Skipped>,
}

pub const PHI_MAP: &str = "phi_map.png";
pub const COM: &str = "com.png";
pub const DZ_MAP_SMALL: &str = "dz_given_phi_small.png";
pub const DZ_MAP_LARGE: &str = "dz_given_phi_large.png";
pub const MEAN_DZ: &str = "mean_dz_phi.png";
pub const RMSD: &str = "rmsd.png";

fn skip(figure: &'static str, reason: impl Into<String>) -> Skipped {
    Skipped { figure, reason: reason.into() }
}

/// Top of the bed (mm) in the first frame: the upper edge of the highest bin holding at least half
/// the median solid fraction of the occupied bins. None without solids.
pub fn bed_height(profiles: &Profiles) -> Option<f64> {
    let (_, rows) = profiles.frames().next()?;
    let total = |r: &crate::table::ProfileRow| r.nu_small.unwrap_or(0.0) + r.nu_large.unwrap_or(0.0);
    let mut occupied: Vec<f64> = rows.iter().map(total).filter(|&v| v > 0.0).collect();
    if occupied.is_empty() {
        return None;
    }
    occupied.sort_by(f64::total_cmp);
    let median = occupied[occupied.len() / 2];
    let half = if rows.len() > 1 { 0.5 * (rows[1].z - rows[0].z) } else { rows[0].z };
    rows.iter().rev().find(|r| total(r) >= 0.5 * median).map(|r| r.z + half)
}

/// φ(z, t): height in mm on the left, z/h on the right, cycles along x.
pub fn phi_heatmap(r: &StatsReport, bed_height: Option<f64>) -> Result<Heatmap, Skipped> {
    if r.profiles.rows.is_empty() {
        return Err(skip(PHI_MAP, "no profiles (empty table)"));
    }
    if r.profiles.rows.iter().all(|p| p.phi.is_none()) {
        return Err(skip(PHI_MAP, "no height bin holds solids"));
    }
    let mut h = Heatmap::from_profiles(&r.profiles, 1.0, "small-particle fraction φ(z, t)", "height z (mm)");
    if let Some(bed) = bed_height.or_else(|| bed_height_of(r)) {
        h.y_secondary = Some((1.0 / bed, format!("relative height z/h (h = {bed:.1} mm)")));
    }
    h.size = (1000, 560);
    Ok(h)
}

fn bed_height_of(r: &StatsReport) -> Option<f64> {
    bed_height(&r.profiles).filter(|h| *h > 0.0)
}

fn label(s: Species) -> &'static str {
    match s {
        Species::Small => "small",
        Species::Large => "large",
    }
}

/// Colour of a species in every figure: small blue, large vermillion (Okabe–Ito).
pub(super) fn colour(s: Species) -> usize {
    match s {
        Species::Small => 1,
        Species::Large => 2,
    }
}

/// Centres of mass of both sizes against cycle, with their exponential fits and t_s.
pub fn com_chart(r: &StatsReport) -> Result<LineChart, Skipped> {
    if r.com.is_empty() {
        return Err(skip(COM, "no centres of mass (empty table)"));
    }
    let mut c = LineChart::new("centres of mass", "time (cycles)", "centre-of-mass height z_c (mm)");
    // Small spheres start on top and sink, large ones rise from below: the top right clears.
    c.legend = LegendPosition::UpperRight;
    c.size = (900, 560);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in Species::BOTH {
        let pts: Vec<[f64; 2]> =
            r.com.iter().filter(|c| c.species == s).map(|c| [f64::from(c.frame), c.z_com]).collect();
        if pts.is_empty() {
            continue;
        }
        for p in &pts {
            lo = lo.min(p[1]);
            hi = hi.max(p[1]);
        }
        let t0 = pts[0][0];
        let t1 = pts[pts.len() - 1][0];
        let mut series = Series::line(&format!("{} spheres", label(s)), pts, colour(s));
        series.mark = Mark::LinePoints;
        c.series.push(series);
        if let Some(f) = r.segregation.fits.iter().find(|f| f.species == s) {
            let n = 100;
            let fit = (0..=n)
                .map(|i| {
                    let t = t0 + (t1 - t0) * i as f64 / n as f64;
                    [t, f.z_inf + f.amplitude * (-(t - t0) / f.tau).exp()]
                })
                .collect();
            let mut fs = Series::line(&format!("exp. fit, τ = {:.1} cycles", f.tau), fit, colour(s));
            fs.mark = Mark::Dashed;
            c.series.push(fs);
        }
    }
    let (first, last) = r.com.iter().fold((u32::MAX, 0), |(a, b), c| (a.min(c.frame), b.max(c.frame)));
    if first == last {
        // One frame: a cycle either side rather than a sliver of one.
        c.x_range = Some((f64::from(first) - 1.0, f64::from(first) + 1.0));
    }
    if let Some(ts) = r.segregation.t_s {
        let t = f64::from(ts);
        let mut v = Series::line(&format!("t_s = {ts} cycles"), vec![[t, lo], [t, hi]], 0);
        v.mark = Mark::Dashed;
        c.series.push(v);
    }
    Ok(c)
}

fn rows_of<T: Copy>(v: &[T], s: Species, sp: impl Fn(&T) -> Species) -> Vec<T> {
    v.iter().filter(|x| sp(x) == s).copied().collect()
}

/// P(Δz | φ) of one size as a map over (φ, Δz), each φ column a density in Δz, with ⟨Δz⟩(φ) ±
/// its standard error drawn over it (and the theory's Δz(φ) when `opts` gives A and models).
pub fn dz_map(r: &StatsReport, species: Species, opts: &StatsFigureOptions) -> Result<Heatmap, Skipped> {
    let name = match species {
        Species::Small => DZ_MAP_SMALL,
        Species::Large => DZ_MAP_LARGE,
    };
    let hist: Vec<DzHistRow> = rows_of(&r.dz_given_phi, species, |h| h.species);
    let means: Vec<PhiBinStat> = rows_of(&r.mean_dz, species, |m| m.species);
    if hist.is_empty() || means.is_empty() {
        return Err(skip(name, format!("no P(dz|phi) for {} spheres", label(species))));
    }
    // Columns: the φ bins in order (one per ⟨Δz⟩ row; ties can repeat a column's limits), rows:
    // the Δz bins, the same in every column.
    let per = hist.len() / means.len();
    if per == 0 || per * means.len() != hist.len() {
        return Err(skip(name, "P(dz|phi) table is not a full grid"));
    }
    let cols: Vec<(f64, f64)> = hist.chunks(per).map(|c| (c[0].phi_lo, c[0].phi_hi)).collect();
    let mut edges = vec![cols[0].0];
    for w in cols.windows(2) {
        edges.push(0.5 * (w[0].1 + w[1].0));
    }
    edges.push(cols[cols.len() - 1].1);
    if edges[edges.len() - 1] <= edges[0] {
        return Err(skip(name, format!("local phi of the {} spheres does not vary", label(species))));
    }
    let y: Vec<f64> = hist[..per].iter().map(|h| 0.5 * (h.dz_lo + h.dz_hi)).collect();
    let values: Vec<Vec<Option<f64>>> =
        hist.chunks(per).map(|c| c.iter().map(|h| Some(h.density)).collect()).collect();
    let top = hist.iter().map(|h| h.density).fold(0.0, f64::max);
    let x: Vec<f64> = edges.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
    let mut overlay = vec![Series {
        label: "⟨Δz⟩ ± standard error".into(),
        points: means.iter().map(|m| [m.phi_mean, m.dz_mean]).collect(),
        y_err: Some(means.iter().map(|m| m.dz_sem.unwrap_or(0.0)).collect()),
        mark: Mark::LinePoints,
        colour: 2,
    }];
    if let Some(a) = opts.amplitude {
        for (i, m) in opts.models.iter().enumerate() {
            let pts = (0..=100)
                .map(|k| {
                    let phi = edges[0] + (edges[edges.len() - 1] - edges[0]) * k as f64 / 100.0;
                    [phi, a * m.flux.dz(species, m.sr, phi)]
                })
                .collect();
            let mut s = Series::line(&format!("theory: {}, S_r = {}", m.flux.label(), m.sr), pts, 6 - i % 2);
            s.mark = Mark::Dashed;
            overlay.push(s);
        }
    }
    Ok(Heatmap {
        title: format!("P(Δz | φ), {} spheres", label(species)),
        x_label: "local small-particle fraction φ".into(),
        y_label: "vertical displacement per cycle Δz (mm)".into(),
        value_label: "P(Δz | φ) (1/mm)".into(),
        x,
        y,
        values,
        range: (0.0, nice_ceiling(top)),
        size: (1000, 600),
        x_edges: Some(edges),
        y_secondary: None,
        overlay,
    })
}

/// The next multiple of ½ × a power of ten at or above `v` (1 for v ≤ 0), so the colour bar ends
/// on a label.
fn nice_ceiling(v: f64) -> f64 {
    if !(v > 0.0 && v.is_finite()) {
        return 1.0;
    }
    let step = 0.5 * 10f64.powf(v.log10().floor());
    (v / step - 1e-9).ceil() * step
}

/// |⟨Δz⟩|(φ) with standard errors, large and small side by side; in units of A with the theory's
/// curves when `opts.amplitude` is given, else in mm per cycle.
pub fn mean_dz_charts(r: &StatsReport, opts: &StatsFigureOptions) -> Result<[LineChart; 2], Skipped> {
    let scale = opts.amplitude.unwrap_or(1.0);
    let measured = [Species::Large, Species::Small].map(|s| {
        let m = rows_of(&r.mean_dz, s, |m| m.species);
        (!m.is_empty()).then(|| MeasuredDisplacement {
            phi: m.iter().map(|b| b.phi_mean).collect(),
            dz_over_a: m.iter().map(|b| b.dz_mean / scale).collect(),
            sem: m.iter().map(|b| b.dz_sem.unwrap_or(0.0) / scale).collect(),
        })
    });
    if measured.iter().all(Option::is_none) {
        return Err(skip(MEAN_DZ, "no <dz>(phi) for either size"));
    }
    let models: &[DisplacementModel] = if opts.amplitude.is_some() { &opts.models } else { &[] };
    let mut charts = displacement_charts(models, [measured[0].as_ref(), measured[1].as_ref()]);
    for (chart, (m, name)) in charts.iter_mut().zip(measured.iter().zip(["l", "s"])) {
        chart.y_label = match opts.amplitude {
            Some(a) => format!("|⟨Δz_{name}⟩| / A per cycle (A = {a:.1} mm)"),
            None => format!("|⟨Δz_{name}⟩| per cycle (mm)"),
        };
        // Room for the error bars too.
        if let Some(m) = m {
            let top = m.dz_over_a.iter().zip(&m.sem).map(|(d, e)| d.abs() + e).fold(0.0, f64::max);
            if let Some((lo, hi)) = chart.y_range
                && top * 1.1 > hi
            {
                chart.y_range = Some((lo, top * 1.15));
            }
        }
    }
    Ok(charts)
}

/// σ(τ) of both sizes on log–log axes with bootstrap 95 % intervals (drawn as symmetric bars of the
/// interval's half-width), the fits σ² = D₀τ + w²τ², and reference slopes ¼ and ½.
pub fn rmsd_chart(r: &StatsReport) -> Result<LineChart, Skipped> {
    if !r.rmsd.iter().any(|s| s.sigma > 0.0) {
        return Err(skip(RMSD, "no sigma(tau) (needs tracks over at least 2 frames)"));
    }
    let mut c = LineChart::new("rms displacement σ(τ)", "lag τ (cycles)", "rms displacement σ (mm)");
    c.log_x = true;
    c.log_y = true;
    c.legend = LegendPosition::LowerRight;
    c.size = (900, 620);
    let mut anchor: Option<[f64; 2]> = None;
    let tau_max = r.rmsd.iter().map(|s| s.tau).max().unwrap_or(1).max(1) as f64;
    for s in Species::BOTH {
        let rows: Vec<_> = r.rmsd.iter().filter(|x| x.species == s && x.sigma > 0.0).collect();
        if rows.is_empty() {
            continue;
        }
        let pts: Vec<[f64; 2]> = rows.iter().map(|x| [f64::from(x.tau), x.sigma]).collect();
        let err = rows.iter().map(|x| 0.5 * (x.sigma_hi - x.sigma_lo).abs()).collect();
        if anchor.is_none_or(|a| pts[0][1] < a[1]) {
            anchor = Some(pts[0]);
        }
        c.series.push(Series::points(&format!("{} spheres (95 % CI)", label(s)), pts, Some(err), colour(s)));
        if let Some(f) = r.rmsd_fit.iter().find(|f| f.species == s) {
            let fit: Vec<[f64; 2]> = (0..=60)
                .map(|i| {
                    let t = tau_max.powf(i as f64 / 60.0);
                    [t, (f.d0 * t + f.w2 * t * t).max(0.0).sqrt()]
                })
                .filter(|p| p[1] > 0.0)
                .collect();
            let label = format!("fit: D₀ = {:.3} mm²/cycle, w = {:.3} mm/cycle", f.d0, f.w.unwrap_or(0.0));
            c.series.push(Series::line(&label, fit, colour(s)));
        }
    }
    if let Some([t, s]) = anchor {
        // Below the data so the guides do not hide it.
        for (slope, text) in [(0.25, "slope ¼"), (0.5, "slope ½")] {
            c.slopes.push(SlopeLine { slope, through: [t, 0.8 * s], label: text.into() });
        }
    }
    if tau_max <= 1.0 {
        c.x_range = Some((0.7, 1.4));
    }
    Ok(c)
}

/// Write every figure that has data into `dir` (atomically), next to the CSVs of
/// [`crate::stats::write_report`]. Figures without data are listed in `skipped`, not errors.
pub fn write_figures(
    dir: &Path,
    r: &StatsReport,
    opts: &StatsFigureOptions,
) -> Result<FiguresWritten, FigureError> {
    let mut out = FiguresWritten::default();
    let done = |name: &str, res: Result<(), FigureError>, out: &mut FiguresWritten| {
        res.map(|()| out.written.push(dir.join(name)))
    };
    match phi_heatmap(r, opts.bed_height) {
        Ok(h) => done(PHI_MAP, h.write(&dir.join(PHI_MAP)), &mut out)?,
        Err(s) => out.skipped.push(s),
    }
    match com_chart(r) {
        Ok(c) => done(COM, c.write(&dir.join(COM)), &mut out)?,
        Err(s) => out.skipped.push(s),
    }
    for (s, name) in [(Species::Small, DZ_MAP_SMALL), (Species::Large, DZ_MAP_LARGE)] {
        match dz_map(r, s, opts) {
            Ok(h) => done(name, h.write(&dir.join(name)), &mut out)?,
            Err(s) => out.skipped.push(s),
        }
    }
    match mean_dz_charts(r, opts) {
        Ok(c) => done(MEAN_DZ, LineChart::write_panels(&dir.join(MEAN_DZ), &c, (1500, 600)), &mut out)?,
        Err(s) => out.skipped.push(s),
    }
    match rmsd_chart(r) {
        Ok(c) => done(RMSD, c.write(&dir.join(RMSD)), &mut out)?,
        Err(s) => out.skipped.push(s),
    }
    Ok(out)
}
