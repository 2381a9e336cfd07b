//! The linking figure: each species' measured step lengths against the step model the linker
//! learned (a Gaussian step per axis, so the weighted step length u = √(Σ w_c Δ_c²)/σ̄ follows χ with
//! 3 degrees of freedom), on a log scale so the tail the search radius must cover shows.

use crate::figures::{LegendPosition, LineChart, Mark, Series};
use crate::link::learn::Learned;
use crate::table::{Positions, Species};
use std::collections::HashMap;

/// Histogram bin width in units of σ̄.
const BIN: f64 = 0.25;
/// Fewest steps per species to draw.
const MIN_STEPS: usize = 50;

/// The chart, or why it cannot be drawn.
pub fn step_chart(tracks: &Positions, learned: &Learned) -> Result<LineChart, String> {
    let mut chart = LineChart::new(
        "Steps per cycle against the learned model (median step removed)",
        "step length u = √(Σ w_c Δ_c²) / σ̄ (units of the learned RMS step per axis)",
        "probability density",
    );
    chart.log_y = true;
    chart.legend = LegendPosition::UpperRight;
    // Each track's position per frame.
    let mut last: HashMap<u64, (u32, [f64; 3])> = HashMap::new();
    let mut steps: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    let models = learned.species;
    for p in &tracks.rows {
        let Some(id) = p.particle else { continue };
        let sp = p.species.index();
        if let (Some((f, prev)), Some(m)) = (last.get(&id), models[sp])
            && p.frame == f + 1
        {
            let w = m.weights();
            let u2: f64 = (0..3).map(|c| w[c] * (p.xyz()[c] - prev[c] - m.mean_step[c]).powi(2)).sum();
            steps[sp].push(u2.sqrt() / m.sigma_ref());
        }
        last.insert(id, (p.frame, p.xyz()));
    }
    let mut umax: f64 = 5.0;
    for (sp, s) in steps.iter().enumerate() {
        if s.len() < MIN_STEPS {
            continue;
        }
        let n = s.len() as f64;
        let bins = (s.iter().copied().fold(0.0, f64::max) / BIN).ceil() as usize + 1;
        let mut counts = vec![0usize; bins];
        for &u in s {
            counts[((u / BIN) as usize).min(bins - 1)] += 1;
        }
        let points: Vec<[f64; 2]> = counts
            .iter()
            .enumerate()
            .filter(|(_, c)| **c > 0)
            .map(|(k, &c)| [(k as f64 + 0.5) * BIN, c as f64 / (n * BIN)])
            .collect();
        umax = umax.max(bins as f64 * BIN);
        let name = Species::BOTH[sp].as_str();
        chart.series.push(Series {
            label: format!("{name}: linked steps ({})", s.len()),
            points,
            y_err: None,
            mark: Mark::Points,
            colour: 2 * sp,
        });
        if let Some(m) = models[sp] {
            let r = m.radius / m.sigma_ref();
            chart.series.push(Series {
                label: format!("{name}: search radius ({r:.2} σ̄)"),
                points: vec![[r, 1e-5], [r, 1.0]],
                y_err: None,
                mark: Mark::Dashed,
                colour: 2 * sp,
            });
        }
    }
    if chart.series.is_empty() {
        return Err(format!("fewer than {MIN_STEPS} one-cycle steps of a species with a learned model"));
    }
    // χ₃ density: √(2/π) u² e^(−u²/2).
    let model: Vec<[f64; 2]> = (1..=(umax / 0.05) as usize)
        .map(|k| {
            let u = k as f64 * 0.05;
            [u, (2.0 / std::f64::consts::PI).sqrt() * u * u * (-0.5 * u * u).exp()]
        })
        .filter(|p| p[1] > 1e-6)
        .collect();
    chart.series.push(Series {
        label: "Gaussian steps (χ, 3 degrees of freedom)".into(),
        points: model,
        y_err: None,
        mark: Mark::Line,
        colour: 1,
    });
    chart.y_range = Some((1e-5, 1.0));
    Ok(chart)
}
