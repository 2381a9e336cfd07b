//! Coarse-grained fields from sphere positions: laterally averaged volume fraction of each species
//! in height bins, the small-particle share φ = ν_s/(ν_s + ν_l), and the local φ at each particle.
//!
//! Slab method (default): each sphere contributes its exact volume in each bin,
//! V = π[R²u − u³/3] between the clipped limits u = z − z_c ∈ [−R, R] (SCIENCE.md §5).
//! Laterally only what lies inside `0 ≤ x ≤ LX, 0 ≤ y ≤ LY` counts: a sphere whose horizontal
//! extent crosses a side wall has its cross-sections clipped to the box (exact disc–rectangle
//! areas, integrated over height by composite Gauss–Legendre quadrature, better than 1e-7 relative); spheres wholly
//! inside laterally use the closed form. In z the box is `0 ≤ z ≤ LZ` and the slab formula is exact.
//!
//! Kernel method: each sphere's in-box volume is spread over height with a Gaussian (σ = w, cut off
//! at 3w) or a Lucy kernel (support 3w), renormalised per sphere over `[0, LZ]` so nothing leaks
//! through floor or top; bins hold the kernel field averaged over the bin, so mass is conserved
//! exactly. The last bin is shorter when LZ is not a multiple of the bin height.

use crate::geometry::BoxMm;
use crate::table::{Particle, Positions, ProfileRow, Profiles, Species};
use indicatif::ProgressBar;
use std::f64::consts::PI;

/// Errors in field settings or input particles: each names the parameter or row at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FieldError {
    #[error("bin height {bin} mm must be > 0 and at most the box height {height} mm")]
    BadBin { bin: f64, height: f64 },
    #[error("bin height {bin} mm cuts the box height {height} mm into more than 1000000 bins")]
    TooManyBins { bin: f64, height: f64 },
    #[error("kernel width {width} mm must be > 0 and below the box height {height} mm")]
    BadWidth { width: f64, height: f64 },
    #[error("frame {frame}, particle row {row}: diameter {diameter} mm must be a finite number > 0")]
    BadDiameter { frame: u32, row: usize, diameter: f64 },
}

/// Upper bound on the number of height bins (guards against a mistyped bin height).
const MAX_BINS: f64 = 1.0e6;

/// How a sphere's volume is spread over height.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum Kernel {
    /// Exact sphere–slab volumes.
    Slab,
    /// Gaussian of standard deviation `width` (mm), cut off at 3·width.
    Gaussian { width: f64 },
    /// Lucy kernel (1 + 3s/c)(1 − s/c)³ with support c = 3·width (mm).
    Lucy { width: f64 },
}

/// The kernel's family, as written in a pipeline file or on the command line (its width is a key
/// of its own).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KernelKind {
    #[default]
    Slab,
    Gaussian,
    Lucy,
}

impl KernelKind {
    /// The kernel of this family with `width` (mm), checked: a width with gaussian and lucy only,
    /// and always with them. `keys` name the family's and the width's settings in the messages
    /// (the profiles' `kernel`, `width`; the fit's `profile_kernel`, `profile_width`).
    pub fn with_width(self, width: Option<f64>, keys: [&str; 2]) -> Result<Kernel, crate::settings::Invalid> {
        use crate::settings::{self, Invalid};
        let [kind_key, width_key] = keys;
        match (self, width) {
            (KernelKind::Slab, None) => Ok(Kernel::Slab),
            (KernelKind::Slab, Some(_)) => {
                Err(Invalid::new(width_key, format!("only for {kind_key} gaussian or lucy")))
            }
            (KernelKind::Gaussian | KernelKind::Lucy, None) => {
                Err(Invalid::new(width_key, format!("{kind_key} gaussian or lucy needs a width (mm)")))
            }
            (k, Some(w)) => {
                settings::positive(width_key, w)?;
                Ok(if k == KernelKind::Gaussian {
                    Kernel::Gaussian { width: w }
                } else {
                    Kernel::Lucy { width: w }
                })
            }
        }
    }
}

