//! The cross-experiment figures of a campaign: t_s(Φ) with the theory beside it (the paper's
//! Fig. 2b), σ(τ) of every mixture on one log–log chart and w_s(Φ), w_l(Φ) (Fig. 3b and inset), the
//! intruders' trajectories (Fig. 3a) and φ(z, t) of every experiment on one colour scale.

use super::{Heatmap, LegendPosition, LineChart, Mark, Series, SlopeLine};
use crate::campaign::CrossReport;
use crate::campaign::cross::ExperimentData;
use crate::table::Species;
use std::path::Path;

pub const TIMES: &str = "segregation_time_phi.png";
pub const RMSD: &str = "rmsd_all.png";
pub const VELOCITIES: &str = "velocities_phi.png";
pub const INTRUDERS: &str = "intruders.png";
pub const PHI_PANELS: &str = "phi_maps.png";

fn times_chart(r: &CrossReport) -> Option<LineChart> {
    let mut c =
        LineChart::new("segregation time t_s(Φ)", "global small fraction Φ", "segregation time t_s (cycles)");
    c.legend = LegendPosition::UpperLeft;
    c.x_range = Some((0.0, 1.0));
    // A time without an error is not drawn as an exact one.
    let pts: Vec<(f64, f64, f64)> = r.times.iter().filter_map(|t| Some((t.phi, t.t_s?, t.sigma?))).collect();
    if pts.is_empty() {
        return None;
    }
    c.series.push(Series::points(
        "measured (±1σ)",
        pts.iter().map(|p| [p.0, p.1]).collect(),
        Some(pts.iter().map(|p| p.2).collect()),
        0,
    ));
    if let Some(l) = &r.linear {
        let label = format!("linear fit: {:.1} + {:.1} Φ cycles", l.intercept, l.slope);
        c.series.push(Series::line(&label, vec![[0.0, l.intercept], [1.0, l.intercept + l.slope]], 4));
    }
    if let (Some(i), false) = (r.times_fit.chosen, r.times_fit.curve.is_empty()) {
        let f = &r.times_fit.fits[i];
        let kappa = f.kappa.map(|k| format!(", κ = {k:.2}")).unwrap_or_default();
        let label = format!("theory fitted: {}, S_r = {:.4}{kappa}", f.model.as_str(), f.sr);
        let mut s = Series::line(&label, r.times_fit.curve.iter().map(|&(p, t)| [p, t]).collect(), 1);
        s.mark = Mark::Dashed;
        c.series.push(s);
    }
    if let Some(curve) = &r.imposed_curve {
        c.series.push(Series::line("imposed kinematics", curve.iter().map(|&(p, t)| [p, t]).collect(), 2));
    }
    Some(c)
}

fn rmsd_chart(data: &[ExperimentData]) -> Option<LineChart> {
    let mut c = LineChart::new("rms displacement σ(τ) by mixture", "lag τ (cycles)", "σ (mm)");
    c.log_x = true;
    c.log_y = true;
    // Upper left: σ grows with τ, so that corner is empty; the lower right holds the slopes' names.
    c.legend = LegendPosition::UpperLeft;
    c.size = (960, 660);
    let mut anchor: Option<[f64; 2]> = None;
    for (i, d) in data.iter().enumerate() {
        for s in Species::BOTH {
            let pts: Vec<[f64; 2]> = d
                .rmsd
                .iter()
                .filter(|r| r.species == s && r.sigma > 0.0)
                .map(|r| [f64::from(r.tau), r.sigma])
                .collect();
            if pts.is_empty() {
                continue;
            }
            if anchor.is_none_or(|a| pts[0][1] < a[1]) {
                anchor = Some(pts[0]);
            }
            let mut series = Series::line(&format!("{} {}", d.label, s.as_str()), pts, i);
            series.mark = if s == Species::Small { Mark::LinePoints } else { Mark::Dashed };
            c.series.push(series);
        }
    }
    let [t, s] = anchor?;
    for (slope, text) in [(0.25, "slope ¼"), (0.5, "slope ½")] {
        c.slopes.push(SlopeLine { slope, through: [t, 0.7 * s], label: text.into() });
    }
    Some(c)
}

fn velocity_chart(r: &CrossReport) -> Option<LineChart> {
    let mut c = LineChart::new("segregation velocities w(Φ)", "global small fraction Φ", "w (mm/cycle)");
    c.x_range = Some((0.0, 1.0));
    c.legend = LegendPosition::UpperRight;
    for s in Species::BOTH {
        let rows: Vec<_> = r.velocities.iter().filter(|v| v.species == s && v.w.is_some()).collect();
        if rows.is_empty() {
            continue;
        }
        let colour = super::stats::colour(s);
        let pts = rows.iter().map(|v| [v.phi, v.w.unwrap_or(0.0)]).collect();
        let err = rows
            .iter()
            .map(|v| match (v.w_lo, v.w_hi) {
                (Some(lo), Some(hi)) => 0.5 * (hi - lo).abs(),
                _ => 0.0,
            })
            .collect();
        c.series.push(Series::points(
            &format!("w_{} measured (95 % CI)", &s.as_str()[..1]),
            pts,
            Some(err),
            colour,
        ));
        let truth: Vec<[f64; 2]> = rows.iter().filter_map(|v| Some([v.phi, v.w_truth?])).collect();
        if !truth.is_empty() {
            let mut t =
                Series::line(&format!("w_{} of the true trajectories", &s.as_str()[..1]), truth, colour);
            t.mark = Mark::Dashed;
            c.series.push(t);
        }
    }
    (!c.series.is_empty()).then_some(c)
}

