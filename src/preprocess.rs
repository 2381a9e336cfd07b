//! Preprocessing of raw scans before location: illumination flattening (laser attenuation and fan-out
//! across the image), de-streaking (stripes along the beam, per-slice drift) and normalisation to
//! particle ≈ 1, liquid ≈ 0. Each step is off, on, or on only when detected (`Auto`).

use crate::volume::Volume;
use ndarray::{Axis, Zip};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Whether particles are darker (RIMS with dyed liquid) or brighter than the liquid, or found out
/// from the scan (both tried, the better fit kept: the default).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Polarity {
    Dark,
    Bright,
    #[default]
    Auto,
}

impl Polarity {
    /// The name used on the command line and in reports.
    pub fn name(&self) -> &'static str {
        match self {
            Polarity::Dark => "dark",
            Polarity::Bright => "bright",
            Polarity::Auto => "auto",
        }
    }
}

/// An optional step: never, always, or when the data show the defect.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Toggle {
    Off,
    On,
    #[default]
    Auto,
}

impl std::fmt::Display for Toggle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Toggle::Off => "off",
            Toggle::On => "on",
            Toggle::Auto => "auto",
        })
    }
}

impl std::str::FromStr for Toggle {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "off" => Ok(Toggle::Off),
            "on" => Ok(Toggle::On),
            "auto" => Ok(Toggle::Auto),
            _ => Err(format!("expected off, on or auto, got {s:?}")),
        }
    }
}

/// Settings of the preprocessing (the pipeline's `[preprocess]` table).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PreprocessSettings {
    pub polarity: Polarity,
    /// Divide out the in-plane illumination map (attenuation along the beam, fan-out).
    pub flatten: Toggle,
    /// Divide out per-line stripes along the beam (x) in each slice; also removes per-slice drift.
    pub destreak: Toggle,
    /// Relative illumination variation above which `Auto` steps switch on.
    pub auto_threshold: f32,
}

impl Default for PreprocessSettings {
    fn default() -> Self {
        Self { polarity: Polarity::Auto, flatten: Toggle::Auto, destreak: Toggle::Auto, auto_threshold: 0.02 }
    }
}

impl PreprocessSettings {
    pub fn validate(&self) -> Result<(), crate::settings::Invalid> {
        crate::settings::positive("auto_threshold", self.auto_threshold as f64).map(|_| ())
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PreprocessError {
    #[error(
        "the stack has no usable contrast: particle and liquid levels {lo:.1} and {hi:.1} grey levels differ by less than 3× the noise ({noise:.2} grey levels)"
    )]
    NoContrast { lo: f32, hi: f32, noise: f32 },
    #[error("the stack is empty")]
    Empty,
}

/// What preprocessing measured and did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PreprocessReport {
    /// Raw grey level of particles and of the liquid.
    pub particle_level: f32,
    pub liquid_level: f32,
    /// Noise standard deviation in raw grey levels (from neighbouring-voxel differences).
    pub noise: f32,
    /// Contrast-to-noise ratio |liquid − particle| / noise.
    pub cnr: f32,
    /// Relative spread (p95/p5 − 1) of the in-plane illumination map, and whether it was divided out.
    pub illumination_spread: f32,
    pub flattened: bool,
    /// Relative standard deviation of the per-line stripe factors, and whether they were divided out.
    pub streak_spread: f32,
    pub destreaked: bool,
    /// The polarity the scan was located with, and the share of the scan's variance left unexplained
    /// by the candidates found as dark and as bright particles (both measured when `Auto`).
    pub polarity: Polarity,
    pub polarity_fit: [f32; 2],
}

/// `Auto` flattening divides the light map out only above this spread (p95/p5 − 1); below it the
/// light is fitted as part of the imaging model.
pub const FLATTEN_AUTO: f32 = 0.6;