/// Settings of the profiles (the pipeline's `[profiles]` table); [`ProfileParams::resolve`] checks
/// them against the box and turns them into [`ProfileSettings`].
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProfileParams {
    /// Bin height in mm. A height that does not divide the box is replaced by the nearest that does
    /// (equal bins, which the fit needs), and the settings say so. Default: the nearest divisor of
    /// the box height to the small diameter.
    pub bin: Option<f64>,
    pub kernel: KernelKind,
    /// Kernel width in mm (gaussian, lucy only).
    pub width: Option<f64>,
}

impl ProfileParams {
    /// Check the settings for a box and a small diameter (for the default bin).
    pub fn resolve(
        &self,
        box_mm: BoxMm,
        small_diameter: f64,
    ) -> Result<ProfileSettings, crate::settings::Invalid> {
        use crate::settings::{self, Invalid};
        let lz = box_mm.lz();
        let asked = match self.bin {
            Some(b) => settings::positive("bin", b)?,
            None => settings::positive("diameters[0]", small_diameter)?,
        };
        if asked > lz {
            return Err(Invalid::new("bin", format!("{asked} mm is taller than the box ({lz} mm)")));
        }
        if lz / asked > MAX_BINS {
            return Err(Invalid::new(
                "bin",
                format!("{asked} mm cuts the box height {lz} mm into more than 1000000 bins"),
            ));
        }
        let n = (lz / asked).round().max(1.0);
        let bin = lz / n;
        let kernel = self.kernel.with_width(self.width, ["kernel", "width"])?;
        if let Some(w) = self.width.filter(|&w| w >= lz) {
            return Err(Invalid::new("width", format!("{w} mm must be below the box height {lz} mm")));
        }
        let mut s =
            ProfileSettings::new(box_mm, bin, kernel).map_err(|e| Invalid::new("bin", e.to_string()))?;
        if self.bin.is_some() && (bin - asked).abs() > 1e-9 * asked {
            s.asked = Some(asked);
        }
        Ok(s)
    }

    /// [`Self::resolve`] for a positions table, whose smallest diameter is the default bin.
    pub fn resolve_for_table(
        &self,
        box_mm: BoxMm,
        table: &Positions,
    ) -> Result<ProfileSettings, crate::settings::Invalid> {
        let small = table.rows.iter().map(|p| p.diameter).fold(f64::INFINITY, f64::min);
        if self.bin.is_none() && !small.is_finite() {
            return Err(crate::settings::Invalid::new(
                "bin",
                "the table has no rows: give a bin height (mm)",
            ));
        }
        self.resolve(box_mm, small)
    }
}

/// Validated settings for volume-fraction profiles.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ProfileSettings {
    box_mm: BoxMm,
    bin: f64,
    kernel: Kernel,
    /// The bin height asked for, when it did not divide the box and `bin` is the nearest that does.
    asked: Option<f64>,
}

impl ProfileSettings {
    /// Check `bin` (0 < bin ≤ LZ) and the kernel width (0 < w < LZ).
    pub fn new(box_mm: BoxMm, bin: f64, kernel: Kernel) -> Result<Self, FieldError> {
        let height = box_mm.lz();
        if !(bin.is_finite() && bin > 0.0 && bin <= height) {
            return Err(FieldError::BadBin { bin, height });
        }
        if height / bin > MAX_BINS {
            return Err(FieldError::TooManyBins { bin, height });
        }
        if let Kernel::Gaussian { width } | Kernel::Lucy { width } = kernel
            && !(width.is_finite() && width > 0.0 && width < height)
        {
            return Err(FieldError::BadWidth { width, height });
        }
        Ok(Self { box_mm, bin, kernel, asked: None })
    }
    /// The bin height asked for, when it did not divide the box height and [`Self::bin`] is the
    /// nearest that does.
    pub fn asked_bin(&self) -> Option<f64> {
        self.asked
    }
    /// One sentence on an adjusted bin height, for reports.
    pub fn bin_note(&self) -> Option<String> {
        self.asked.map(|a| {
            let n = (self.box_mm.lz() / self.bin).round();
            format!(
                "bins of {a} mm do not divide the box height {} mm: {n} equal bins of {:.4} mm used instead",
                self.box_mm.lz(),
                self.bin
            )
        })
    }
    pub fn box_mm(&self) -> BoxMm {
        self.box_mm
    }
    pub fn bin(&self) -> f64 {
        self.bin
    }
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }
    /// Bin edges from 0 to LZ (the last bin may be shorter).
    pub fn edges(&self) -> Vec<f64> {
        let lz = self.box_mm.lz();
        // Tolerate LZ/bin a hair above an integer from rounding (e.g. 87/0.1).
        let n = ((lz / self.bin) - 1e-9).ceil().max(1.0) as usize;
        let mut edges: Vec<f64> = (0..n).map(|k| k as f64 * self.bin).collect();
        edges.push(lz);
        edges
    }
}