/// The intruder of an experiment: its z(t) and its path in the horizontal plane.
fn intruder_charts(d: &ExperimentData, species: Species) -> [LineChart; 2] {
    let rows: Vec<_> = d.tracks.rows.iter().filter(|p| p.species == species).collect();
    let t0 = d.tracks.rows.first().map_or(0, |p| p.frame);
    let colour = super::stats::colour(species);
    let mut z = LineChart::new(
        &format!("{}: the {} intruder's height", d.label, species.as_str()),
        "time (cycles)",
        "z (mm)",
    );
    z.series.push(Series {
        label: String::new(),
        points: rows.iter().map(|p| [f64::from(p.frame - t0), p.z]).collect(),
        y_err: None,
        mark: Mark::LinePoints,
        colour,
    });
    let mut xy = LineChart::new(&format!("{}: horizontal path", d.label), "x (mm)", "y (mm)");
    let points: Vec<[f64; 2]> = rows.iter().map(|p| [p.x, p.y]).collect();
    // A mm about as long along x as along y, so the path keeps its shape: the plot area of a panel
    // of the intruders' figure is ~1.2 times as wide as it is high.
    let span = |c: usize| {
        let (lo, hi) =
            points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| (l.min(p[c]), h.max(p[c])));
        (0.5 * (lo + hi), hi - lo)
    };
    let ((cx, wx), (cy, wy)) = (span(0), span(1));
    let half = 0.55 * wx.max(wy).max(0.1);
    if cx.is_finite() && cy.is_finite() {
        xy.x_range = Some((cx - 1.2 * half, cx + 1.2 * half));
        xy.y_range = Some((cy - half, cy + half));
    }
    xy.series.push(Series { label: String::new(), points, y_err: None, mark: Mark::LinePoints, colour });
    [z, xy]
}

/// Write every figure that has data into `dir`: (file, caption) written and (file, why) skipped.
pub fn write_figures(
    dir: &Path,
    data: &[ExperimentData],
    r: &CrossReport,
) -> (Vec<(String, String)>, Vec<(String, String)>) {
    let (mut written, mut skipped) = (Vec::new(), Vec::new());
    let mut put = |name: &str, caption: &str, result: Option<Result<(), super::FigureError>>| match result {
        Some(Ok(())) => written.push((name.to_string(), caption.to_string())),
        Some(Err(e)) => skipped.push((name.to_string(), e.to_string())),
        None => skipped.push((name.to_string(), "no data".to_string())),
    };
    put(
        TIMES,
        "segregation time against Φ: measured (±1σ), its linear fit, the theory fitted to these times and (synthetic) the imposed kinematics' prediction",
        times_chart(r).map(|c| c.write(&dir.join(TIMES))),
    );
    put(
        RMSD,
        "σ(τ) of every experiment (small: solid with points, large: dashed) with slopes ¼ and ½",
        rmsd_chart(data).map(|c| c.write(&dir.join(RMSD))),
    );
    put(
        VELOCITIES,
        "segregation velocities w_s(Φ), w_l(Φ) from σ² = D₀τ + w²τ² (95 % bootstrap CI), beside the same fit on the true trajectories",
        velocity_chart(r).map(|c| c.write(&dir.join(VELOCITIES))),
    );
    let mut panels = Vec::new();
    for (d, t) in data.iter().zip(&r.times) {
        let species = match t.species.as_str() {
            "small" => Species::Small,
            "large" => Species::Large,
            _ => continue,
        };
        panels.extend(intruder_charts(d, species));
    }
    put(
        INTRUDERS,
        "each intruder's height against time and its path in the horizontal plane",
        (!panels.is_empty()).then(|| {
            let rows = panels.len() / 2;
            LineChart::write_grid(&dir.join(INTRUDERS), &panels, 2, (1200, 520 * rows as u32))
        }),
    );
    let maps: Vec<Heatmap> = data
        .iter()
        .map(|d| {
            let mut m = Heatmap::from_profiles(
                &d.profiles,
                1.0,
                &format!("{} (Φ = {:.3})", d.label, d.phi),
                "z (mm)",
            );
            m.size = (600, 400);
            m
        })
        .collect();
    let cols = maps.len().min(3);
    let rows = maps.len().div_ceil(cols.max(1));
    put(
        PHI_PANELS,
        "φ(z, t) of every experiment on the same colour scale (0 to 1)",
        (!maps.is_empty()).then(|| {
            Heatmap::write_panels(&dir.join(PHI_PANELS), &maps, cols, (620 * cols as u32, 420 * rows as u32))
        }),
    );
    (written, skipped)
}
