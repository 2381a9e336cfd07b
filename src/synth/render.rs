//! Laser-sheet images of a sphere scene: one voxel grid filling the box, each voxel's value from the
//! share of its volume inside spheres, then the imaging effects, each a switchable step.
//!
//! The model, in the order applied (grey values as fractions of full scale until the last step):
//! 1. coverage c ∈ [0, 1] per voxel, its partial volume inside spheres: the exact share of the voxel
//!    box below the tangent plane at the voxel centre's depth s (a piecewise cubic in s, see
//!    `plane_coverage`), with the plane moved in by σ²/R (σ² the variance of the voxel's extent
//!    along the normal), the first-order curvature term. The coverage sums to the sphere volume
//!    (to ~1e-4) and every voxel is within ~1 % of its exact partial volume (tests check both), so
//!    edges sit where the spheres are to ≪ 0.1 voxel for isotropic and anisotropic voxels;
//! 2. emission E = 1 − c (dyed liquid glows, glass is dark) or E = c with `bright`;
//! 3. sheet thickness: Gaussian blur of E along y (σ = `sheet_sigma` mm);
//! 4. optical blur: Gaussian blur of E in the slice plane, x and z (σ = `blur_sigma` mm);
//! 5. illumination: the beam runs along +x from x = 0; intensity exp(−x/`attenuation`) times
//!    `fan`/(`fan` + x) for a sheet fanning out from a line source `fan` mm before the box, times
//!    streaks 1 + A·g(y, z) constant along x (g: unit-variance Gaussian noise smoothed over `width` mm
//!    in y and z);
//! 6. value = dark_level + (lit_level − dark_level)·illumination·E;
//! 7. shot noise: Poisson with `photons` photons at the lit level; read noise: Gaussian of σ
//!    `read_noise` (fraction of full scale);
//! 8. scaled to 8 or 16 bits, rounded and clamped, so the returned volume equals what is written.

use crate::geometry::{BoxMm, Grid, VoxelSize};
use crate::io::stack::BitDepth;
use crate::synth::{Sphere, SynthError};
use crate::volume::Volume;
use indicatif::ProgressBar;
use ndarray::Array3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Streaks along the beam: multiplicative stripes constant along x.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Streaks {
    /// Standard deviation of the stripe multiplier (0.05 = ±5 % rms).
    pub amplitude: f64,
    /// Correlation width of the stripes across the beam, in y and z (mm).
    pub width: f64,
}

/// Imaging effects. `None` (or `false`) switches an effect off; [`Effects::clean`] has all off.
/// Lengths in mm, grey levels as fractions of full scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Effects {
    /// Bright particles in dark liquid instead of dark particles in bright liquid.
    #[serde(default)]
    pub bright: bool,
    /// Output bit depth.
    pub bits: BitDepth,
    /// Grey level of what does not glow (glass in dyed liquid), fraction of full scale.
    pub dark_level: f64,
    /// Grey level of what glows, at full illumination, fraction of full scale.
    pub lit_level: f64,
    /// Laser-sheet σ along y (mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sheet_sigma: Option<f64>,
    /// In-plane optical blur σ along x and z (mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub blur_sigma: Option<f64>,
    /// Attenuation length L of the beam along x (mm): intensity exp(−x/L).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attenuation: Option<f64>,
    /// Distance (mm) from the sheet's virtual line source to x = 0: intensity fan/(fan + x).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fan: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub streaks: Option<Streaks>,
    /// Photon count at the lit level (Poisson shot noise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub photons: Option<f64>,
    /// Gaussian read noise σ, fraction of full scale.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub read_noise: Option<f64>,
}

/// Default levels: glass at 15 %, lit liquid at 80 % of full scale (contrast 0.65, head room for noise).
pub const DARK_LEVEL: f64 = 0.15;
pub const LIT_LEVEL: f64 = 0.80;
/// Default effect parameters (mm), chosen for 0.2 mm voxels: sheet and optical σ half a voxel,
/// 23 % intensity loss across a 51 mm box, 4 % rms streaks 0.4 mm wide, contrast-to-noise 10.
pub const SHEET_SIGMA: f64 = 0.1;
pub const BLUR_SIGMA: f64 = 0.1;
pub const ATTENUATION: f64 = 200.0;
pub const STREAK_AMPLITUDE: f64 = 0.04;
pub const STREAK_WIDTH: f64 = 0.4;
pub const CNR: f64 = 10.0;