/// Volume fractions of one frame: per height bin, ν of small and large spheres.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameProfile {
    pub frame: u32,
    /// Bin edges in mm (`len = bins + 1`), from 0 to LZ.
    pub edges: Vec<f64>,
    /// ν per bin, indexed `[Species::index()][bin]`.
    pub nu: [Vec<f64>; 2],
}

impl FrameProfile {
    pub fn n_bins(&self) -> usize {
        self.edges.len() - 1
    }
    /// Bin-centre heights (mm).
    pub fn centres(&self) -> Vec<f64> {
        self.edges.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect()
    }
    /// φ = ν_s/(ν_s + ν_l) of bin `k`; `None` where the bin holds no solids.
    pub fn phi(&self, k: usize) -> Option<f64> {
        share(self.nu[0][k], self.nu[1][k])
    }
    /// ν of both species at height `z` (mm), linearly interpolated between bin centres and held
    /// constant beyond the outer centres.
    pub fn nu_at(&self, z: f64) -> [f64; 2] {
        let c = self.centres();
        let n = c.len();
        if n == 1 || z <= c[0] {
            return [self.nu[0][0], self.nu[1][0]];
        }
        if z >= c[n - 1] {
            return [self.nu[0][n - 1], self.nu[1][n - 1]];
        }
        let k = c.partition_point(|&ck| ck <= z).clamp(1, n - 1);
        let t = (z - c[k - 1]) / (c[k] - c[k - 1]);
        let lerp = |v: &Vec<f64>| v[k - 1] + t * (v[k] - v[k - 1]);
        [lerp(&self.nu[0]), lerp(&self.nu[1])]
    }
    /// Local φ at height `z` (mm): the interpolated field; `None` where there are no solids.
    pub fn phi_at(&self, z: f64) -> Option<f64> {
        let [s, l] = self.nu_at(z);
        share(s, l)
    }
    /// Solid volume (mm³) of species `s` summed over the bins: Σ ν · bin volume.
    pub fn solid_volume(&self, s: Species, box_mm: BoxMm) -> f64 {
        let area = box_mm.lx() * box_mm.ly();
        self.edges.windows(2).zip(&self.nu[s.index()]).map(|(w, nu)| nu * area * (w[1] - w[0])).sum()
    }
    /// The rows of the profiles table for this frame.
    pub fn rows(&self) -> Vec<ProfileRow> {
        self.centres()
            .into_iter()
            .enumerate()
            .map(|(k, z)| ProfileRow {
                frame: self.frame,
                z,
                phi: self.phi(k),
                nu_small: Some(self.nu[0][k]),
                nu_large: Some(self.nu[1][k]),
            })
            .collect()
    }
}

fn share(small: f64, large: f64) -> Option<f64> {
    let total = small + large;
    // Round-off leaves tiny non-zero sums far from any sphere; treat them as empty.
    (total > 1e-12).then(|| (small / total).clamp(0.0, 1.0))
}

/// Height normalised by the bed height: z/h.
pub fn normalised_height(z: f64, h: f64) -> f64 {
    z / h
}

/// A profiles table with heights divided by the bed height `h` (same unit as z).
pub fn normalise_heights(profiles: &Profiles, h: f64) -> Profiles {
    Profiles::new(profiles.rows.iter().map(|r| ProfileRow { z: normalised_height(r.z, h), ..*r }).collect())
}

