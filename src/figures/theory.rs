//! Segregation-theory figures: predicted φ(z, t) heatmaps (the paper's Fig. 5b, c) and the
//! theoretical per-cycle displacement curves |Δz_ν|/A against φ (its Fig. 4c, d), optionally over
//! measured ⟨Δz⟩(φ) with error bars.

use crate::figures::{Heatmap, LegendPosition, LineChart, Mark, Series};
use crate::theory::{Flux, Solution};

/// The height axis of a predicted heatmap.
#[derive(Debug, Clone, PartialEq)]
pub enum HeightAxis {
    /// ẑ = z/A, as the paper's theoretical panels.
    ZHat,
    /// z in the unit of A (e.g. mm), with A given.
    Height { amplitude: f64, unit: String },
    /// z/h, as the paper's measured panel.
    Relative,
}

/// φ(z, t) of a solution: x = cycle, y per `axis`.
pub fn solution_heatmap(sol: &Solution, axis: &HeightAxis, title: &str) -> Heatmap {
    let height_hat = sol.dz * sol.zhat.len() as f64;
    let (scale, label) = match axis {
        HeightAxis::ZHat => (1.0, "height ẑ = z/A".to_string()),
        HeightAxis::Height { amplitude, unit } => (*amplitude, format!("height z ({unit})")),
        HeightAxis::Relative => (1.0 / height_hat, "relative height z/h".to_string()),
    };
    Heatmap {
        title: title.into(),
        x_label: "time (cycles)".into(),
        y_label: label,
        value_label: "small-particle fraction φ".into(),
        x: (0..sol.phi.len()).map(|t| t as f64).collect(),
        y: sol.zhat.iter().map(|z| z * scale).collect(),
        values: sol.phi.iter().map(|s| s.iter().map(|&v| Some(v.clamp(0.0, 1.0))).collect()).collect(),
        range: (0.0, 1.0),
        size: (900, 520),
        x_edges: None,
        y_secondary: None,
        overlay: Vec::new(),
    }
}

/// One theory curve: a flux at a segregation coefficient, drawn solid or dashed.
#[derive(Debug, Clone, PartialEq)]
pub struct DisplacementModel {
    pub flux: Flux,
    pub sr: f64,
    pub dashed: bool,
}

/// Measured mean displacements per cycle at local φ (|⟨Δz⟩|/A and its standard error).
#[derive(Debug, Clone, PartialEq)]
pub struct MeasuredDisplacement {
    pub phi: Vec<f64>,
    pub dz_over_a: Vec<f64>,
    pub sem: Vec<f64>,
}

/// The two displacement panels, large then small: |Δẑ_l| = S_r F/(1 − φ), |Δẑ_s| = S_r F/φ.
pub fn displacement_charts(
    models: &[DisplacementModel],
    measured: [Option<&MeasuredDisplacement>; 2],
) -> [LineChart; 2] {
    let n = 200;
    let grid: Vec<f64> = (0..=n).map(|i| i as f64 / n as f64).collect();
    let mut out = [
        LineChart::new("large particles", "local small-particle fraction φ", "|Δz_l| / A per cycle"),
        LineChart::new("small particles", "local small-particle fraction φ", "|Δz_s| / A per cycle"),
    ];
    out[0].legend = LegendPosition::UpperLeft;
    out[1].legend = LegendPosition::UpperRight;
    for (panel, chart) in out.iter_mut().enumerate() {
        chart.x_range = Some((0.0, 1.0));
        if let Some(m) = measured[panel] {
            let pts = m.phi.iter().zip(&m.dz_over_a).map(|(p, d)| [*p, d.abs()]).collect();
            chart.series.push(Series::points("measured ⟨Δz⟩", pts, Some(m.sem.clone()), 0));
        }
        for (i, m) in models.iter().enumerate() {
            let pts = grid
                .iter()
                .map(|&p| {
                    let d = if panel == 0 { m.flux.dz_large(m.sr, p) } else { m.flux.dz_small(m.sr, p) };
                    [p, d.abs()]
                })
                .collect();
            let label = format!("{}, S_r = {}", m.flux.label(), m.sr);
            let mut s = Series::line(&label, pts, 1 + i);
            if m.dashed {
                s.mark = Mark::Dashed;
            }
            chart.series.push(s);
        }
        let top = chart
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p[1]))
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max);
        chart.y_range = Some((0.0, if top > 0.0 { 1.15 * top } else { 1.0 }));
    }
    out
}