impl Default for Effects {
    fn default() -> Self {
        Self::realistic()
    }
}

impl Effects {
    /// No blur, no illumination effects, no noise: the ideal partial-volume image (16-bit).
    pub fn clean() -> Self {
        Self {
            bright: false,
            bits: BitDepth::Sixteen,
            dark_level: DARK_LEVEL,
            lit_level: LIT_LEVEL,
            sheet_sigma: None,
            blur_sigma: None,
            attenuation: None,
            fan: None,
            streaks: None,
            photons: None,
            read_noise: None,
        }
    }

    /// Moderate, realistic effects (the constants above), 8-bit like most RIMS cameras' output.
    pub fn realistic() -> Self {
        Self {
            bits: BitDepth::Eight,
            sheet_sigma: Some(SHEET_SIGMA),
            blur_sigma: Some(BLUR_SIGMA),
            attenuation: Some(ATTENUATION),
            streaks: Some(Streaks { amplitude: STREAK_AMPLITUDE, width: STREAK_WIDTH }),
            ..Self::clean()
        }
        .with_cnr(CNR)
    }

    /// Set shot and read noise so the contrast (lit − dark level) over the noise σ at the lit level
    /// is `cnr`, half of the noise variance from photon statistics and half from the read-out.
    /// A non-finite or non-positive `cnr` is caught by [`Effects::validate`].
    pub fn with_cnr(self, cnr: f64) -> Self {
        let sigma = (self.lit_level - self.dark_level).abs() / cnr;
        let part = sigma / std::f64::consts::SQRT_2;
        Self { photons: Some((self.lit_level / part).powi(2)), read_noise: Some(part), ..self }
    }

    /// Contrast over noise σ at the lit level, as these settings give it (infinite without noise).
    pub fn cnr(&self) -> f64 {
        let shot = self.photons.map_or(0.0, |n| self.lit_level * self.lit_level / n);
        let read = self.read_noise.map_or(0.0, |r| r * r);
        (self.lit_level - self.dark_level).abs() / (shot + read).sqrt()
    }

    /// Check every parameter; the error names the one at fault.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |name: &'static str, value: f64, why: &str| {
            Err(SynthError::Invalid { name, value: value.to_string(), why: why.to_string() })
        };
        for (name, v) in [("dark_level", self.dark_level), ("lit_level", self.lit_level)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return bad(name, v, "grey level must lie in [0, 1] (fraction of full scale)");
            }
        }
        if self.lit_level <= self.dark_level {
            return bad("lit_level", self.lit_level, "must be above dark_level (no contrast otherwise)");
        }
        let lengths = [
            ("sheet", self.sheet_sigma),
            ("blur", self.blur_sigma),
            ("attenuation", self.attenuation),
            ("fan", self.fan),
            ("streak width", self.streaks.map(|s| s.width)),
        ];
        for (name, v) in lengths {
            if let Some(v) = v
                && !(v.is_finite() && v > 0.0)
            {
                return bad(
                    name,
                    v,
                    "must be a finite length > 0 (mm); leave it out to switch the effect off",
                );
            }
        }
        if let Some(s) = self.streaks
            && !(s.amplitude.is_finite() && (0.0..=1.0).contains(&s.amplitude))
        {
            return bad("streaks", s.amplitude, "amplitude must lie in [0, 1]");
        }
        if let Some(n) = self.photons
            && !(n.is_finite() && n >= 1.0)
        {
            return bad("photons", n, "photon count must be ≥ 1");
        }
        if let Some(r) = self.read_noise
            && !(r.is_finite() && (0.0..=1.0).contains(&r))
        {
            return bad("read_noise", r, "must lie in [0, 1] (fraction of full scale)");
        }
        Ok(())
    }
}

/// The voxel grid that fills `bx` with voxels of `voxel` (counts rounded to the nearest voxel).
pub fn scene_grid(bx: BoxMm, voxel: VoxelSize) -> Grid {
    let [nx, ny, nz] = bx.voxels(voxel);
    Grid::new(voxel, nx, ny, nz)
}