/// Means of the two classes of an Otsu split of a sample (lower class first).
fn otsu(sample: &[f32]) -> Option<(f32, f32)> {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in sample {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if hi.is_nan() || lo.is_nan() || hi <= lo {
        return None;
    }
    const BINS: usize = 512;
    let scale = (BINS as f32 - 1.0) / (hi - lo);
    let mut hist = [0u64; BINS];
    for &v in sample {
        hist[((v - lo) * scale) as usize] += 1;
    }
    let centre = |b: usize| lo + (b as f32 + 0.5) / scale;
    let total: u64 = hist.iter().sum();
    let sum_all: f64 = hist.iter().enumerate().map(|(b, &c)| c as f64 * centre(b) as f64).sum();
    let (mut w0, mut s0, mut best, mut best_b) = (0u64, 0.0f64, -1.0f64, 0usize);
    for (b, &c) in hist.iter().enumerate().take(BINS - 1) {
        w0 += c;
        s0 += c as f64 * centre(b) as f64;
        let w1 = total - w0;
        if w0 == 0 || w1 == 0 {
            continue;
        }
        let m0 = s0 / w0 as f64;
        let m1 = (sum_all - s0) / w1 as f64;
        let between = w0 as f64 * w1 as f64 * (m0 - m1).powi(2);
        if between > best {
            best = between;
            best_b = b;
        }
    }
    let t = lo + (best_b as f32 + 1.0) / scale;
    let (mut a, mut na, mut c, mut nc) = (0.0f64, 0u64, 0.0f64, 0u64);
    for &v in sample {
        if v < t {
            a += v as f64;
            na += 1;
        } else {
            c += v as f64;
            nc += 1;
        }
    }
    if na == 0 || nc == 0 {
        return None;
    }
    Some(((a / na as f64) as f32, (c / nc as f64) as f32))
}

/// Robust noise estimate: median absolute difference of neighbouring voxels along x. Edges are a small
/// share of all neighbour pairs, so the median ignores them.
fn noise_sigma(vol: &Volume) -> f32 {
    let (ny, nz, _) = vol.data.dim();
    let step = ((ny * nz) / 4000).max(1);
    let mut diffs: Vec<f32> = Vec::new();
    for line in vol.data.lanes(Axis(2)).into_iter().step_by(step) {
        let mut prev: Option<f32> = None;
        for &v in line.iter() {
            if let Some(p) = prev {
                diffs.push((v - p).abs());
            }
            prev = Some(v);
        }
    }
    sigma_of_differences(&mut diffs)
}

/// σ of Gaussian variables from absolute differences of pairs of them: median |a − b| = 0.6745·√2·σ,
/// robust to the few pairs that straddle an edge. 0 for no pairs.
fn sigma_of_differences(abs_diffs: &mut [f32]) -> f32 {
    if abs_diffs.is_empty() {
        return 0.0;
    }
    let mid = abs_diffs.len() / 2;
    let (_, m, _) = abs_diffs.select_nth_unstable_by(mid, f32::total_cmp);
    *m / (0.6745 * std::f32::consts::SQRT_2)
}

fn spread(values: &mut [f32]) -> f32 {
    let vals: Vec<f32> = values.iter().copied().filter(|v| v.is_finite() && *v > 0.0).collect();
    if vals.len() < 2 {
        return 0.0;
    }
    let mut v = vals;
    v.sort_by(f32::total_cmp);
    let p = |q: f32| v[((v.len() - 1) as f32 * q).round() as usize];
    p(0.95) / p(0.05) - 1.0
}

/// Box-smooth a 2D map (rows × cols) of values with weights, ignoring empty cells.
fn smooth_map(sum: &[f64], count: &[f64], rows: usize, cols: usize, half: usize) -> Vec<f32> {
    // Separable running sums over weighted values and weights.
    let pass = |src: &[f64], rows: usize, cols: usize, along_cols: bool| -> Vec<f64> {
        let mut out = vec![0.0; src.len()];
        let (outer, inner) = if along_cols { (rows, cols) } else { (cols, rows) };
        for o in 0..outer {
            let idx = |i: usize| if along_cols { o * cols + i } else { i * cols + o };
            let mut prefix = vec![0.0; inner + 1];
            for i in 0..inner {
                prefix[i + 1] = prefix[i] + src[idx(i)];
            }
            for i in 0..inner {
                let a = i.saturating_sub(half);
                let b = (i + half + 1).min(inner);
                out[idx(i)] = prefix[b] - prefix[a];
            }
        }
        out
    };
    let s = pass(&pass(sum, rows, cols, true), rows, cols, false);
    let c = pass(&pass(count, rows, cols, true), rows, cols, false);
    s.iter().zip(&c).map(|(s, c)| if *c > 0.0 { (*s / *c) as f32 } else { f32::NAN }).collect()
}

/// What preprocessing measured on a scan, to apply unchanged to any part of it: a scan too big for
/// memory is measured once and located part by part, and every part must be corrected alike.
#[derive(Debug, Clone, PartialEq)]
pub struct Correction {
    /// Raw grey levels of particles and liquid.
    pub particle: f32,
    pub liquid: f32,
    /// The in-plane light map (rows × columns) divided out, when flattening is on.
    pub light_map: Option<Vec<f32>>,
    /// When de-streaking is on: the mean line level each slice's level is taken relative to.
    pub line_level: Option<f32>,
    /// Half-width (lines) of the trend each line's stripe factor is measured against.
    pub trend_half: usize,
    /// Rows and columns of the slices it was measured on (the light map's shape).
    pub rows: usize,
    pub columns: usize,
}

/// Normalise `vol` in place to particle ≈ 1, liquid ≈ 0, flattening illumination and stripes first
/// where asked or detected. `smooth_voxels` is the half-width (voxels) of the illumination-map smoothing,
/// about a small-sphere radius.
pub fn preprocess(
    vol: &mut Volume,
    settings: &PreprocessSettings,
    smooth_voxels: usize,
) -> Result<PreprocessReport, PreprocessError> {
    measure_and_correct(vol, settings, smooth_voxels).map(|(r, _)| r)
}

/// [`preprocess`], also returning what it measured for [`apply`].
pub fn measure_and_correct(
    vol: &mut Volume,
    settings: &PreprocessSettings,
    smooth_voxels: usize,
) -> Result<(PreprocessReport, Correction), PreprocessError> {
    if vol.is_empty() {
        return Err(PreprocessError::Empty);
    }
    let (ny, nz, nx) = vol.data.dim();
    let sample: Vec<f32> = vol.data.iter().step_by(7).copied().collect();
    let Some((m0, m1)) = otsu(&sample) else {
        return Err(PreprocessError::NoContrast { lo: sample[0], hi: sample[0], noise: 0.0 });
    };
    // One code path for both polarities: everything below works with the particle and liquid levels.
    // `Auto` is normalised as dark here; locate tries the other polarity on the result.
    let (particle, liquid) = match settings.polarity {
        Polarity::Dark | Polarity::Auto => (m0, m1),
        Polarity::Bright => (m1, m0),
    };
    let noise = noise_sigma(vol);
    if (m1 - m0) < 3.0 * noise || (m1 - m0) <= f32::EPSILON * m1.abs().max(1.0) {
        return Err(PreprocessError::NoContrast { lo: m0.min(m1), hi: m0.max(m1), noise });
    }
    let is_liquid = liquid_test(particle, liquid);

    // Illumination map over (row, column), averaged over slices and smoothed.
    // Parallel over rows, each summing its slices in order: the result must not depend on how rayon
    // splits the work, or a resumed run would not repeat an uninterrupted one bit for bit.
    let mut sums = vec![0.0f64; nz * nx];
    let mut counts = vec![0.0f64; nz * nx];
    let data = &vol.data;
    sums.par_chunks_mut(nx).zip(counts.par_chunks_mut(nx)).enumerate().for_each(|(k, (s, c))| {
        for j in 0..ny {
            for (i, &v) in data.slice(ndarray::s![j, k, ..]).iter().enumerate() {
                if is_liquid(v) {
                    s[i] += (v - particle) as f64;
                    c[i] += 1.0;
                }
            }
        }
    });
    let mut map = smooth_map(&sums, &counts, nz, nx, smooth_voxels.max(1));
    let total: f64 = sums.iter().sum::<f64>() / counts.iter().sum::<f64>().max(1.0);
    let mean = total as f32;
    for v in map.iter_mut() {
        *v = if v.is_finite() && *v != 0.0 { *v / mean } else { 1.0 };
    }
    let illumination_spread = spread(&mut map.clone());
    // A smooth light map is fitted with the spheres (locate's imaging model), which is exact where
    // this map is not: here the liquid average near sphere surfaces is pulled down by their blurred
    // edges, so dividing by it imprints the packing on the scan. Only light that varies too much for
    // that fit is divided out first.
    let flattened = match settings.flatten {
        Toggle::On => true,
        Toggle::Off => false,
        Toggle::Auto => illumination_spread > FLATTEN_AUTO,
    };
    if flattened {
        flatten(vol, particle, &map);
    }

    // Stripes change from one line to the next; what the packing does to a line's liquid average
    // (edges, few liquid voxels) changes over many lines, as the spheres span them. So the stripe
    // strength is measured from differences of neighbouring lines, and only each line's departure
    // from its neighbours' smooth trend (plus each slice's overall level, the drift) is divided out.
    let half = (smooth_voxels / 2).max(2);
    let (line_factors, trend) = line_trend(vol, particle, liquid, half);
    let mut diffs: Vec<f32> = Vec::new();
    for row in line_factors.chunks(nz) {
        for k in 0..nz.saturating_sub(1) {
            if row[k].is_finite() && row[k + 1].is_finite() {
                diffs.push((row[k + 1] - row[k]).abs());
            }
        }
    }
    let streak_spread = if diffs.len() > 8 { sigma_of_differences(&mut diffs) } else { 0.0 };
    // Noise alone spreads line means by about noise/(contrast·√(liquid voxels per line)).
    let expected = noise / (liquid - particle).abs() / ((nx as f32) * 0.3).sqrt();
    let destreaked = match settings.destreak {
        Toggle::On => true,
        Toggle::Off => false,
        Toggle::Auto => streak_spread > settings.auto_threshold.max(3.0 * expected),
    };
    let line_level = destreaked.then(|| {
        let finite: Vec<f32> = trend.iter().copied().filter(|v| v.is_finite()).collect();
        if finite.is_empty() { 1.0 } else { finite.iter().sum::<f32>() / finite.len() as f32 }
    });
    if let Some(global) = line_level {
        destreak(vol, particle, &line_factors, &trend, global);
    }
    normalise(vol, particle, liquid);
    let report = PreprocessReport {
        particle_level: particle,
        liquid_level: liquid,
        noise,
        cnr: ((liquid - particle).abs() / noise.max(f32::MIN_POSITIVE)).min(1.0e6),
        illumination_spread,
        flattened,
        streak_spread,
        destreaked,
        polarity: if settings.polarity == Polarity::Bright { Polarity::Bright } else { Polarity::Dark },
        polarity_fit: [f32::INFINITY; 2],
    };
    let correction = Correction {
        particle,
        liquid,
        light_map: flattened.then_some(map),
        line_level,
        trend_half: half,
        rows: nz,
        columns: nx,
    };
    Ok((report, correction))
}

/// Correct and normalise `vol` (any part of the scan `c` was measured on, whole slices) as
/// [`measure_and_correct`] did the scan: each slice is treated alone, so a part comes out equal
/// to the same slices of the whole.
pub fn apply(vol: &mut Volume, c: &Correction) {
    if let Some(map) = &c.light_map {
        flatten(vol, c.particle, map);
    }
    if let Some(global) = c.line_level {
        let (line_factors, trend) = line_trend(vol, c.particle, c.liquid, c.trend_half);
        destreak(vol, c.particle, &line_factors, &trend, global);
    }
    normalise(vol, c.particle, c.liquid);
}

/// Liquid voxels: beyond 70 % of the way from the particle to the liquid level.
fn liquid_test(particle: f32, liquid: f32) -> impl Fn(f32) -> bool + Copy + Sync {
    move |v: f32| (v - particle) / (liquid - particle) > 0.7
}

fn flatten(vol: &mut Volume, particle: f32, map: &[f32]) {
    let nx = vol.data.dim().2;
    vol.data.axis_iter_mut(Axis(0)).into_par_iter().for_each(|mut slice| {
        for ((k, i), v) in slice.indexed_iter_mut() {
            *v = particle + (*v - particle) / map[k * nx + i];
        }
    });
}

/// Each (slice, row) line's liquid level relative to the contrast, and its neighbours' trend (the
/// median over ±`half` rows of the same slice).
fn line_trend(vol: &Volume, particle: f32, liquid: f32, half: usize) -> (Vec<f32>, Vec<f32>) {
    let (ny, nz, _) = vol.data.dim();
    let is_liquid = liquid_test(particle, liquid);
    let line_factors: Vec<f32> = vol
        .data
        .lanes(Axis(2))
        .into_iter()
        .map(|line| {
            let (mut s, mut c) = (0.0f64, 0usize);
            for &v in line.iter() {
                if is_liquid(v) {
                    s += (v - particle) as f64;
                    c += 1;
                }
            }
            if c >= 8 { (s / c as f64) as f32 / (liquid - particle) } else { f32::NAN }
        })
        .collect();
    let mut trend = vec![f32::NAN; ny * nz];
    for j in 0..ny {
        let row = &line_factors[j * nz..(j + 1) * nz];
        for k in 0..nz {
            let (a, b) = (k.saturating_sub(half), (k + half + 1).min(nz));
            let mut w: Vec<f32> = row[a..b].iter().copied().filter(|v| v.is_finite()).collect();
            if w.len() >= 3 {
                let mid = w.len() / 2;
                let (_, m, _) = w.select_nth_unstable_by(mid, f32::total_cmp);
                trend[j * nz + k] = *m;
            }
        }
    }
    (line_factors, trend)
}

/// Divide out each line's departure from its trend and each slice's level relative to `global`.
fn destreak(vol: &mut Volume, particle: f32, line_factors: &[f32], trend: &[f32], global: f32) {
    let (ny, nz, _) = vol.data.dim();
    let slice_level: Vec<f32> = (0..ny)
        .map(|j| {
            let t: Vec<f32> = trend[j * nz..(j + 1) * nz].iter().copied().filter(|v| v.is_finite()).collect();
            if t.is_empty() { 1.0 } else { t.iter().sum::<f32>() / t.len() as f32 / global }
        })
        .collect();
    let factors: Vec<f32> = (0..ny * nz)
        .map(|idx| {
            let (f, t) = (line_factors[idx], trend[idx]);
            let ratio = if f.is_finite() && t.is_finite() && t > 0.05 { f / t } else { 1.0 };
            ratio * slice_level[idx / nz]
        })
        .collect();
    Zip::from(vol.data.lanes_mut(Axis(2)))
        .and(&ndarray::ArrayView2::from_shape((ny, nz), &factors).expect("line count"))
        .par_for_each(|mut line, &f| {
            let f = if f.is_finite() && f > 0.05 { f } else { 1.0 };
            line.mapv_inplace(|v| particle + (v - particle) / f);
        });
}

/// Particle → 1, liquid → 0 (for either polarity).
fn normalise(vol: &mut Volume, particle: f32, liquid: f32) {
    let span = liquid - particle;
    vol.data.par_mapv_inplace(|v| (liquid - v) / span);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::VoxelSize;
    use ndarray::Array3;

    fn scene(gradient: f32, streak: f32) -> Volume {
        let (ny, nz, nx) = (8, 40, 60);
        let mut data = Array3::<f32>::zeros((ny, nz, nx));
        for ((j, k, i), v) in data.indexed_iter_mut() {
            let inside = ((i / 10) + (k / 10) + j) % 2 == 0;
            let light = 200.0
                * (-(i as f32) * gradient).exp()
                * (1.0 + streak * (((j * 31 + k * 17) % 7) as f32 - 3.0) / 3.0);
            *v = if inside { 10.0 } else { 10.0 + light } + (((i * 13 + k * 7 + j * 3) % 5) as f32 - 2.0);
        }
        Volume::new(data, VoxelSize::isotropic(0.2).unwrap())
    }

    #[test]
    fn normalises_clean_scene_without_flattening() {
        let mut v = scene(0.0, 0.0);
        let r = preprocess(&mut v, &PreprocessSettings::default(), 5).unwrap();
        assert!(!r.flattened && !r.destreaked, "{r:?}");
        assert!((v.data[[0, 0, 0]] - 1.0).abs() < 0.05);
        assert!(v.data[[0, 0, 15]].abs() < 0.05);
    }

    #[test]
    fn detects_and_removes_gradient_and_streaks() {
        let mut v = scene(0.01, 0.1);
        let r = preprocess(&mut v, &PreprocessSettings::default(), 5).unwrap();
        assert!(r.flattened && r.destreaked, "{r:?}");
        // Liquid voxels at both ends of the beam are now at the same level.
        let near = v.data[[0, 0, 15]];
        let far = v.data[[0, 0, 55]];
        assert!(near.abs() < 0.08 && far.abs() < 0.08, "{near} {far}");
    }

    #[test]
    fn a_part_is_corrected_as_the_same_slices_of_the_whole() {
        let settings = PreprocessSettings { flatten: Toggle::On, destreak: Toggle::On, ..Default::default() };
        let mut whole = scene(0.01, 0.1);
        let (_, c) = measure_and_correct(&mut whole, &settings, 5).unwrap();
        let raw = scene(0.01, 0.1);
        let mut part = Volume::new(raw.data.slice(ndarray::s![2..6, .., ..]).to_owned(), raw.voxel);
        apply(&mut part, &c);
        assert_eq!(part.data, whole.data.slice(ndarray::s![2..6, .., ..]));
    }

    #[test]
    fn flat_stack_has_no_contrast() {
        let mut v = Volume::new(Array3::from_elem((4, 5, 6), 100.0), VoxelSize::isotropic(0.2).unwrap());
        assert!(matches!(
            preprocess(&mut v, &PreprocessSettings::default(), 2),
            Err(PreprocessError::NoContrast { .. })
        ));
    }
}