/// Volume (mm³) of a sphere of radius `r` centred at height `zc` between heights `a < b`:
/// π[R²u − u³/3] between the clipped limits.
pub fn slab_volume(zc: f64, r: f64, a: f64, b: f64) -> f64 {
    let u1 = (a - zc).clamp(-r, r);
    let u2 = (b - zc).clamp(-r, r);
    let f = |u: f64| r * r * u - u * u * u / 3.0;
    (PI * (f(u2) - f(u1))).max(0.0)
}

/// ∫ √(r² − x²) dx (centred at 0), for |x| ≤ r.
fn half_chord_integral(x: f64, r: f64) -> f64 {
    let x = x.clamp(-r, r);
    0.5 * (x * (r * r - x * x).max(0.0).sqrt() + r * r * (x / r).clamp(-1.0, 1.0).asin())
}

/// Area of the disc of radius `r` (centre at the origin) with x ≤ t.
fn disc_left_of(t: f64, r: f64) -> f64 {
    let t = t.clamp(-r, r);
    r * r * (PI - (t / r).clamp(-1.0, 1.0).acos()) + t * (r * r - t * t).max(0.0).sqrt()
}

/// Area of the disc of radius `r` (centre at the origin) with x ≤ a and y ≤ b.
fn disc_quadrant(a: f64, b: f64, r: f64) -> f64 {
    let a = a.clamp(-r, r);
    let b = b.clamp(-r, r);
    if a * a + b * b >= r * r {
        // The corner lies outside the disc: the cut-off parts do not overlap.
        return match (a >= 0.0, b >= 0.0) {
            (true, true) => disc_left_of(a, r) + disc_left_of(b, r) - PI * r * r,
            (false, true) => disc_left_of(a, r),
            (true, false) => disc_left_of(b, r),
            (false, false) => 0.0,
        };
    }
    let xb = (r * r - b * b).sqrt();
    let h = |x: f64| half_chord_integral(x, r);
    let mut q = b * (a + xb) + h(a) - h(-xb);
    if b >= 0.0 {
        q += 2.0 * (h(-xb) - h(-r));
    }
    q.max(0.0)
}

/// Area of the disc of radius `r` centred at `(cx, cy)` inside `[0, lx] × [0, ly]`.
pub fn disc_in_rectangle(cx: f64, cy: f64, r: f64, lx: f64, ly: f64) -> f64 {
    if r <= 0.0 {
        return 0.0;
    }
    let (x0, x1, y0, y1) = (-cx, lx - cx, -cy, ly - cy);
    let q = |a, b| disc_quadrant(a, b, r);
    (q(x1, y1) - q(x0, y1) - q(x1, y0) + q(x0, y0)).clamp(0.0, PI * r * r)
}

// 8-point Gauss–Legendre nodes and weights on [−1, 1].
const GL_X: [f64; 8] = [
    -0.960_289_856_497_536_3,
    -0.796_666_477_413_626_7,
    -0.525_532_409_916_329,
    -0.183_434_642_495_649_8,
    0.183_434_642_495_649_8,
    0.525_532_409_916_329,
    0.796_666_477_413_626_7,
    0.960_289_856_497_536_3,
];
const GL_W: [f64; 8] = [
    0.101_228_536_290_376_26,
    0.222_381_034_453_374_47,
    0.313_706_645_877_887_3,
    0.362_683_783_378_362,
    0.362_683_783_378_362,
    0.313_706_645_877_887_3,
    0.222_381_034_453_374_47,
    0.101_228_536_290_376_26,
];

/// Whether the sphere's horizontal extent lies inside the box's side walls.
fn laterally_inside(p: &Particle, box_mm: BoxMm) -> bool {
    let r = p.radius();
    p.x - r >= 0.0 && p.x + r <= box_mm.lx() && p.y - r >= 0.0 && p.y + r <= box_mm.ly()
}