/// Render `spheres` on `grid` with `effects`; noise and streaks are reproducible from `seed`
/// (independent of the number of threads). Advances `bar` by one step per slice for rasterising and
/// one per slice for illumination and noise.
pub fn render(
    spheres: &[Sphere],
    grid: &Grid,
    effects: &Effects,
    seed: u64,
    bar: &ProgressBar,
) -> Result<Volume, SynthError> {
    effects.validate()?;
    let (ny, nz, nx) = grid.shape();
    bar.set_length(2 * ny as u64);
    let mut data = coverage(spheres, grid, bar);
    // Coverage → emission.
    let plane = nz * nx;
    let flat = data.as_slice_mut().expect("fresh arrays are contiguous");
    flat.par_iter_mut().for_each(|v| *v = if effects.bright { *v } else { 1.0 - *v });
    let d = grid.voxel;
    if let Some(s) = effects.sheet_sigma {
        data = blur_slices(&data, &gaussian_kernel(s / d.dy()));
    }
    if let Some(s) = effects.blur_sigma {
        let (kx, kz) = (gaussian_kernel(s / d.dx()), gaussian_kernel(s / d.dz()));
        let flat = data.as_slice_mut().expect("contiguous");
        flat.par_chunks_mut(plane).for_each(|slice| blur_plane(slice, nz, nx, &kz, &kx));
    }
    let beam: Vec<f32> = (0..nx)
        .map(|i| {
            let x = grid.x_of_col(i as f64);
            let att = effects.attenuation.map_or(1.0, |l| (-x / l).exp());
            let fan = effects.fan.map_or(1.0, |f| f / (f + x));
            (att * fan) as f32
        })
        .collect();
    let streaks = effects.streaks.map(|s| streak_field(grid, s, seed));
    let max = effects.bits.max_value();
    let (dark, span) = (effects.dark_level as f32, (effects.lit_level - effects.dark_level) as f32);
    let noise = (effects.photons, effects.read_noise.map(|r| r as f32));
    let lit = effects.lit_level as f32;
    let flat = data.as_slice_mut().expect("contiguous");
    flat.par_chunks_mut(plane).enumerate().for_each(|(j, slice)| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7269_6d73_6e6f_6973);
        rng.set_stream(j as u64);
        for (k, row) in slice.chunks_mut(nx).enumerate() {
            let streak = streaks.as_ref().map_or(1.0, |s| s[j * nz + k]);
            for (v, &b) in row.iter_mut().zip(&beam) {
                let mut value = dark + span * b * streak * *v;
                if let Some(n) = noise.0 {
                    let lambda = f64::from(value / lit) * n;
                    let count = if lambda > 0.0 {
                        Poisson::new(lambda).map_or(lambda, |p: Poisson<f64>| p.sample(&mut rng))
                    } else {
                        0.0
                    };
                    value = (count / n) as f32 * lit;
                }
                if let Some(r) = noise.1 {
                    let g: f32 = rng.sample(StandardNormal);
                    value += r * g;
                }
                *v = (value * max).round().clamp(0.0, max);
            }
        }
        bar.inc(1);
    });
    Ok(Volume::new(data, grid.voxel))
}

