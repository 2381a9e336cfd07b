//! Stripes along the beam measured against the fitted model: once the spheres are placed, the light
//! each image line (one slice y, one row z, all x) carries is read where the model knows what the
//! scan should show there — the liquid between spheres for dark particles, the spheres' interiors
//! for bright ones — and the lines' departures from the model's light are divided out. Measured
//! this way the packing does not confound the stripes, as it does for the preprocessing's
//! line-to-line differences (`preprocess`), which a line crossing more glass than its neighbour
//! reads as a stripe.

use ndarray::Array3;
use rayon::prelude::*;

use super::refine::{Model, Sphere};
use crate::geometry::Grid;

/// What the lines' light says.
#[derive(Debug, Clone, PartialEq)]
pub struct StreakFit {
    /// Lines with enough voxels the model is sure of (liquid or interior) to be measured.
    pub lines: usize,
    /// Standard deviation of the lines' light across lines, beyond what the noise gives
    /// (method of moments; 0 when the noise explains it all).
    pub spread: f64,
    /// Root-mean-square standard error of one line's light.
    pub noise: f64,
    /// The lines' scatter as a standard score against the noise alone: (χ² − N)/√(2N).
    pub score: f64,
    /// Relative light of each line, index slice·rows + row (1: as the model), each shrunk towards 1
    /// by its own noise.
    pub factors: Vec<f64>,
    /// What the shrinkage used.
    pub stats: StripeStats,
}

/// The scan-wide statistics each line's light is shrunk with: measured on the part of a scan the
/// model was measured on, and held for every other part, so a line gets the same factor in any part
/// that reads it as in the whole scan.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StripeStats {
    /// Mean light of the lines (the model's light is 1 on average).
    pub mean: f64,
    /// Variance of the lines' light beyond the noise.
    pub true_var: f64,
    /// Noise variance of one voxel of the scan's lit part.
    pub var_voxel: f64,
}

/// What the locate report and the positions' metadata say of the stripes.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StripeSummary {
    /// Lines measured.
    pub lines: usize,
    /// Line-to-line spread of the light beyond the noise, and one line's noise (relative).
    pub spread: f64,
    pub noise: f64,
    /// The scatter's standard score against the noise alone.
    pub score: f64,
    /// The lines' light was divided out and the spheres settled again.
    pub divided: bool,
}

impl StreakFit {
    pub fn summary(&self, divided: bool) -> StripeSummary {
        StripeSummary {
            lines: self.lines,
            spread: self.spread,
            noise: self.noise,
            score: self.score,
            divided,
        }
    }

    /// The scan has stripes: a scatter the noise cannot give (5 standard scores) of at least half
    /// a percent of the light.
    pub fn present(&self) -> bool {
        self.score > 5.0 && self.spread >= 0.005
    }
}

/// Fewest voxels (summed weights) for a line to be measured.
const MIN_VOXELS: f64 = 8.0;

/// The model is sure of a voxel beyond this many effective widths from every sphere's surface.
const CLEAR: f64 = 3.5;

/// Width of the ramp of a voxel's weight, relative to the size of the region it is in.
const RAMP: f64 = 0.1;