/// Volume (mm³) of sphere `p` between heights `a < b` and inside the box's side walls.
pub fn slab_volume_in_box(p: &Particle, a: f64, b: f64, box_mm: BoxMm) -> f64 {
    let r = p.radius();
    if laterally_inside(p, box_mm) {
        return slab_volume(p.z, r, a, b);
    }
    let u1 = (a - p.z).clamp(-r, r);
    let u2 = (b - p.z).clamp(-r, r);
    if u2 <= u1 {
        return 0.0;
    }
    // Where a cross-section first touches a wall the area has a kink in its derivative; composite
    // quadrature on short pieces keeps the error far below the 0.1 % the balance needs.
    let pieces = (((u2 - u1) / r) * 16.0).ceil().max(1.0) as usize;
    let step = (u2 - u1) / pieces as f64;
    let mut total = 0.0;
    for k in 0..pieces {
        let mid = u1 + (k as f64 + 0.5) * step;
        for (x, w) in GL_X.iter().zip(GL_W) {
            let u = mid + 0.5 * step * x;
            let rho = (r * r - u * u).max(0.0).sqrt();
            total += 0.5 * step * w * disc_in_rectangle(p.x, p.y, rho, box_mm.lx(), box_mm.ly());
        }
    }
    total
}

/// Volume (mm³) of sphere `p` inside the box.
pub fn volume_in_box(p: &Particle, box_mm: BoxMm) -> f64 {
    slab_volume_in_box(p, 0.0, box_mm.lz(), box_mm)
}

fn erf(x: f64) -> f64 {
    // Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7), enough for weights that are renormalised.
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let y = 1.0 - poly * (-x * x).exp();
    if x < 0.0 { -y } else { y }
}

/// Cumulative kernel weight up to offset `s` (mm) from the centre, on the scale −1 … 1.
fn kernel_cdf(kernel: Kernel, s: f64) -> f64 {
    match kernel {
        // A point mass: the limit of a vanishing width.
        Kernel::Slab => s.signum(),
        Kernel::Gaussian { width } => {
            let s = s.clamp(-3.0 * width, 3.0 * width);
            erf(s / (std::f64::consts::SQRT_2 * width))
        }
        Kernel::Lucy { width } => {
            let c = 3.0 * width;
            let t = (s / c).clamp(-1.0, 1.0);
            let g = |t: f64| t - 2.0 * t.powi(3) + 2.0 * t.powi(4) - 0.6 * t.powi(5);
            t.signum() * g(t.abs())
        }
    }
}

/// Add the volume `vol` of a sphere centred at height `z` to the bins of `edges` (`nu`, one per bin),
/// spread by the smoothing `kernel` and normalised over the heights the edges span (the box): the
/// profiles' coarse-graining, shared with the fit's bootstrap replicates. A sphere whose centre lies
/// beyond the kernel's cut-off outside the box, its cap inside, has no weight inside: its volume
/// goes to the nearest bin rather than being lost.
pub(crate) fn spread_by_kernel(kernel: Kernel, z: f64, vol: f64, edges: &[f64], nu: &mut [f64]) {
    let n = edges.len() - 1;
    let (bottom, top) = (edges[0], edges[n]);
    if vol <= 0.0 {
        return;
    }
    let norm = kernel_cdf(kernel, top - z) - kernel_cdf(kernel, bottom - z);
    if norm <= 1e-12 {
        nu[edges.partition_point(|&e| e <= z.clamp(bottom, top)).clamp(1, n) - 1] += vol;
        return;
    }
    // Beyond its cut-off (3 widths) the kernel's weight is exactly 0: only the bins within reach.
    let reach = match kernel {
        Kernel::Gaussian { width } | Kernel::Lucy { width } => 3.0 * width,
        Kernel::Slab => 0.0,
    };
    let first = edges[1..].partition_point(|&e| e <= z - reach);
    let last = edges[..n].partition_point(|&e| e < z + reach);
    for k in first..last.max(first) {
        let w = kernel_cdf(kernel, edges[k + 1] - z) - kernel_cdf(kernel, edges[k] - z);
        nu[k] += vol * w / norm;
    }
}