/// Partial-volume coverage of every voxel by the spheres, clamped to 1 where spheres overlap.
fn coverage(spheres: &[Sphere], grid: &Grid, bar: &ProgressBar) -> Array3<f32> {
    let (ny, nz, nx) = grid.shape();
    let [dx, dy, dz] = grid.voxel.xyz();
    // Beyond R + half the voxel diagonal a voxel cannot touch the sphere.
    let reach = 0.5 * (dx * dx + dy * dy + dz * dz).sqrt();
    let mut by_slice: Vec<Vec<usize>> = vec![Vec::new(); ny];
    for (n, s) in spheres.iter().enumerate() {
        let b = s.radius + reach;
        let lo = grid.slice_of_y(s.center[1] - b).ceil().max(0.0) as usize;
        let hi = grid.slice_of_y(s.center[1] + b).floor();
        if hi < 0.0 {
            continue;
        }
        for list in by_slice.iter_mut().take((hi as usize + 1).min(ny)).skip(lo) {
            list.push(n);
        }
    }
    let mut data = Array3::<f32>::zeros((ny, nz, nx));
    let flat = data.as_slice_mut().expect("fresh arrays are contiguous");
    flat.par_chunks_mut(nz * nx).enumerate().for_each(|(j, slice)| {
        let y = grid.y_of_slice(j as f64);
        for &n in &by_slice[j] {
            let s = &spheres[n];
            let b = s.radius + reach;
            let oy = y - s.center[1];
            let rho2 = b * b - oy * oy;
            if rho2 <= 0.0 {
                continue;
            }
            let rho = rho2.sqrt();
            let k_lo = grid.row_of_z(s.center[2] + rho).ceil().max(0.0) as usize;
            let k_hi = grid.row_of_z(s.center[2] - rho).floor().min(nz as f64 - 1.0);
            if k_hi < 0.0 {
                continue;
            }
            for k in k_lo..=k_hi as usize {
                let oz = grid.z_of_row(k as f64) - s.center[2];
                let w2 = rho2 - oz * oz;
                if w2 <= 0.0 {
                    continue;
                }
                let w = w2.sqrt();
                let i_lo = grid.col_of_x(s.center[0] - w).ceil().max(0.0) as usize;
                let i_hi = grid.col_of_x(s.center[0] + w).floor().min(nx as f64 - 1.0);
                if i_hi < 0.0 {
                    continue;
                }
                let row = &mut slice[k * nx..(k + 1) * nx];
                for (i, v) in row.iter_mut().enumerate().take(i_hi as usize + 1).skip(i_lo) {
                    let ox = grid.x_of_col(i as f64) - s.center[0];
                    let dist = (ox * ox + oy * oy + oz * oz).sqrt();
                    let c = if dist < 1e-12 {
                        1.0
                    } else {
                        let half = [ox * dx, oy * dy, oz * dz].map(|v| 0.5 * v.abs() / dist);
                        // The curved surface: move the plane in by σ²/R (σ² the variance of the voxel's
                        // extent along the normal) so the coverage sums to the sphere's volume.
                        let var = half.iter().map(|a| a * a).sum::<f64>() / 3.0;
                        plane_coverage(s.radius - dist - var / s.radius, half)
                    };
                    *v += c as f32;
                }
            }
        }
        for v in slice.iter_mut() {
            *v = v.min(1.0);
        }
        bar.inc(1);
    });
    data
}

/// Share of a box of half-widths `half` (along the plane normal's components) lying deeper than
/// `-depth` below a plane through its centre: the CDF at `depth` of a sum of three uniform variables
/// on [−a, a], a piecewise cubic. Half-widths below 1e-4 of the largest are raised to it, which
/// changes the result by < 1e-4 and keeps the alternating sum well conditioned.
fn plane_coverage(depth: f64, half: [f64; 3]) -> f64 {
    let total: f64 = half.iter().sum();
    if depth >= total {
        return 1.0;
    }
    if depth <= -total {
        return 0.0;
    }
    let amax = half.iter().fold(0.0f64, |m, &a| m.max(a));
    let a = half.map(|v| v.max(1e-4 * amax));
    let t = depth + a[0] + a[1] + a[2];
    let mut sum = 0.0;
    for mask in 0..8u32 {
        let shift: f64 = (0..3).filter(|b| mask & (1 << b) != 0).map(|b| 2.0 * a[b]).sum();
        let u = t - shift;
        if u > 0.0 {
            let sign = if mask.count_ones() % 2 == 0 { 1.0 } else { -1.0 };
            sum += sign * u * u * u;
        }
    }
    (sum / (48.0 * a[0] * a[1] * a[2])).clamp(0.0, 1.0)
}