/// Measure each line's light against `model` with the spheres `spheres` in place; the shrinkage's
/// statistics are measured too, or `held` ones used.
pub fn measure(
    img: &Array3<f32>,
    grid: &Grid,
    spheres: &[Sphere],
    model: &Model,
    held: Option<StripeStats>,
) -> StreakFit {
    let (ny, nz, nx) = img.dim();
    let ext = grid.extent();
    let [sp, sy] = model.sigma;
    // Dark particles: the light is the liquid's, read outside every sphere's reach. Bright: the
    // particles', read inside each sphere's core.
    let dark = model.dark;
    // Dark: each sphere's region ramps out to 1 + RAMP of its size; bright: in from its core's edge.
    let grow = if dark { 1.0 + RAMP } else { 1.0 };
    let per_slice: Vec<Vec<[f64; 5]>> = (0..ny)
        .into_par_iter()
        .map(|j| {
            let y = grid.y_of_slice(j as f64);
            // (centre, half-axes along x/z and y) of each sphere's region in this slice.
            let near: Vec<([f64; 3], f64, f64)> = spheres
                .iter()
                .filter_map(|s| {
                    let (a, b) = if dark {
                        (s.radius + CLEAR * sp, s.radius + CLEAR * sy)
                    } else {
                        (s.radius - CLEAR * sp, s.radius - CLEAR * sy)
                    };
                    (a > 0.0 && b > 0.0 && (y - s.c[1]).abs() < grow * b).then_some((s.c, a, b))
                })
                .collect();
            // Each voxel's weight: how surely the model knows it is liquid (dark) or interior
            // (bright). It ramps over a tenth of each region's size rather than stepping, so a line's
            // light moves smoothly with the spheres (a part of a scan and the whole then agree).
            let mut weight = vec![0.0f64; nx];
            let dx = grid.voxel.dx();
            (0..nz)
                .map(|k| {
                    let z = grid.z_of_row(k as f64);
                    weight.fill(if dark { 1.0 } else { 0.0 });
                    for &(c, a, b) in &near {
                        let (ey, ez) = ((y - c[1]) / b, (z - c[2]) / a);
                        let q = grow * grow - ey * ey - ez * ez;
                        if q <= 0.0 {
                            continue;
                        }
                        let h = a * q.sqrt();
                        let lo = grid.col_of_x(c[0] - h).ceil().max(0.0) as usize;
                        let hi = (grid.col_of_x(c[0] + h).floor() as i64).min(nx as i64 - 1);
                        for (i, w) in weight.iter_mut().enumerate().take((hi + 1).max(0) as usize).skip(lo) {
                            let ex = ((i as f64 + 0.5) * dx - c[0]) / a;
                            let e2 = ex * ex + ey * ey + ez * ez;
                            // Off the ramp the weight is known without the square root: dark,
                            // inside the grown sphere (e ≤ 1), w.min(0) = 0 as w ≥ 0; bright,
                            // outside the core (e ≥ 1), w is kept. √ is monotone and √1 = 1, so
                            // the weights are the same.
                            *w = if dark {
                                if e2 <= 1.0 {
                                    0.0
                                } else {
                                    w.min(((e2.sqrt() - 1.0) / RAMP).clamp(0.0, 1.0))
                                }
                            } else if e2 >= 1.0 {
                                *w
                            } else {
                                w.max(((1.0 - e2.sqrt()) / RAMP).clamp(0.0, 1.0))
                            };
                        }
                    }
                    // Least squares of the line's light s: value − model without stripes = ∓amp·L·(s − 1).
                    let (mut dl, mut ll, mut dd, mut n, mut w2ll) = (0.0, 0.0, 0.0, 0.0, 0.0);
                    for (i, &v) in img.slice(ndarray::s![j, k, ..]).iter().enumerate() {
                        let w = weight[i];
                        if w == 0.0 {
                            continue;
                        }
                        let p = [(i as f64 + 0.5) * dx, y, z];
                        // The lit part: dark, offset + amp − value = amp·L·s; bright, value − offset.
                        let d =
                            if dark { model.offset + model.amp - v as f64 } else { v as f64 - model.offset };
                        let l = model.lit(p, ext).abs();
                        dl += w * d * l;
                        ll += w * l * l;
                        dd += w * d * d;
                        n += w;
                        w2ll += w * w * l * l;
                    }
                    [dl, ll, dd, n, w2ll]
                })
                .collect()
        })
        .collect();
    let lines = ny * nz;
    // Per line: light s = Σw·d·l / Σw·l² (l = amp·L), whose variance is σ²·Σw²l²/(Σw·l²)² = σ²/ℓ
    // (ℓ the line's effective Σl²), and the line's residual variance per voxel.
    let est: Vec<Option<(f64, f64, f64)>> = per_slice
        .iter()
        .flatten()
        .map(|&[dl, ll, dd, n, w2ll]| {
            (n >= MIN_VOXELS && ll > 0.0 && w2ll > 0.0)
                .then(|| (dl / ll, ll * ll / w2ll, (dd - dl * dl / ll).max(0.0) / (n - 1.0)))
        })
        .collect();
    let used: Vec<(f64, f64, f64)> = est.iter().flatten().copied().collect();
    let none = StreakFit {
        lines: used.len(),
        spread: 0.0,
        noise: 0.0,
        score: 0.0,
        factors: vec![1.0; lines],
        stats: StripeStats { mean: 1.0, true_var: 0.0, var_voxel: 0.0 },
    };
    // Too few lines to measure the scan's statistics (held ones serve any number).
    if used.is_empty() || (used.len() < 10 && held.is_none()) {
        return none;
    }
    // The noise of a voxel, pooled over the lines (within-line scatter: stripes do not enter it).
    let var_voxel =
        held.map_or_else(|| used.iter().map(|u| u.2).sum::<f64>() / used.len() as f64, |h| h.var_voxel);
    // A noise-free scan (or one fitted exactly) has no scatter to weigh lines by.
    if !(var_voxel > 0.0 && var_voxel.is_finite()) {
        return none;
    }
    let var_of = |ll: f64| var_voxel / ll;
    let w_sum: f64 = used.iter().map(|u| 1.0 / var_of(u.1)).sum();
    let mean = held.map_or_else(|| used.iter().map(|u| u.0 / var_of(u.1)).sum::<f64>() / w_sum, |h| h.mean);
    if !(mean > 0.0 && mean.is_finite()) {
        return none;
    }
    let n = used.len() as f64;
    let chi2: f64 = used.iter().map(|u| (u.0 - mean).powi(2) / var_of(u.1)).sum();
    let score = (chi2 - n) / (2.0 * n).sqrt();
    let raw = used.iter().map(|u| (u.0 - mean).powi(2)).sum::<f64>() / n;
    let noise2 = used.iter().map(|u| var_of(u.1)).sum::<f64>() / n;
    let true_var = held.map_or((raw - noise2).max(0.0), |h| h.true_var);
    // Each line shrunk towards the mean by its own noise (the best linear guess of its light).
    let factors = est
        .iter()
        .map(|e| match e {
            Some((s, ll, _)) => {
                let v = var_of(*ll);
                let w = if true_var > 0.0 { true_var / (true_var + v) } else { 0.0 };
                (mean + w * (s - mean)) / mean
            }
            None => 1.0,
        })
        .collect();
    StreakFit {
        lines: used.len(),
        spread: true_var.sqrt() / mean.abs().max(1e-12),
        noise: noise2.sqrt() / mean.abs().max(1e-12),
        score,
        factors,
        stats: StripeStats { mean, true_var, var_voxel },
    }
}

/// Divide each line's light out of the scan (what the model's light already says is kept).
pub fn divide_out(img: &mut Array3<f32>, model: &Model, fit: &StreakFit) {
    let nz = img.dim().1;
    let (offset, amp, dark) = (model.offset as f32, model.amp as f32, model.dark);
    img.axis_iter_mut(ndarray::Axis(0)).into_par_iter().enumerate().for_each(|(j, mut slice)| {
        for (k, mut line) in slice.axis_iter_mut(ndarray::Axis(0)).enumerate() {
            let f = fit.factors[j * nz + k] as f32;
            if f == 1.0 || f <= 0.0 {
                continue;
            }
            line.mapv_inplace(|v| {
                if dark { offset + amp - (offset + amp - v) / f } else { offset + (v - offset) / f }
            });
        }
    });
}