/// The profile of one frame's particles.
pub fn frame_profile(frame: u32, particles: &[Particle], settings: &ProfileSettings) -> FrameProfile {
    let edges = settings.edges();
    let n = edges.len() - 1;
    let box_mm = settings.box_mm;
    let area = box_mm.lx() * box_mm.ly();
    let mut nu = [vec![0.0; n], vec![0.0; n]];
    for p in particles {
        let r = p.radius();
        let s = p.species.index();
        match settings.kernel {
            Kernel::Slab => {
                let lo = edges.partition_point(|&e| e <= p.z - r).saturating_sub(1);
                for k in lo..n {
                    if edges[k] >= p.z + r {
                        break;
                    }
                    nu[s][k] += slab_volume_in_box(p, edges[k], edges[k + 1], box_mm);
                }
            }
            kernel => spread_by_kernel(kernel, p.z, volume_in_box(p, box_mm), &edges, &mut nu[s]),
        }
    }
    for species in &mut nu {
        for (k, v) in species.iter_mut().enumerate() {
            *v /= area * (edges[k + 1] - edges[k]);
        }
    }
    FrameProfile { frame, edges, nu }
}

fn check_diameters(positions: &Positions) -> Result<(), FieldError> {
    match positions.rows.iter().enumerate().find(|(_, p)| !(p.diameter.is_finite() && p.diameter > 0.0)) {
        Some((row, p)) => Err(FieldError::BadDiameter { frame: p.frame, row, diameter: p.diameter }),
        None => Ok(()),
    }
}

/// Profiles of every frame, in frame order. `bar` advances once per frame.
pub fn frame_profiles(
    positions: &Positions,
    settings: &ProfileSettings,
    bar: &ProgressBar,
) -> Result<Vec<FrameProfile>, FieldError> {
    check_diameters(positions)?;
    let out = positions
        .frames()
        .map(|(f, rows)| {
            let p = frame_profile(f, rows, settings);
            bar.inc(1);
            p
        })
        .collect();
    Ok(out)
}

/// The profiles table (`frame,z,phi,nu_small,nu_large`) of every frame.
pub fn profiles(
    positions: &Positions,
    settings: &ProfileSettings,
    bar: &ProgressBar,
) -> Result<Profiles, FieldError> {
    let frames = frame_profiles(positions, settings, bar)?;
    Ok(Profiles::new(frames.iter().flat_map(|f| f.rows()).collect()))
}

/// Local φ at each particle of a frame: the frame's field at the particle's height.
pub fn local_phi(particles: &[Particle], profile: &FrameProfile) -> Vec<Option<f64>> {
    particles.iter().map(|p| profile.phi_at(p.z)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disc_areas() {
        let r = 2.0;
        let full = PI * r * r;
        assert!((disc_in_rectangle(5.0, 5.0, r, 10.0, 10.0) - full).abs() < 1e-12);
        assert!((disc_in_rectangle(0.0, 5.0, r, 10.0, 10.0) - full / 2.0).abs() < 1e-12);
        assert!((disc_in_rectangle(0.0, 0.0, r, 10.0, 10.0) - full / 4.0).abs() < 1e-12);
        assert!((disc_in_rectangle(10.0, 10.0, r, 10.0, 10.0) - full / 4.0).abs() < 1e-12);
        assert_eq!(disc_in_rectangle(-3.0, 5.0, r, 10.0, 10.0), 0.0);
        // A strip narrower than the disc: area between two chords.
        let a = disc_in_rectangle(1.0, 5.0, r, 2.0, 10.0);
        let expect = disc_left_of(1.0, r) - disc_left_of(-1.0, r);
        assert!((a - expect).abs() < 1e-12);
        // Corner inside the disc: compare with a fine midpoint sum.
        let (cx, cy) = (0.7, 0.4);
        let n = 2000;
        let mut sum = 0.0;
        for i in 0..n {
            for j in 0..n {
                let x = (i as f64 + 0.5) / n as f64 * 3.0;
                let y = (j as f64 + 0.5) / n as f64 * 3.0;
                if (x - cx).powi(2) + (y - cy).powi(2) <= r * r {
                    sum += (3.0 / n as f64).powi(2);
                }
            }
        }
        assert!((disc_in_rectangle(cx, cy, r, 10.0, 10.0) - sum).abs() < 1e-3, "{sum}");
    }

    #[test]
    fn erf_is_close() {
        assert!((erf(0.5) - 0.520_499_877_8).abs() < 2e-7);
        assert!((erf(-1.5) + 0.966_105_146_5).abs() < 2e-7);
    }
}