/// A normalised Gaussian blur kernel of σ `sigma` voxels, centre tap in the middle, truncated at
/// 4σ + 1 taps each side.
///
/// Up to σ = 3 voxels this is the discrete Gaussian e^{−σ²} I_n(σ²) (I_n the modified Bessel
/// function), whose variance is exactly σ²: the sampled Gaussian loses variance below a voxel (15 %
/// at σ = 0.5, nearly all of it at σ = 0.25, which would switch a thin sheet off at coarse dy).
/// Above 3 voxels the two agree and the sampled Gaussian is used.
pub fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let r = ((4.0 * sigma).ceil() as usize + 1).max(1);
    let w: Vec<f64> = if sigma <= 3.0 {
        let t = sigma * sigma;
        (0..=r)
            .map(|n| {
                // e^{−t} Σ_k (t/2)^{2k+n} / (k! (k+n)!), first term in logs, the rest by recurrence.
                let ln_fact: f64 = (1..=n).map(|v| (v as f64).ln()).sum();
                let mut term = (n as f64 * (0.5 * t).ln() - ln_fact - t).exp();
                let mut sum = term;
                for k in 1..200 {
                    term *= 0.25 * t * t / (k as f64 * (k + n) as f64);
                    sum += term;
                    if term < 1e-18 * sum {
                        break;
                    }
                }
                sum
            })
            .collect()
    } else {
        (0..=r).map(|n| (-0.5 * (n as f64 / sigma).powi(2)).exp()).collect()
    };
    let full: Vec<f64> = (0..=2 * r).map(|t| w[t.abs_diff(r)]).collect();
    let sum: f64 = full.iter().sum();
    full.into_iter().map(|v| (v / sum) as f32).collect()
}

/// Convolve along the slice axis (y), edges replicated.
fn blur_slices(data: &Array3<f32>, kernel: &[f32]) -> Array3<f32> {
    let (ny, nz, nx) = data.dim();
    let plane = nz * nx;
    let src = data.as_slice().expect("contiguous");
    let r = (kernel.len() / 2) as isize;
    let mut out = Array3::<f32>::zeros((ny, nz, nx));
    let dst = out.as_slice_mut().expect("contiguous");
    dst.par_chunks_mut(plane).enumerate().for_each(|(j, slice)| {
        for (t, &w) in kernel.iter().enumerate() {
            let jj = (j as isize + t as isize - r).clamp(0, ny as isize - 1) as usize;
            let from = &src[jj * plane..(jj + 1) * plane];
            for (d, &s) in slice.iter_mut().zip(from) {
                *d += w * s;
            }
        }
    });
    out
}

/// Convolve `line` (with stride) by `kernel`, edges replicated, through `scratch`.
fn convolve_line(line: &mut [f32], n: usize, stride: usize, kernel: &[f32], scratch: &mut Vec<f32>) {
    scratch.clear();
    scratch.extend((0..n).map(|t| line[t * stride]));
    let r = (kernel.len() / 2) as isize;
    for t in 0..n {
        let mut acc = 0.0;
        for (u, &w) in kernel.iter().enumerate() {
            let s = (t as isize + u as isize - r).clamp(0, n as isize - 1) as usize;
            acc += w * scratch[s];
        }
        line[t * stride] = acc;
    }
}

/// Separable blur of one slice (rows × columns, row-major) along z (rows) and x (columns).
fn blur_plane(slice: &mut [f32], nz: usize, nx: usize, kz: &[f32], kx: &[f32]) {
    let mut scratch = Vec::with_capacity(nz.max(nx));
    for row in slice.chunks_mut(nx) {
        convolve_line(row, nx, 1, kx, &mut scratch);
    }
    for i in 0..nx {
        convolve_line(&mut slice[i..], nz, nx, kz, &mut scratch);
    }
}

/// The streak multiplier per (slice, row): 1 + A·g with g unit-variance Gaussian noise smoothed over
/// the streak width in y and z, clamped at 0 (light cannot go negative).
fn streak_field(grid: &Grid, streaks: Streaks, seed: u64) -> Vec<f32> {
    let (ny, nz, _) = grid.shape();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7374_7265_616b_7321);
    let mut field: Vec<f32> = (0..ny * nz).map(|_| rng.sample(StandardNormal)).collect();
    let ky = gaussian_kernel(streaks.width / grid.voxel.dy());
    let kz = gaussian_kernel(streaks.width / grid.voxel.dz());
    blur_plane(&mut field, ny, nz, &ky, &kz);
    // Smoothing white noise with kernels k scales its variance by Σk²; undo that for unit variance.
    let norm = (ky.iter().map(|w| w * w).sum::<f32>() * kz.iter().map(|w| w * w).sum::<f32>()).sqrt();
    let a = streaks.amplitude as f32;
    field.iter_mut().for_each(|g| *g = (1.0 + a * *g / norm).max(0.0));
    field
}
