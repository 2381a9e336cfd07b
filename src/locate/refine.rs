//! Sub-voxel refinement against a joint model of every particle and of the scan's imaging
//! (SCIENCE.md §2).
//!
//! Model image M(x) = b + a Σₙ T(x − cₙ; Rₙ), T a sphere blurred by the scan's point-spread function:
//! a Gaussian with one width in the image plane (optics, x and z) and its own width along the scan
//! axis y (the laser sheet), each including the voxel's own averaging. Both widths are measured from
//! the scan. T is tabulated exactly for the current widths (`Template`), so a blurred sphere's true
//! shape — squashed at its equator by the blur along the surface, not at its poles — is modelled
//! rather than approximated by one edge profile.
//!
//! Each particle takes Gauss–Newton steps (centre and, unless fixed, its own radius) on the voxels of
//! its own shell, where the residual M − I includes the neighbours' model, so touching spheres do not
//! pull each other. While the model is being fitted, every iteration first takes the shared step
//! (amplitude a, offset b, both widths, and the species radii when radii are fixed) from the joint
//! normal equations with each particle's own unknowns eliminated (Schur complement); each particle
//! then steps given it. Iterations stop once positions and model have settled.

use crate::geometry::Grid;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use ndarray::Array3;
use rayon::prelude::*;

/// A sphere being refined: centre in mm (x, y, z), radius in mm and species index (0 small, 1 large).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub c: [f64; 3],
    pub radius: f64,
    pub species: usize,
    /// RMS residual of its shell voxels, in units of the particle–liquid contrast.
    pub residual: f64,
    /// 1σ position uncertainty (RMS over axes) in mm.
    pub sigma: f64,
    /// Shell voxels inside the volume.
    pub voxels: usize,
    /// Least-squares amplitude of its own template against what the neighbours leave unexplained:
    /// ≈ 1 for a real sphere, ≈ 0 for a ghost in liquid or inside another sphere.
    pub contrast: f64,
    /// Refined already: a later call wakes it only if a neighbour moves (or, placing new spheres
    /// among held ones, not at all).
    pub settled: bool,
}

/// Parameters shared by all particles: the imaging model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    /// Species mean radii (mm).
    pub radius: [f64; 2],
    /// Effective Gaussian widths (mm) in the image plane (x, z) and along the scan axis (y), the
    /// voxel's own averaging included.
    pub sigma: [f64; 2],
    pub amp: f64,
    pub offset: f64,
    /// Relative illumination over the image plane, L = 1 + Σ lightᵢ·termᵢ(x, z): laser attenuation
    /// across x and fan-out, fitted with the spheres. It multiplies what fluoresces: the liquid for
    /// dark particles, the particles for bright ones.
    pub light: [f64; NL],
    /// Particles are dark (the light falls on the liquid).
    pub dark: bool,
}

impl Model {
    /// A model with uniform light.
    pub fn new(radius: [f64; 2], sigma: [f64; 2], dark: bool) -> Self {
        Self { radius, sigma, amp: 1.0, offset: 0.0, light: [0.0; NL], dark }
    }

    /// The light map's terms at (x, z) in a volume of extent `ext` (mm).
    #[inline(always)]
    fn light_terms(p: [f64; 3], ext: [f64; 3]) -> [f64; NL] {
        Self::light_terms_uw(2.0 * p[0] / ext[0] - 1.0, 2.0 * p[2] / ext[2] - 1.0)
    }

    /// The light map's terms at scaled image-plane coordinates u, w ∈ [−1, 1].
    #[inline(always)]
    fn light_terms_uw(u: f64, w: f64) -> [f64; NL] {
        [u, w, u * u, u * w, w * w]
    }

    /// The relative light for the map's terms `t`.
    #[inline(always)]
    fn light_at(&self, t: &[f64; NL]) -> f64 {
        1.0 + (0..NL).map(|i| self.light[i] * t[i]).sum::<f64>()
    }

    /// How much the model image moves between liquid and particle at point p (mm) of a volume of
    /// extent `ext`: the amplitude times the light there.
    pub fn lit(&self, p: [f64; 3], ext: [f64; 3]) -> f64 {
        self.amp * self.light_at(&Self::light_terms(p, ext))
    }

    /// The model image at point p (mm) of a volume of extent `ext` where the spheres' summed
    /// occupancy is `occupancy` (≤ 1).
    pub fn image(&self, p: [f64; 3], ext: [f64; 3], occupancy: f64) -> f64 {
        let light = self.light_at(&Self::light_terms(p, ext));
        let shape = if self.dark { 1.0 - light * (1.0 - occupancy) } else { light * occupancy };
        self.offset + self.amp * shape
    }

    /// Light at the far side of the beam relative to the near side (x = extent vs x = 0) at mid-height:
    /// 1 means uniform.
    pub fn light_ratio(&self) -> f64 {
        // x = 0 and x = extent at mid-height (z = extent / 2) of a unit box.
        let at = |x: f64| self.light_at(&Self::light_terms([x, 0.0, 0.5], [1.0; 3]));
        at(1.0) / at(0.0)
    }

    /// The width w of the tanh profile ½(1 − tanh(s/w)) with the same slope at the edge as a Gaussian
    /// edge of the mean width, for the χ² templates.
    pub fn tanh_width(&self) -> f64 {
        let s2 = (2.0 * self.sigma[0].powi(2) + self.sigma[1].powi(2)) / 3.0;
        (std::f64::consts::TAU).sqrt() * 0.5 * s2.sqrt()
    }

    /// The point-spread function's own widths σ_x, σ_y, σ_z (mm): the effective widths with the
    /// voxel's averaging (variance d²/12) taken out.
    pub fn psf(&self, voxel: [f64; 3]) -> [f64; 3] {
        let [dx, dy, dz] = voxel;
        let plane_box = (dx * dx + dz * dz) / 24.0;
        let own = |s: f64, b: f64| (s * s - b).max(0.0).sqrt();
        let p = own(self.sigma[0], plane_box);
        [p, own(self.sigma[1], dy * dy / 12.0), p]
    }

    /// Effective widths for PSF widths `psf` (in-plane, sheet) on voxels `voxel`.
    pub fn effective_sigma(psf: [f64; 2], voxel: [f64; 3]) -> [f64; 2] {
        let [dx, dy, dz] = voxel;
        [(psf[0].powi(2) + (dx * dx + dz * dz) / 24.0).sqrt(), (psf[1].powi(2) + dy * dy / 12.0).sqrt()]
    }
}

#[derive(Debug, Clone, Copy)]
pub struct RefineSettings {
    /// Most Gauss–Newton iterations; refinement stops earlier once positions and model have settled.
    pub iterations: usize,
    /// Fit the PSF widths, amplitude and offset (and species radii when radii are fixed).
    pub fit_model: bool,
    /// Each sphere fits its own radius, held near its species' mean by a prior of this relative
    /// width; `None` fixes radii at the species mean.
    pub radius_prior: Option<f64>,
    /// Stop when the largest step is below this (mm).
    pub tolerance: f64,
    /// Largest step per iteration (mm); `SPREAD_STEP` times it while spreading.
    pub max_step: f64,
    /// Smallest effective width the model fit may reach (mm).
    pub min_sigma: f64,
    /// Fit the illumination map over the image plane with the model.
    pub fit_light: bool,
    /// The model was measured on another part of the scan (a scan located part by part): the
    /// species' mean radii stay the model's and the radius prior is weighted by this residual
    /// variance, so that no part's own statistics change how its spheres are fitted.
    pub held: Option<f64>,
    /// Finish with the full-shell settle. Without it a call that fits the model stops once every
    /// sphere is placed and the model measured: a caller that will measure the model again (on a
    /// completed set of spheres, or a scan with its stripes divided out) settles them only then. A
    /// call that neither fits the model nor settles places the spheres not yet settled on quarter
    /// shells, the others held, until its largest step is below 20× the tolerance.
    pub settle: bool,
}

/// Below this the model counts as liquid, above 1 − this as solid particle: the shell is between.
const EDGE_EPS: f64 = 5e-3;

/// The same bound for the position-only iterations. A centre's information is the edge's slope
/// squared, and between 0.05 and 0.95 of a Gaussian edge lies 98 % of it in 64 % of the voxels. The
/// widths are fitted on the whole edge: cut at 0.05 their fit came out 10 % narrow on the
/// reference scan without a sheet. (Measured on the independent reference scans: centre RMSE equal
/// or lower in every case, whole-process locate 30–45 % faster.)
const CENTRE_EPS: f64 = 0.05;

/// Which part of a sphere's edge its fit looks at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shell {
    /// Where the model is between EDGE_EPS and 1 − EDGE_EPS: the widths are fitted here.
    Model = 0,
    /// Between CENTRE_EPS and 1 − CENTRE_EPS, where nearly all the information on the centre is.
    Centre = 1,
}

impl Shell {
    fn eps(self) -> f64 {
        match self {
            Shell::Model => EDGE_EPS,
            Shell::Centre => CENTRE_EPS,
        }
    }
}

/// Gaussian tails are cut at this many standard deviations.
const TAIL: f64 = 5.0;

/// The table (and so a sphere's reach into its neighbours' shells) ends this many widths out, where
/// the blurred sphere is below 3·10⁻⁴ of the contrast.
const REACH: f64 = 3.5;

/// A sphere of radius R blurred by the PSF, tabulated over (ρ, |y|): ρ the distance from the axis
/// through the centre along the scan direction y, y the offset along it. The in-plane optics blur
/// (σ_p, along x and z) and the laser sheet (σ_y) are Gaussian; the voxel's own averaging is
/// included in both as its variance. The ball's cross-section at height y′ is a disc of radius
/// a(y′) = √(R² − y′²): its in-plane blur D(ρ; a) is one integral over chords (erf across the chord),
/// and the sheet then mixes the discs of all heights. No edge approximation is made, so the
/// squashing of a blurred sphere (its equator pulled in by the blur along it, its poles not) and the
/// σ²/R curvature shift are in the table, not in an assumption.
#[derive(Debug, Clone)]
pub struct Template {
    radius: f64,
    h_rho: f64,
    h_y: f64,
    inv_h: [f64; 2],
    n_rho: usize,
    n_y: usize,
    /// Value, ∂/∂ρ, ∂/∂y, ∂²/∂ρ², ∂²/∂y², row-major over [y][ρ].
    t: Vec<[f32; 5]>,
    rho_max: f64,
    y_max: f64,
    /// Per `Shell` and table row (|y| = j·h_y): the ρ range where the model is neither liquid nor
    /// solid.
    band: [Vec<(f64, f64)>; 2],
    /// Per table row: the ρ beyond which the model is below 10⁻⁴ of the contrast, a neighbour's reach
    /// at that height (near its poles a blurred sphere is a small disc, not the whole table).
    outer: Vec<f64>,
}

/// A disc of radius a blurred in the image plane, D(ρ; a), over ρ_i = i·h and a_k = k·h up to a
/// largest radius: shared by the two species' tables, which need it for the same widths.
struct Disc {
    radius: f64,
    h: f64,
    n_rho: usize,
    n_a: usize,
    d: Vec<f32>,
    /// Per radius row: one past its last non-zero entry (0 if all are 0); a template's row sums
    /// stop there.
    zero_from: Vec<usize>,
}

impl Disc {
    /// D = ∫ g(x′ − ρ) erf(√(a² − x′²)/(√2 σ_p)) dx′ by chords, with x′ = a sin φ to tame their ends.
    fn build(radius: f64, sp: f64, h: f64) -> Self {
        let r = radius;
        let n_rho = ((r + REACH * sp + 2.0 * h) / h).ceil() as usize + 2;
        let n_a = (r / h).ceil() as usize + 2;
        let d = (0..n_a * n_rho)
            .into_par_iter()
            .map(|idx| {
                let (k, i) = (idx / n_rho, idx % n_rho);
                let (a, rho) = ((k as f64 * h).min(r), i as f64 * h);
                if a <= 0.0 || rho - a > TAIL * sp {
                    return 0.0;
                }
                if a - rho > TAIL * sp {
                    return 1.0;
                }
                let sum = chord_integral(a, rho - TAIL * sp, rho + TAIL * sp, 48, |x, c| {
                    gauss_pdf(x - rho, sp) * libm::erf(c / (std::f64::consts::SQRT_2 * sp))
                });
                sum as f32
            })
            .collect::<Vec<f32>>();
        let zero_from =
            d.chunks(n_rho).map(|row| row.iter().rposition(|&v| v != 0.0).map_or(0, |i| i + 1)).collect();
        Self { radius, h, n_rho, n_a, d, zero_from }
    }

    /// D(ρ_i; a_k) over i.
    fn row(&self, k: usize) -> &[f32] {
        &self.d[k * self.n_rho..(k + 1) * self.n_rho]
    }

    /// Where radius a falls in the table: the row below it and the fraction towards the next.
    fn node(&self, a: f64) -> (usize, f64) {
        let f = (a / self.h).clamp(0.0, (self.n_a - 1) as f64);
        let k = (f as usize).min(self.n_a - 2);
        (k, f - k as f64)
    }
}

/// A sample of the template at an offset: value and what refinement needs.
#[derive(Clone, Copy)]
struct Sample {
    value: f64,
    /// Gradient with respect to the offset (x, y, z).
    grad: [f64; 3],
    /// ½ ∇² along the plane (x, z) and along y: the derivatives with respect to σ_p² and σ_y²
    /// (heat equation).
    d_sp2: f64,
    d_sy2: f64,
    /// The radial shift of the table's sphere to this one's radius, relative to the distance:
    /// (R − R_table)/r.
    k: f64,
}

/// ∫ f(x, √(a² − x²)) dx over [lo, hi] ∩ [−a, a], by the midpoint rule in φ with x = a sin φ, which
/// makes the square root at the chord's ends smooth.
fn chord_integral(a: f64, lo: f64, hi: f64, nodes: usize, f: impl Fn(f64, f64) -> f64) -> f64 {
    let mut sum = 0.0;
    chord_nodes(a, lo, hi, nodes, |x, c, dp| sum += f(x, c) * c * dp);
    sum
}

/// The nodes of `chord_integral`: visit(x, √(a² − x²), dφ) at each, in order.
fn chord_nodes(a: f64, lo: f64, hi: f64, nodes: usize, mut visit: impl FnMut(f64, f64, f64)) {
    let (lo, hi) = (lo.max(-a) / a, hi.min(a) / a);
    if lo >= hi {
        return;
    }
    let (p0, p1) = (lo.clamp(-1.0, 1.0).asin(), hi.clamp(-1.0, 1.0).asin());
    let dp = (p1 - p0) / nodes as f64;
    // The nodes' sines and cosines by rotation: the tables are rebuilt while the widths are fitted,
    // and a sin and a cos per node were most of that.
    let (sd, cd) = dp.sin_cos();
    let (mut sn, mut cn) = (p0 + 0.5 * dp).sin_cos();
    for _ in 0..nodes {
        visit(a * sn, a * cn, dp);
        (sn, cn) = (sn * cd + cn * sd, cn * cd - sn * sd);
    }
}

fn gauss_pdf(x: f64, s: f64) -> f64 {
    (-(x * x) / (2.0 * s * s)).exp() / (s * (std::f64::consts::TAU).sqrt())
}

impl Template {
    /// Tabulate a sphere of radius `radius` blurred by Gaussian widths `sp` (in-plane) and `sy`
    /// (sheet), both in mm and including the voxel's averaging, at spacings `h` (ρ, y; mm). The
    /// spacings stay fixed while the widths are fitted, so the objective does not jump between
    /// tables.
    pub fn build(radius: f64, sp: f64, sy: f64, h: [f64; 2]) -> Self {
        Self::build_with(radius, sp, sy, h, &Disc::build(radius, sp, h[0]))
    }

    /// As `build`, with the in-plane disc blur `disc` tabulated already (for this radius or larger).
    fn build_with(radius: f64, sp: f64, sy: f64, h: [f64; 2], disc: &Disc) -> Self {
        let r = radius;
        let [h_rho, h_y] = h;
        let rho_max = r + REACH * sp + 2.0 * h_rho;
        let y_max = r + REACH * sy + 2.0 * h_y;
        let n_rho = (rho_max / h_rho).ceil() as usize + 2;
        let n_y = (y_max / h_y).ceil() as usize + 2;
        debug_assert!(disc.n_rho >= n_rho && disc.radius >= r);
        // The look-up truncates its indices to u32.
        assert!(n_rho < u32::MAX as usize && n_y < u32::MAX as usize, "template table too large");
        // T(ρ_i, y_j) = ∫ g(y′ − y) D(ρ_i; a(y′)) dy′ over the ball's heights, y′ = R sin ψ. A row's
        // nodes, their weights and where they fall in the disc table do not depend on ρ: they are
        // found once per row, not once per entry (the exponentials and the nodes' rotation were
        // most of a rebuild, and the tables are rebuilt at every step of the widths).
        let value: Vec<f64> = (0..n_y)
            .into_par_iter()
            .flat_map_iter(|j| {
                let y = j as f64 * h_y;
                let mut nodes: Vec<(f64, usize, f64, f64, f64)> = Vec::with_capacity(64);
                chord_nodes(r, y - TAIL * sy, y + TAIL * sy, 64, |yp, a, dp| {
                    let (k, t) = disc.node(a.min(r));
                    nodes.push((gauss_pdf(yp - y, sy), k, t, a, dp));
                });
                // Node by node rather than entry by entry, so that each node stops at its disc
                // rows' zero tail (`zero_from`) and the inner loop runs over contiguous rows. Each
                // entry still adds its nodes in the same order (adding +0 changes nothing): the
                // same sums.
                let mut sums = vec![0.0f64; n_rho];
                for &(g, k, t, a, dp) in &nodes {
                    let end = disc.zero_from[k].max(disc.zero_from[k + 1]).min(n_rho);
                    let (d0, d1) = (&disc.row(k)[..end], &disc.row(k + 1)[..end]);
                    for ((sum, &v0), &v1) in sums.iter_mut().zip(d0).zip(d1) {
                        *sum += g * (v0 as f64 * (1.0 - t) + v1 as f64 * t) * a * dp;
                    }
                }
                sums.into_iter().enumerate().map(move |(i, sum)| {
                    let rho = i as f64 * h_rho;
                    if rho > r + TAIL * sp + h_rho { 0.0 } else { sum.min(1.0) }
                })
            })
            .collect();
        // Derivatives by central differences; the table is even in ρ and y about 0.
        let at = |j: isize, i: isize| -> f64 {
            let (j, i) = (j.unsigned_abs(), i.unsigned_abs());
            if j >= n_y || i >= n_rho { 0.0 } else { value[j * n_rho + i] }
        };
        let t = (0..n_y * n_rho)
            .map(|idx| {
                let (j, i) = ((idx / n_rho) as isize, (idx % n_rho) as isize);
                let v = at(j, i);
                let dr = (at(j, i + 1) - at(j, i - 1)) / (2.0 * h_rho);
                let dy = (at(j + 1, i) - at(j - 1, i)) / (2.0 * h_y);
                let drr = (at(j, i + 1) - 2.0 * v + at(j, i - 1)) / (h_rho * h_rho);
                let dyy = (at(j + 1, i) - 2.0 * v + at(j - 1, i)) / (h_y * h_y);
                [v as f32, dr as f32, dy as f32, drr as f32, dyy as f32]
            })
            .collect();
        let band = [Shell::Model, Shell::Centre].map(|shell| {
            let eps = shell.eps();
            (0..n_y)
                .map(|j| {
                    let row = &value[j * n_rho..(j + 1) * n_rho];
                    let inner = row.iter().position(|&v| v < 1.0 - eps);
                    let outer = row.iter().rposition(|&v| v > eps);
                    match (inner, outer) {
                        (Some(a), Some(b)) => ((a as f64 - 1.0).max(0.0) * h_rho, (b as f64 + 1.0) * h_rho),
                        _ => (0.0, -1.0),
                    }
                })
                .collect()
        });
        let outer = (0..n_y)
            .map(|j| {
                let row = &value[j * n_rho..(j + 1) * n_rho];
                row.iter().rposition(|&v| v > 1e-4).map_or(-1.0, |b| ((b as f64 + 1.0) * h_rho).min(rho_max))
            })
            .collect();
        Self {
            radius,
            h_rho,
            h_y,
            inv_h: [1.0 / h_rho, 1.0 / h_y],
            n_rho,
            n_y,
            t,
            rho_max,
            y_max,
            band,
            outer,
        }
    }

    /// The ρ range of the shell for table heights |y| ∈ [lo, hi] (mm); empty if lo > hi.
    fn band_over(&self, shell: Shell, lo: f64, hi: f64) -> (f64, f64) {
        let mut out = (f64::INFINITY, -1.0f64);
        for &(a, b) in &self.band[shell as usize][self.rows_over(lo, hi)] {
            if b >= a {
                out.0 = out.0.min(a);
                out.1 = out.1.max(b);
            }
        }
        out
    }

    /// The reach in ρ (see `outer`) for table heights |y| ∈ [lo, hi] (mm); negative if none.
    fn outer_over(&self, lo: f64, hi: f64) -> f64 {
        self.outer[self.rows_over(lo, hi)].iter().fold(-1.0f64, |a, &b| a.max(b))
    }

    /// The table rows covering heights |y| ∈ [lo, hi] (mm), one row of margin above.
    fn rows_over(&self, lo: f64, hi: f64) -> std::ops::RangeInclusive<usize> {
        // Both ≥ 0, so truncation is the floor (see `floor_i64`).
        let j0 = ((lo.max(0.0) / self.h_y) as usize).min(self.n_y - 1);
        let j1 = (ceil_i64(hi.max(0.0) / self.h_y) as usize).saturating_add(1).min(self.n_y - 1);
        j0..=j1
    }

    /// Bilinear look-up of the first Q tables at (ρ, |y|); None beyond the table (liquid).
    #[inline(always)]
    fn lookup<const Q: usize>(&self, rho: f64, y: f64) -> Option<[f64; Q]> {
        let y = y.abs();
        // Written so that NaN is turned away too.
        if !(rho < self.rho_max && y < self.y_max) {
            return None;
        }
        let (fi, fj) = (rho * self.inv_h[0], y * self.inv_h[1]);
        // SAFETY: past the guard neither is NaN nor at or above the table's extent (ρ may be −∞), so
        // fi.max(0) and fj.max(0) lie in [0, n) with n < 2³² the table's size (asserted where it is
        // built) and the truncation is exact. (ρ can be negative where `value` moves a neighbour's
        // table out by more than the distance; clamped at 0 it takes row 0 as the saturating `as
        // usize` did.) The checked conversion is a long branchy sequence, a fifth of the look-up's
        // instructions.
        let (fi_t, fj_t): (u32, u32) =
            unsafe { (fi.max(0.0).to_int_unchecked(), fj.max(0.0).to_int_unchecked()) };
        let (i, j) = ((fi_t as usize).min(self.n_rho - 2), (fj_t as usize).min(self.n_y - 2));
        let (a, b) = (fi - i as f64, fj - j as f64);
        let base = j * self.n_rho + i;
        let (t00, t01, t10, t11) =
            (&self.t[base], &self.t[base + 1], &self.t[base + self.n_rho], &self.t[base + self.n_rho + 1]);
        let mut out = [0.0; Q];
        for q in 0..Q {
            out[q] = (1.0 - b) * ((1.0 - a) * t00[q] as f64 + a * t01[q] as f64)
                + b * ((1.0 - a) * t10[q] as f64 + a * t11[q] as f64);
        }
        Some(out)
    }

    /// The value only, at offset v from the centre of a sphere of radius `radius`.
    #[inline(always)]
    fn value(&self, v: [f64; 3], radius: f64) -> f64 {
        let r = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
        let k = 1.0 - (radius - self.radius) / r;
        let rho = (v[0] * v[0] + v[2] * v[2]).sqrt() * k;
        self.lookup::<1>(rho, v[1] * k).map_or(0.0, |[t]| t)
    }

    /// Value and derivatives at offset v (|v| = r) from the centre of a sphere of radius `radius`:
    /// the table's sphere, moved out radially by the difference of radii.
    #[inline(always)]
    fn sample(&self, v: [f64; 3], r: f64, radius: f64, full: bool) -> Option<(Sample, [f64; 3])> {
        // One division per distance instead of seven (measured: it made no difference to the time).
        let inv_r = 1.0 / r;
        let k = (radius - self.radius) * inv_r;
        let vp = [v[0] * (1.0 - k), v[1] * (1.0 - k), v[2] * (1.0 - k)];
        let rho = (vp[0] * vp[0] + vp[2] * vp[2]).sqrt();
        // The second derivatives serve the model's widths only.
        let [t, tr, ty, trr, tyy] = if full {
            self.lookup::<5>(rho, vp[1])?
        } else {
            let [t, tr, ty] = self.lookup::<3>(rho, vp[1])?;
            [t, tr, ty, 0.0, 0.0]
        };
        let inv_rho = if rho > 1e-12 { 1.0 / rho } else { 0.0 };
        let grad = [tr * vp[0] * inv_rho, ty * vp[1].signum(), tr * vp[2] * inv_rho];
        // ½(∂²/∂x² + ∂²/∂z²) of an axisymmetric function: ½(T_ρρ + T_ρ/ρ).
        let (d_sp2, d_sy2) = if full {
            let lap_p = if rho > 2.0 * self.h_rho { trr + tr * inv_rho } else { 2.0 * trr };
            (0.5 * lap_p, 0.5 * tyy)
        } else {
            (0.0, 0.0)
        };
        let n = [v[0] * inv_r, v[1] * inv_r, v[2] * inv_r];
        Some((Sample { value: t, grad, d_sp2, d_sy2, k }, n))
    }
}

/// The two species' templates for the current model.
#[derive(Debug, Clone)]
pub struct Templates {
    pub species: [Template; 2],
    built_for: Model,
    spacing: [f64; 2],
}

/// The templates a refinement ended with, for the next call on the same scan: reused while they
/// serve the model as they would within one call (`Templates::update`: radii within 1 %, widths
/// within 10⁻⁶ relative). A build is ~20 ms on two cores, and every call that holds the model would
/// otherwise build tables that differ only by the species' mean radii having moved a little.
#[derive(Debug, Default)]
pub struct TemplateCache(Option<Templates>);

impl Templates {
    /// Templates for `model` on voxels `voxel` (mm): tables at a tenth of a voxel.
    pub fn new(model: &Model, voxel: [f64; 3]) -> Self {
        Self::with_spacing(model, Self::spacing_for(voxel))
    }
    /// The tables' spacings (ρ, y; mm) on voxels `voxel`.
    fn spacing_for(voxel: [f64; 3]) -> [f64; 2] {
        let h_rho = voxel[0].min(voxel[2]) / 10.0;
        [h_rho, (voxel[1] / 10.0).min(2.0 * h_rho)]
    }
    /// The templates taken out of `cache` if they are not stale for `model` and have `voxel`'s
    /// spacings, else new ones (`refine` puts its templates back when it ends).
    fn cached(cache: &mut TemplateCache, model: &Model, voxel: [f64; 3]) -> Self {
        match cache.0.take() {
            Some(t) if !t.stale(model) && t.spacing == Self::spacing_for(voxel) => t,
            _ => Self::new(model, voxel),
        }
    }
    fn with_spacing(model: &Model, spacing: [f64; 2]) -> Self {
        let (sp, sy) = (model.sigma[0], model.sigma[1]);
        let disc = Disc::build(model.radius[0].max(model.radius[1]), sp, spacing[0]);
        let t0 = Template::build_with(model.radius[0], sp, sy, spacing, &disc);
        let t1 = if (model.radius[1] - model.radius[0]).abs() < 1e-12 {
            t0.clone()
        } else {
            Template::build_with(model.radius[1], sp, sy, spacing, &disc)
        };
        Self { species: [t0, t1], built_for: *model, spacing }
    }
    /// The model's radii (by more than 1 %) or widths (by more than 10⁻⁶, relative) differ from
    /// those the tables were built for.
    fn stale(&self, model: &Model) -> bool {
        let b = &self.built_for;
        // Radii are followed by moving the table's sphere radially; rebuild only when that shift grows.
        (0..2).any(|k| (b.radius[k] - model.radius[k]).abs() > 0.01 * model.radius[k])
            || (0..2).any(|k| (b.sigma[k] - model.sigma[k]).abs() > 1e-6 * model.sigma[k])
    }
    /// Rebuild if `stale`.
    fn update(&mut self, model: &Model) {
        if self.stale(model) {
            *self = Self::with_spacing(model, self.spacing);
        }
    }
}

/// A neighbour that reaches one slice of a shell, and how far in the plane (mm).
struct SliceNeighbour<'a> {
    slot: usize,
    c: [f64; 3],
    radius: f64,
    tpl: &'a Template,
    reach: f64,
}

/// A neighbour's reach along one image row: the x interval (mm) where its model is not liquid.
struct RowNeighbour<'a> {
    /// Index into the neighbour list.
    slot: usize,
    c: [f64; 3],
    radius: f64,
    tpl: &'a Template,
    lo: f64,
    hi: f64,
}

/// Where a sphere's own model moves at a voxel: its value's derivatives with respect to the centre
/// (x, y, z) and the radius.
#[inline(always)]
fn model_derivatives(smp: &Sample, n: [f64; 3]) -> [f64; 4] {
    // The model moves with the centre (−∇T) and, with the radius, out along the normal.
    let gn = smp.grad[0] * n[0] + smp.grad[1] * n[1] + smp.grad[2] * n[2];
    let k = smp.k;
    [
        -((1.0 - k) * smp.grad[0] + k * gn * n[0]),
        -((1.0 - k) * smp.grad[1] + k * gn * n[1]),
        -((1.0 - k) * smp.grad[2] + k * gn * n[2]),
        -gn,
    ]
}

/// Visit every voxel of sphere `s`'s shell (where its model is neither liquid nor solid), inside
/// the volume: f(offset v, r, sample, outward normal, value, the neighbours' summed model there and
/// its derivatives with respect to σ_p² and σ_y² ([0, 0] unless `full`), and — with `couple` — the
/// neighbours whose own shell the voxel is in, with their model's derivatives).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn shell_voxels(
    img: &Array3<f32>,
    grid: &Grid,
    s: &Sphere,
    tpls: &Templates,
    nb: &[Neighbour],
    sampling: Sampling,
    full: bool,
    couple: bool,
    shell: Shell,
    mut f: impl FnMut([f64; 3], f64, &Sample, [f64; 3], f64, f64, [f64; 2], &[(usize, [f64; 4])]),
) {
    let mut coupled: Vec<(usize, [f64; 4])> = Vec::with_capacity(8);
    let eps = shell.eps();
    let tpl = &tpls.species[s.species];
    let (ny, nz, nx) = img.dim();
    let voxels = img.as_slice().expect("the normalised scan is in standard layout");
    let grow = s.radius - tpl.radius;
    let slack = grow.abs() + tpl.h_rho.max(tpl.h_y);
    let dx = grid.voxel.dx();
    let y_reach = tpl.y_max + grow.max(0.0);
    let rho_reach = tpl.rho_max + grow.max(0.0);
    let (j0, j1) = range(grid.slice_of_y(s.c[1] - y_reach), grid.slice_of_y(s.c[1] + y_reach), ny);
    let (k0, k1) = range(grid.row_of_z(s.c[2] + rho_reach), grid.row_of_z(s.c[2] - rho_reach), nz);
    let mut row_nb: Vec<RowNeighbour> = Vec::with_capacity(nb.len());
    let mut slice_nb: Vec<SliceNeighbour> = Vec::with_capacity(nb.len());
    let mut seg_nb: Vec<usize> = Vec::with_capacity(nb.len());
    for j in j0..j1 {
        let yv = grid.y_of_slice(j as f64);
        let y = yv - s.c[1];
        let (lo, hi) = tpl.band_over(shell, y.abs() - slack, y.abs() + slack);
        if hi < 0.0 {
            continue;
        }
        // The neighbours that reach this slice, once per slice rather than once per row.
        slice_nb.clear();
        // Each neighbour's reach in the plane at this slice: near its poles a sphere is a small disc.
        slice_nb.extend((0..nb.len()).filter_map(|q| {
            let qt = &tpls.species[nb[q].species];
            let qgrow = nb[q].radius - qt.radius;
            let qslack = qgrow.abs() + qt.h_rho.max(qt.h_y);
            let yq = (yv - nb[q].c[1]).abs();
            if yq >= qt.y_max + qgrow.max(0.0) {
                return None;
            }
            let outer = qt.outer_over(yq - qslack, yq + qslack);
            (outer >= 0.0).then_some(SliceNeighbour {
                slot: q,
                c: nb[q].c,
                radius: nb[q].radius,
                tpl: qt,
                reach: outer + qslack,
            })
        }));
        let (lo, hi) = ((lo - slack).max(0.0), hi + slack);
        for k in k0..k1 {
            if sampling == Sampling::Quarter && k % 2 == 1 {
                continue;
            }
            let zv = grid.z_of_row(k as f64);
            let z = zv - s.c[2];
            if z.abs() >= hi {
                continue;
            }
            let xo = (hi * hi - z * z).sqrt();
            let xi = if lo > z.abs() { (lo * lo - z * z).sqrt() } else { 0.0 };
            // The next row's chord (its hole included: a line or two more, and no test).
            let next = k + if sampling == Sampling::Quarter { 2 } else { 1 };
            let zn = grid.z_of_row(next as f64) - s.c[2];
            if next < k1 && zn.abs() < hi {
                let xn = (hi * hi - zn * zn).sqrt();
                let (a, b) = range(grid.col_of_x(s.c[0] - xn), grid.col_of_x(s.c[0] + xn), nx);
                prefetch(&voxels[(j * nz + next) * nx..(j * nz + next + 1) * nx], a, b);
            }
            row_nb.clear();
            for q in &slice_nb {
                let qz = zv - q.c[2];
                if qz.abs() < q.reach {
                    let h = (q.reach * q.reach - qz * qz).sqrt();
                    row_nb.push(RowNeighbour {
                        slot: q.slot,
                        c: q.c,
                        radius: q.radius,
                        tpl: q.tpl,
                        lo: q.c[0] - h,
                        hi: q.c[0] + h,
                    });
                }
            }
            // Rows by offset: an ndarray slice per row cost more than the row's prefetch.
            let line = &voxels[(j * nz + k) * nx..(j * nz + k + 1) * nx];
            for (a, b) in [(s.c[0] - xo, s.c[0] - xi), (s.c[0] + xi, s.c[0] + xo)] {
                let (mut i0, i1) = range(grid.col_of_x(a), grid.col_of_x(b), nx);
                let stride = if sampling == Sampling::Quarter {
                    // The checkerboard along the row: columns with i + j even.
                    i0 += (i0 + j) % 2;
                    2
                } else {
                    1
                };
                // The neighbours that reach this stretch of the row (one side of the shell is
                // usually clear of those on the other).
                if i1 > i0 {
                    let (xa, xb) = ((i0 as f64 + 0.5) * dx, ((i1 - 1) as f64 + 0.5) * dx);
                    seg_nb.clear();
                    seg_nb.extend((0..row_nb.len()).filter(|&q| row_nb[q].hi > xa && row_nb[q].lo < xb));
                }
                for i in (i0..i1).step_by(stride) {
                    let value = line[i];
                    let xv = (i as f64 + 0.5) * dx;
                    let x = xv - s.c[0];
                    let r = (x * x + y * y + z * z).sqrt().max(1e-9);
                    if let Some((smp, n)) = tpl.sample([x, y, z], r, s.radius, full)
                        && smp.value > eps
                        && smp.value < 1.0 - eps
                    {
                        let mut others = 0.0;
                        let mut others_dsigma2 = [0.0; 2];
                        coupled.clear();
                        for q in seg_nb.iter().map(|&q| &row_nb[q]) {
                            if xv > q.lo && xv < q.hi {
                                let vq = [xv - q.c[0], yv - q.c[1], zv - q.c[2]];
                                if !couple && !full {
                                    others += q.tpl.value(vq, q.radius);
                                    continue;
                                }
                                let rq = (vq[0] * vq[0] + vq[1] * vq[1] + vq[2] * vq[2]).sqrt().max(1e-9);
                                if let Some((sq, nq)) = q.tpl.sample(vq, rq, q.radius, full) {
                                    others += sq.value;
                                    // The neighbours' model moves with the widths too: left out, the
                                    // widths' steps fell short (converging ~0.4× per iteration on the
                                    // 0.6 mm sheet reference scan and running into the cap of 9;
                                    // with them the sample stops after 6). With radii fixed at the
                                    // species' means their radius terms are still left out; by
                                    // default each sphere fits its own.
                                    others_dsigma2[0] += sq.d_sp2;
                                    others_dsigma2[1] += sq.d_sy2;
                                    if couple && sq.value > eps && sq.value < 1.0 - eps {
                                        coupled.push((q.slot, model_derivatives(&sq, nq)));
                                    }
                                }
                            }
                        }
                        f([x, y, z], r, &smp, n, value as f64, others, others_dsigma2, &coupled);
                    }
                }
            }
        }
    }
}

/// Ask for the cache lines of row[i0..i1] ahead of use: a shell visits short stretches of many
/// rows, each a miss the hardware prefetcher does not foresee.
#[inline(always)]
fn prefetch(row: &[f32], i0: usize, i1: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        let end = i1.min(row.len());
        // A cache line every 16 values from i0, and the last value's line, which the stride can
        // step past when the row does not start on a line.
        for i in (i0..end).step_by(16).chain((end > i0).then(|| end - 1)) {
            // SAFETY: i < row.len(), so the address lies inside the slice; a prefetch never faults.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(row.as_ptr().add(i) as *const i8) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (row, i0, i1);
}

fn range(lo: f64, hi: f64, n: usize) -> (usize, usize) {
    let a = floor_i64(lo).max(0) as usize;
    let b = ceil_i64(hi).clamp(-1, n as i64 - 1);
    (a, (b + 1).max(0) as usize)
}

/// ⌊x⌋ by truncation: on the x86-64 baseline (no SSE4.1) `f64::floor` is a library call, and the
/// shell loops take several per row. Saturates beyond ±2⁶³ like `as` (NaN gives 0).
#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x { t.saturating_sub(1) } else { t }
}

/// ⌈x⌉ the same way.
#[inline(always)]
fn ceil_i64(x: f64) -> i64 {
    floor_i64(-x).saturating_neg()
}

struct Neighbour {
    c: [f64; 3],
    radius: f64,
    species: usize,
}

impl Default for Accum {
    fn default() -> Self {
        Self {
            g: [0.0; 4],
            h: [[0.0; 4]; 4],
            ss: 0.0,
            n: 0,
            sip: 0.0,
            sip2: 0.0,
            gm: [0.0; NS],
            hm: [[0.0; NS]; NS],
            hmp: [[0.0; 4]; NS],
        }
    }
}

/// Per-particle accumulation over its shell.
#[derive(Clone, Copy)]
struct Accum {
    /// Unknowns: centre x, y, z and radius.
    g: [f64; 4],
    h: [[f64; 4]; 4],
    ss: f64,
    n: usize,
    /// Σ (I − b − a·others)·T and Σ T², for the sphere's own contrast.
    sip: f64,
    sip2: f64,
    /// Shared parameters: amp, offset, radius (own species), σ_p², σ_y².
    gm: [f64; NS],
    hm: [[f64; NS]; NS],
    /// Cross terms between the shared parameters and this particle's own unknowns.
    hmp: [[f64; 4]; NS],
}

/// The spheres whose model can reach sphere n's shell; `largest` is the largest radius of all.
fn neighbours(
    spheres: &[Sphere],
    largest: f64,
    reach_pad: f64,
    tree: &ImmutableKdTree<f64, 3>,
    n: usize,
) -> Vec<usize> {
    let s = &spheres[n];
    let reach = s.radius + largest + reach_pad;
    // The tree is asked with the largest radius; each pair then with its own (a small neighbour of a
    // small sphere reaches 2 mm less far than a large one, and every one kept is tested at every
    // slice and row of the shell).
    tree.query(&s.c)
        .within::<SquaredEuclidean<f64>>(reach * reach)
        .unsorted()
        .execute()
        .into_iter()
        .filter(|q| {
            let m = q.item as usize;
            let pair = s.radius + spheres[m].radius + reach_pad;
            m != n && q.distance < pair * pair
        })
        .map(|q| q.item as usize)
        .collect()
}

#[allow(clippy::too_many_arguments)]
/// Accumulate gradient, Gauss–Newton matrix and residual of particle `s` over its shell, with the
/// neighbours' model included in the residual. `WITH_MODEL` also accumulates the shared parameters.
fn accumulate<const WITH_MODEL: bool>(
    img: &Array3<f32>,
    grid: &Grid,
    s: &Sphere,
    nb: &[Neighbour],
    model: &Model,
    tpl: &Templates,
    sampling: Sampling,
    couple: bool,
) -> (Accum, Vec<Block>) {
    // A constant, so that the position-only instance (most of the work) carries none of the
    // shared parameters' sums.
    let with_model = WITH_MODEL;
    let own = &tpl.species[s.species];
    let r0 = s.radius;
    let amp = model.amp;
    let mut acc = Accum::default();
    // Gauss–Newton cross terms with each neighbour, from the voxels both shells share: touching
    // spheres are solved together, not by each stepping from the other's old place.
    let mut cross = vec![[[0.0f64; 4]; 4]; if couple { nb.len() } else { 0 }];
    // Near a border part of the shell lies outside the volume, and what the blur brought in from
    // beyond the border is unknown (the scan may end at a wall, in liquid, or in glass). Voxels within
    // 2σ of a face along its axis are not compared, and a voxel is weighted by how far its mirror image
    // through the surface (radius 2R − r, same direction) lies inside that region, ramping over one
    // voxel so the objective stays smooth as the centre moves: the shell stays balanced and the
    // centre is not pulled towards the wall.
    let ext = grid.extent();
    let uw_scale = [2.0 / ext[0], 2.0 / ext[2]];
    let vox = grid.voxel.xyz();
    let margin = [2.0 * model.sigma[0], 2.0 * model.sigma[1], 2.0 * model.sigma[0]];
    let reach = [own.rho_max, own.y_max, own.rho_max];
    let near_border = (0..3).any(|a| s.c[a] - reach[a] < margin[a] || s.c[a] + reach[a] > ext[a] - margin[a]);
    let inside = |p: [f64; 3]| {
        (0..3)
            .map(|a| ((p[a].min(ext[a] - p[a]) - margin[a]) / vox[a] + 0.5).clamp(0.0, 1.0))
            .fold(1.0, f64::min)
    };
    let border_weight = |v: [f64; 3], r: f64| {
        let f = (2.0 * r0 - r) / r;
        let m = [s.c[0] + v[0] * f, s.c[1] + v[1] * f, s.c[2] + v[2] * f];
        inside([s.c[0] + v[0], s.c[1] + v[1], s.c[2] + v[2]]).min(inside(m))
    };
    shell_voxels(
        img,
        grid,
        s,
        tpl,
        nb,
        sampling,
        with_model,
        couple,
        if with_model { Shell::Model } else { Shell::Centre },
        |v, r, smp, n, value, others, others_dsigma2, coupled| {
            let weight = if near_border { border_weight(v, r) } else { 1.0 };
            if weight == 0.0 {
                return;
            }
            let ip = smp.value;
            let m = ip + others;
            // Blurred indicators of spheres that do not overlap add up to at most 1; where the sum of
            // models exceeds it, spheres overlap (or a fit has grown into its neighbour) and the scan
            // shows solid particle, which no small change of this sphere alters.
            let clipped = m > 1.0;
            let m = m.min(1.0);
            let p = [s.c[0] + v[0], s.c[1] + v[1], s.c[2] + v[2]];
            let terms = Model::light_terms_uw(p[0] * uw_scale[0] - 1.0, p[2] * uw_scale[1] - 1.0);
            let light = model.light_at(&terms);
            // Normalised so particle ≈ 1: dark particles are where the lit liquid is missing.
            let (shape, d_light, background) = if model.dark {
                (1.0 - light * (1.0 - m), -(1.0 - m), 1.0 - light * (1.0 - others.min(1.0)))
            } else {
                (light * m, m, light * others)
            };
            let d = model.offset + amp * shape - value;
            let f = if clipped { 0.0 } else { amp * light };
            let gr = model_derivatives(smp, n).map(|t| f * t);
            // The factors of each product grouped as they always were ((w·d)·g, (w·g)·g,
            // ((w·g)·f)·t): bit-identical sums with the common factors formed once.
            let wd = weight * d;
            let wg = gr.map(|g| weight * g);
            for a in 0..4 {
                acc.g[a] += wd * gr[a];
                for b in a..4 {
                    acc.h[a][b] += wg[a] * gr[b];
                }
            }
            if f != 0.0 {
                let wgf = wg.map(|g| g * f);
                for (slot, tq) in coupled {
                    let block = &mut cross[*slot];
                    for a in 0..4 {
                        for b in 0..4 {
                            block[a][b] += wgf[a] * tq[b];
                        }
                    }
                }
            }
            acc.ss += d * d;
            acc.n += 1;
            acc.sip += (value - model.offset - amp * background) * light * ip;
            acc.sip2 += (light * ip) * (light * ip);
            if with_model {
                let mut jm = [0.0; NS];
                jm[..5].copy_from_slice(&[
                    shape,
                    1.0,
                    gr[3],
                    f * (smp.d_sp2 + others_dsigma2[0]),
                    f * (smp.d_sy2 + others_dsigma2[1]),
                ]);
                for i in 0..NL {
                    jm[5 + i] = amp * d_light * terms[i];
                }
                // Grouped as before ((w·d)·j, (w·j)·j, (w·j)·g): bit-identical sums.
                let wj = jm.map(|j| weight * j);
                for a in 0..NS {
                    acc.gm[a] += wd * jm[a];
                    for b in a..NS {
                        acc.hm[a][b] += wj[a] * jm[b];
                    }
                    for b in 0..4 {
                        acc.hmp[a][b] += wj[a] * gr[b];
                    }
                }
            }
        },
    );
    // Only the upper triangles were summed.
    for a in 0..4 {
        for b in 0..a {
            acc.h[a][b] = acc.h[b][a];
        }
    }
    for a in 0..NS {
        for b in 0..a {
            acc.hm[a][b] = acc.hm[b][a];
        }
    }
    (acc, cross)
}

/// A 4×4 block over one sphere's unknowns (centre x, y, z and radius).
type Block = [[f64; 4]; 4];
/// One sphere's normal equations: its Gauss–Newton matrix and gradient.
type System = (Block, [f64; 4]);
/// The neighbours one sphere shares shell voxels with, and the cross blocks with each.
type Coupling = (Vec<usize>, Vec<Block>);

/// Terms of the illumination map: u, w, u², u·w, w² over the image plane (x, z scaled to [−1, 1]).
const NL: usize = 5;
/// Shared parameters seen from one voxel: amp, offset, own species' radius, σ_p², σ_y², the light.
const NS: usize = 5 + NL;
/// All shared parameters: amp, offset, R_small, R_large, σ_p², σ_y², the light.
const NG: usize = 6 + NL;

/// Spheres in the sample the model is first measured on.
const MODEL_SAMPLE: usize = 150;

/// The largest step while spreading, relative to `max_step`. The χ² maps' candidates come from a
/// coarse grid: on the 0.6 mm sheet reference scan 16 % of them (41 % of the large) asked for a
/// first step of more than a voxel, mostly along the sheet, up to 3 voxels; capped at one voxel they
/// took a third iteration to arrive. The residual search's candidates, placed among
/// held spheres, come from the same coarse grid and spread the same way.
const SPREAD_STEP: f64 = 2.0;

/// Spreading after the sample (not placing new spheres among held ones, which stops when the
/// largest step is below 20 tolerances) ends when 95 % of the spheres step by less than this many
/// tolerances (it was 20): a full-shell settle step shrinks ~30× per iteration, so one settle
/// iteration brings these within 2 tolerances.
const SPREAD_DONE: f64 = 60.0;

/// Which voxels of a shell an iteration visits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sampling {
    Full,
    /// Every other row, a checkerboard along it. (Every other slice as well, an eighth, halved the
    /// spread phase's time but merged a pair of spheres stacked along y on the 1 mm sheet reference
    /// scan at dy = 2·dx.)
    Quarter,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Model and a sample of spheres.
    Sample,
    /// Every sphere, model held.
    Spread,
    /// Model and every sphere.
    Joint,
    /// Every sphere on its whole shell, model held, until converged.
    Settle,
}

/// Solve a small system with fixed size through `linalg::solve`.
fn solve<const N: usize>(a: [[f64; N]; N], b: [f64; N]) -> Option<[f64; N]> {
    let x = crate::linalg::solve(a.iter().map(|r| r.to_vec()).collect(), b.to_vec())?;
    x.try_into().ok()
}

/// What refinement did.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineReport {
    pub iterations: usize,
    /// RMS residual over all shell voxels, in contrast units.
    pub rms_residual: f64,
    /// Largest position step (mm) of each iteration: the convergence history.
    pub steps: Vec<f64>,
    /// Residual variance per shell voxel (contrast units²) that weighted the radius prior.
    pub sigma2: f64,
}

impl RefineReport {
    /// Take in a later call's report: its steps continue the history, its residual is the latest.
    pub fn absorb(&mut self, later: &RefineReport) {
        self.steps.extend(&later.steps);
        self.rms_residual = later.rms_residual;
    }
}

/// The first pass of a locate that measures its model (`settings.fit_model`, not settling), run on
/// the scan binned 2×2×2: block means over whole blocks, so a binned voxel's centre is its block's
/// and positions carry over in mm (an odd last slice or column is left out, and an odd top row:
/// z counts up from the bottom row). It only places the spheres and starts the model (measured
/// again on the full scan afterwards, the spheres settled on it at the end; until then their
/// figures are the binned scan's), and an eighth of the voxels serves that as well.
/// The PSF widths carry over by the voxels' own averaging ([`Model::effective_sigma`]: a binned
/// voxel averages over twice the width); the tolerance scales with the voxel, the step cap stays
/// the scan's (a larger one spread the spheres no faster).
pub fn first_pass_binned(
    img: &Array3<f32>,
    grid: &Grid,
    spheres: &mut [Sphere],
    model: &mut Model,
    settings: &RefineSettings,
) -> RefineReport {
    let (ny, nz, nx) = img.dim();
    let (cy, cz, cx) = (ny / 2, nz / 2, nx / 2);
    let top = nz % 2;
    let mut binned = Array3::<f32>::zeros((cy, cz, cx));
    binned.axis_iter_mut(ndarray::Axis(0)).into_par_iter().enumerate().for_each(|(j, mut plane)| {
        for k in 0..cz {
            let rows = [(0, 0), (0, 1), (1, 0), (1, 1)]
                .map(|(a, b)| img.slice(ndarray::s![2 * j + a, top + 2 * k + b, ..]));
            for i in 0..cx {
                let sum: f32 = rows.iter().map(|r| r[2 * i] + r[2 * i + 1]).sum();
                plane[[k, i]] = 0.125 * sum;
            }
        }
    });
    let [dx, dy, dz] = grid.voxel.xyz();
    let coarse = Grid::new(
        crate::geometry::VoxelSize::new(2.0 * dx, 2.0 * dy, 2.0 * dz).expect("positive voxels"),
        cx,
        cy,
        cz,
    );
    // The voxel's own variance grows from v²/12 to (2v)²/12 along each axis.
    let added = [(dx * dx + dz * dz) / 8.0, dy * dy / 4.0];
    let fine_sigma = model.sigma;
    model.sigma = [0, 1].map(|a| (fine_sigma[a].powi(2) + added[a]).sqrt());
    let coarse_settings = RefineSettings {
        tolerance: 2.0 * settings.tolerance,
        min_sigma: 2.0 * settings.min_sigma,
        ..*settings
    };
    let report = refine(&binned, &coarse, spheres, model, &coarse_settings, &mut TemplateCache::default());
    model.sigma = [0, 1].map(|a| (model.sigma[a].powi(2) - added[a]).max(settings.min_sigma.powi(2)).sqrt());
    report
}

/// Refine `spheres` and (optionally) the shared `model` against the normalised image. `cache`
/// carries the templates from one call on a scan to the next; a first call passes
/// `TemplateCache::default()`.
pub fn refine(
    img: &Array3<f32>,
    grid: &Grid,
    spheres: &mut [Sphere],
    model: &mut Model,
    settings: &RefineSettings,
    cache: &mut TemplateCache,
) -> RefineReport {
    let mut report = RefineReport {
        iterations: 0,
        rms_residual: 0.0,
        steps: Vec::new(),
        sigma2: settings.held.unwrap_or(0.01),
    };
    if spheres.is_empty() {
        return report;
    }
    // The shell loops read rows by offset.
    let standard;
    let img = if img.is_standard_layout() {
        img
    } else {
        standard = img.as_standard_layout().into_owned();
        &standard
    };
    let mut templates = Templates::cached(cache, model, grid.voxel.xyz());
    let mut accs: Vec<Accum> = vec![Accum::default(); spheres.len()];
    // A particle is re-fitted while it or a neighbour still moves; the others keep their last sums.
    let mut active: Vec<bool> = spheres.iter().map(|s| !s.settled).collect();
    let mut moved: Vec<f64> = spheres.iter().map(|s| if s.settled { 0.0 } else { f64::INFINITY }).collect();
    // The model is measured first on a sample of spheres spread through the volume (their
    // neighbours held where the χ² maps put them), then every sphere is refined with it, then model
    // and spheres take joint steps until both settle, and the spheres settle once more (unless the
    // caller settles them later: `settle`).
    let sample: Vec<bool> = {
        let stride = spheres.len().div_ceil(MODEL_SAMPLE).max(1);
        (0..spheres.len()).map(|n| n % stride == 0).collect()
    };
    // Spheres placed by an earlier call (every one settled) while the model is to be fitted: the
    // model is measured again on the sample, now among all its neighbours in place, and every sphere
    // then settles with it; nothing needs spreading.
    let remeasure = settings.fit_model && spheres.iter().all(|s| s.settled);
    // A call that neither fits the model nor settles places the spheres not yet settled (found by
    // the residual search, or next to a ghost taken out) among the others held where they are: all
    // of them settle later, and waking each one a new sphere moves would settle the whole packing.
    let place_new = !settings.fit_model && !settings.settle;
    let mut phase = if place_new {
        Phase::Spread
    } else if !settings.fit_model {
        Phase::Settle
    } else if spheres.len() > MODEL_SAMPLE {
        Phase::Sample
    } else {
        Phase::Joint
    };
    let mut phase_iterations = 0;
    let sampled = phase == Phase::Sample;
    let mut last_step = vec![[0.0f64; 3]; spheres.len()];
    // Spheres stopped at a kink of their objective in the settle (below).
    let mut pinned = vec![false; spheres.len()];
    // Spheres fitted in the settle's first (polish) iteration, jointly with their neighbours.
    let mut polished = vec![false; spheres.len()];
    // Residual variance for the radius prior's weight, updated as the fit improves.
    let mut sigma2 = settings.held.unwrap_or(0.01);
    let mut species_radius = model.radius;
    let mut model_changed = f64::INFINITY;
    for it in 0..4 * settings.iterations.max(1) {
        let with_model = matches!(phase, Phase::Sample | Phase::Joint);
        // Once every sphere has been placed with the sample's model, the model's polish is measured on
        // the sample again, now among placed neighbours. (The full set: 0.0216 against 0.0227 voxel on
        // the paper-scale reference scan for ~25 % more time, and on the 1 mm sheet at dy = 2·dx it
        // merged a pair of spheres stacked along y that the sample-only polish keeps apart.)
        let only_sample = phase == Phase::Sample || (sampled && phase == Phase::Joint);
        // Early steps need direction, not precision: part of each shell's voxels serves them.
        let sampling = if phase == Phase::Settle { Sampling::Full } else { Sampling::Quarter };
        // The first full-shell iteration after the sparse phases (which run when the model is
        // fitted): Gauss–Newton steps on the coupled system shrink ~30× per iteration here
        // (measured), so a sphere whose step is below 30× the tolerance has a next step near it and
        // is not fitted again.
        let polish = phase == Phase::Settle && phase_iterations == 0 && settings.fit_model;
        // The iteration after it wakes only the spheres that moved by 30× the tolerance or more,
        // not their neighbours as well where the polish fitted those too: its steps were solved
        // jointly with the neighbours' (the cross terms of their shared voxels), so such a
        // neighbour's own error after it is a Gauss–Newton step's share of its move, near the
        // tolerance. A sphere the polish held, beside one that moved, still wakes. (On the
        // independent renderer's nine paper-scale cases every centre RMSE the same to 10⁻⁴ voxel;
        // 12.5 % fewer instructions on the 0.6 mm sheet scan, most of it the 514 spheres the
        // second settle iteration woke before.)
        let after_polish = phase == Phase::Settle && phase_iterations == 1 && settings.fit_model;
        let points: Vec<[f64; 3]> = spheres.iter().map(|s| s.c).collect();
        let tree = ImmutableKdTree::<f64, 3>::new_from_slice(&points).expect("finite positions");
        let snapshot: &[Sphere] = spheres;
        let previous = &accs;
        let pad = 2.0 * REACH * model.sigma[0].max(model.sigma[1]) + 4.0 * settings.max_step;
        let largest_radius = snapshot.iter().fold(0.0f64, |a, q| a.max(q.radius));
        // In the sample phase the neighbours are held, so nothing is solved jointly.
        let couple = !only_sample;
        let (fresh, couplings): (Vec<(Accum, bool)>, Vec<Coupling>) = (0..snapshot.len())
            .into_par_iter()
            .map(|n| {
                if only_sample && !sample[n] {
                    return ((previous[n], false), (Vec::new(), Vec::new()));
                }
                let idx = neighbours(snapshot, largest_radius, pad, &tree, n);
                // Fitted jointly with its neighbours in the polish: their moves do not wake it.
                let joint = after_polish && polished[n];
                let wake = with_model
                    || active[n]
                    || (!(place_new || joint) && idx.iter().any(|&m| moved[m] > 4.0 * settings.tolerance));
                let s = &snapshot[n];
                if wake {
                    let nb: Vec<Neighbour> = idx
                        .iter()
                        .map(|&m| Neighbour {
                            c: snapshot[m].c,
                            radius: snapshot[m].radius,
                            species: snapshot[m].species,
                        })
                        .collect();
                    let (acc, cross) = if with_model {
                        accumulate::<true>(img, grid, s, &nb, model, &templates, sampling, couple)
                    } else {
                        accumulate::<false>(img, grid, s, &nb, model, &templates, sampling, couple)
                    };
                    // Most spheres within reach share no shell voxel with this one: keep the others.
                    let mut coupling: Coupling = idx
                        .into_iter()
                        .zip(cross)
                        .filter(|(_, c)| c.iter().flatten().any(|&v| v != 0.0))
                        .unzip();
                    // Held for the whole iteration, a list per sphere: no growth slack.
                    coupling.0.shrink_to_fit();
                    coupling.1.shrink_to_fit();
                    ((acc, true), coupling)
                } else {
                    ((previous[n], false), (Vec::new(), Vec::new()))
                }
            })
            .unzip();
        // Each particle's own normal equations (centre, radius), with the radius prior or pinned.
        let systems: Vec<Option<System>> = spheres
            .iter()
            .zip(&fresh)
            .map(|(s, (a, fitted))| {
                if !*fitted || a.n < 10 {
                    return None;
                }
                // Levenberg damping keeps a step sane where the shell is cut by the border.
                let mut h = a.h;
                for (p, row) in h.iter_mut().enumerate() {
                    row[p] *= 1.0 + 1e-3;
                }
                let mut g = a.g;
                let mean_r = species_radius[s.species];
                match settings.radius_prior {
                    Some(rel) => {
                        // The prior (R − R̄)²/(rel·R̄)², in the same units as the residual sum.
                        let w = sigma2 / (rel * mean_r).powi(2);
                        h[3][3] += w;
                        g[3] += w * (s.radius - mean_r);
                    }
                    None => {
                        for p in 0..4 {
                            h[3][p] = 0.0;
                            h[p][3] = 0.0;
                        }
                        h[3][3] = 1.0;
                        g[3] = 0.0;
                    }
                }
                Some((h, g))
            })
            .collect();
        // The shared parameters' step comes first, from the joint system with every particle's own
        // unknowns eliminated (Schur complement), so particles and model do not both chase the same
        // residual; each particle then solves for its own step given the model's.
        let applied = if with_model {
            let before = *model;
            let step = model_step(spheres, &fresh, &systems, settings);
            apply_model_step(model, step, settings);
            let mut d = [0.0; NG];
            d[..6].copy_from_slice(&[
                model.amp - before.amp,
                model.offset - before.offset,
                model.radius[0] - before.radius[0],
                model.radius[1] - before.radius[1],
                model.sigma[0].powi(2) - before.sigma[0].powi(2),
                model.sigma[1].powi(2) - before.sigma[1].powi(2),
            ]);
            for i in 0..NL {
                d[6 + i] = model.light[i] - before.light[i];
            }
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
            let change = (0..2)
                .map(|a| rel(model.sigma[a], before.sigma[a]))
                .chain([rel(model.amp, before.amp), rel(model.radius[0], before.radius[0])])
                .chain((0..NL).map(|i| (model.light[i] - before.light[i]).abs()))
                .fold(0.0f64, f64::max);
            model_changed = change;
            Some(d)
        } else {
            None
        };
        // Each particle's gradient with the model's step folded in.
        let systems: Vec<Option<System>> = systems
            .into_iter()
            .zip(spheres.iter().zip(&fresh))
            .map(|(sys, (s, (a, _)))| {
                let (h, mut g) = sys?;
                if let Some(d) = applied {
                    let map = global_map(s.species);
                    for p in 0..4 {
                        for (q, &m) in map.iter().enumerate() {
                            g[p] += a.hmp[q][p] * d[m];
                        }
                    }
                    if settings.radius_prior.is_none() {
                        g[3] = 0.0;
                    }
                }
                Some((h, g))
            })
            .collect();
        let steps = coupled_steps(spheres, &systems, &couplings, settings.radius_prior.is_none());
        let mut largest: f64 = 0.0;
        let max_step =
            if phase == Phase::Spread { SPREAD_STEP * settings.max_step } else { settings.max_step };
        for (n, (s, (fitted, step))) in
            spheres.iter_mut().zip(fresh.iter().map(|f| f.1).zip(&steps)).enumerate()
        {
            if only_sample && !fitted {
                continue;
            }
            moved[n] = 0.0;
            active[n] = false;
            let mean_r = species_radius[s.species];
            if pinned[n] {
                continue;
            }
            if let Some(step) = *step {
                let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                let len = norm([step[0], step[1], step[2]]);
                let mut scale = if len > max_step { max_step / len } else { 1.0 };
                // Where the neighbours are held (the sample phase) touching spheres still step from
                // each other's old state and may overshoot (Jacobi); a step that turns back is halved.
                let p = last_step[n];
                let turns = p[0] * step[0] + p[1] * step[1] + p[2] * step[2] < 0.0;
                if !couple && turns {
                    scale *= 0.5;
                }
                // In the settle a sphere on a kink of its objective (a voxel entering or leaving its
                // band) can see-saw across it by exactly the step it came by (0.003–0.005 mm on the
                // dy = 2·dx reference scans, hundreds of neighbours kept awake to the iteration cap),
                // where a converging step shrinks ~30×: it stops halfway, at the kink.
                let back = norm([step[0] * scale + p[0], step[1] * scale + p[1], step[2] * scale + p[2]]);
                if phase == Phase::Settle && turns && norm(p) > settings.tolerance && back < 0.1 * norm(p) {
                    scale *= 0.5;
                    pinned[n] = true;
                }
                last_step[n] = [step[0] * scale, step[1] * scale, step[2] * scale];
                for p in 0..3 {
                    s.c[p] += step[p] * scale;
                }
                let dr = step[3].clamp(-0.05 * mean_r, 0.05 * mean_r);
                s.radius += dr;
                moved[n] = (len * scale).max(dr.abs());
                if polish && moved[n] < 30.0 * settings.tolerance {
                    moved[n] = 0.0;
                }
                active[n] = moved[n] > settings.tolerance;
                largest = largest.max(moved[n]);
            }
        }
        if polish {
            polished.iter_mut().zip(&fresh).for_each(|(p, f)| *p = f.1);
        }
        accs = fresh.into_iter().map(|(a, _)| a).collect();
        let (ss, cnt): (f64, usize) = accs.iter().fold((0.0, 0), |(s, c), a| (s + a.ss, c + a.n));
        if cnt > 0 && settings.held.is_none() {
            sigma2 = (ss / cnt as f64).max(1e-8);
        }
        report.iterations = it + 1;
        report.steps.push(largest);
        phase_iterations += 1;
        let limit = phase_iterations >= settings.iterations.max(1);
        let next = match phase {
            Phase::Sample if model_changed < 2e-3 || limit => {
                // Every sphere now starts from the sample's model.
                active.iter_mut().for_each(|a| *a = true);
                moved.iter_mut().for_each(|m| *m = f64::INFINITY);
                Some(if remeasure { Phase::Settle } else { Phase::Spread })
            }
            // A few new spheres among held ones: the largest step decides.
            Phase::Spread if place_new => (largest >= 20.0 * settings.tolerance && !limit).then_some(phase),
            // A few candidates that are not spheres (ghosts, about to be pruned) wander for longer:
            // the bulk decides.
            Phase::Spread
                if crate::linalg::quantile(&moved, 0.95) < SPREAD_DONE * settings.tolerance || limit =>
            {
                Some(Phase::Joint)
            }
            // After the sample's fit the joint steps only polish the model.
            Phase::Joint if model_changed < 2e-3 || (sampled && phase_iterations >= 2) || limit => {
                if sampled || remeasure {
                    // The spheres outside the sample have not seen the polished model yet.
                    active.iter_mut().for_each(|a| *a = true);
                    moved.iter_mut().for_each(|m| *m = f64::INFINITY);
                }
                Some(Phase::Settle)
            }
            Phase::Settle if largest < settings.tolerance || limit => None,
            p => Some(p),
        };
        if settings.radius_prior.is_some() {
            if settings.held.is_none() {
                species_radius = mean_radii(spheres, model.radius);
                model.radius = species_radius;
            }
        } else {
            for s in spheres.iter_mut() {
                s.radius = model.radius[s.species];
            }
            species_radius = model.radius;
        }
        templates.update(model);
        match next {
            None => break,
            Some(Phase::Settle) if phase != Phase::Settle && !settings.settle => break,
            Some(p) if p != phase => {
                phase = p;
                phase_iterations = 0;
            }
            Some(_) => {}
        }
    }

    // Final residuals and uncertainties from each sphere's last accumulation; a sphere this call
    // never woke keeps the figures of the call that did.
    for (s, a) in spheres.iter_mut().zip(&accs) {
        if a.n == 0 && s.settled {
            continue;
        }
        s.voxels = a.n;
        s.contrast = if a.sip2 > 0.0 { a.sip / (model.amp * a.sip2) } else { 0.0 };
        s.residual = if a.n > 0 { (a.ss / a.n as f64).sqrt() } else { f64::INFINITY };
        let h3 = [0, 1, 2].map(|p| [a.h[p][0], a.h[p][1], a.h[p][2]]);
        s.sigma = match crate::linalg::inverse(&h3.iter().map(|r| r.to_vec()).collect::<Vec<_>>()) {
            Some(inv) if a.n > 10 => (sigma2 * (inv[0][0] + inv[1][1] + inv[2][2]) / 3.0).max(0.0).sqrt(),
            _ => f64::INFINITY,
        };
    }
    let (ss, n) = spheres
        .iter()
        .filter(|s| s.residual.is_finite())
        .fold((0.0, 0usize), |(ss, n), s| (ss + s.residual * s.residual * s.voxels as f64, n + s.voxels));
    report.rms_residual = if n > 0 { (ss / n as f64).sqrt() } else { sigma2.sqrt() };
    report.sigma2 = sigma2;
    spheres.iter_mut().for_each(|s| s.settled = true);
    cache.0 = Some(templates);
    report
}

// `!(a > b)` is meant: it is also true when a is NaN, which must stop the iteration.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
/// Every fitted particle's Gauss–Newton step from the joint system over all of them: each
/// particle's own 4×4 normal equations coupled to its neighbours' by the cross terms of the voxels
/// their shells share (averaged over the two sides so the system is symmetric), solved by
/// conjugate gradients preconditioned with the particles' own blocks. Particles without a system
/// are held. Sums run in a fixed order, so the result does not depend on the thread count.
fn coupled_steps(
    spheres: &[Sphere],
    systems: &[Option<System>],
    couplings: &[Coupling],
    fixed_radius: bool,
) -> Vec<Option<[f64; 4]>> {
    let n = systems.len();
    // Symmetric off-diagonal blocks between fitted particles, B_nm = ½(C_nm + C_mnᵀ), formed where
    // they are used from the two cross terms (held once, in `couplings`): per coupled pair only
    // where the cross terms lie.
    let block = |a: usize, at: usize, back: Option<usize>| -> Block {
        let c_ab = &couplings[a].1[at];
        let b = couplings[a].0[at];
        let mut blk = [[0.0; 4]; 4];
        for p in 0..4 {
            for q in 0..4 {
                blk[p][q] = match back {
                    Some(k) => 0.5 * (c_ab[p][q] + couplings[b].1[k][q][p]),
                    None => c_ab[p][q],
                };
                if fixed_radius && (p == 3 || q == 3) {
                    blk[p][q] = 0.0;
                }
            }
        }
        blk
    };
    let offdiag: Vec<Vec<(usize, usize, Option<usize>)>> = (0..n)
        .into_par_iter()
        .map(|a| {
            let (idx, cross) = &couplings[a];
            if systems[a].is_none() || cross.is_empty() {
                return Vec::new();
            }
            idx.iter()
                .enumerate()
                .filter(|&(_, &b)| systems[b].is_some())
                // Two candidates for one sphere (a duplicate or a ghost inside it, not yet pruned)
                // make the joint system singular along their difference: they are left to step
                // each from the other's place.
                .filter(|&(_, &b)| {
                    let (p, q) = (&spheres[a], &spheres[b]);
                    let d2: f64 = (0..3).map(|k| (p.c[k] - q.c[k]).powi(2)).sum();
                    d2 > (OVERLAPPING * (p.radius + q.radius)).powi(2)
                })
                .filter_map(|(at, &b)| {
                    let back = couplings[b].0.iter().position(|&m| m == a);
                    let blk = block(a, at, back);
                    (blk.iter().flatten().any(|&v| v != 0.0)).then_some((b, at, back))
                })
                .collect()
        })
        .collect();
    let inv: Vec<Option<Block>> = systems
        .iter()
        .map(|sys| {
            let (h, _) = sys.as_ref()?;
            let m = crate::linalg::inverse(&h.iter().map(|r| r.to_vec()).collect::<Vec<_>>())?;
            let mut out = [[0.0; 4]; 4];
            for p in 0..4 {
                for q in 0..4 {
                    out[p][q] = m[p][q];
                }
            }
            Some(out)
        })
        .collect();
    let mul =
        |m: &Block, v: &[f64; 4]| -> [f64; 4] { [0, 1, 2, 3].map(|p| (0..4).map(|q| m[p][q] * v[q]).sum()) };
    let dot = |a: &[[f64; 4]], b: &[[f64; 4]]| -> f64 {
        a.iter().zip(b).map(|(x, y)| x[0] * y[0] + x[1] * y[1] + x[2] * y[2] + x[3] * y[3]).sum()
    };
    // A particle without a system has no inverse either.
    let live = |a: usize| inv[a].is_some();
    let apply = |x: &[[f64; 4]]| -> Vec<[f64; 4]> {
        (0..n)
            .into_par_iter()
            .map(|a| {
                if !live(a) {
                    return [0.0; 4];
                }
                let (h, _) = systems[a].as_ref().expect("live");
                let mut y = mul(h, &x[a]);
                for &(b, at, back) in &offdiag[a] {
                    if live(b) {
                        let t = mul(&block(a, at, back), &x[b]);
                        for p in 0..4 {
                            y[p] += t[p];
                        }
                    }
                }
                y
            })
            .collect()
    };
    let precondition = |r: &[[f64; 4]]| -> Vec<[f64; 4]> {
        (0..n).map(|a| if live(a) { mul(inv[a].as_ref().expect("live"), &r[a]) } else { [0.0; 4] }).collect()
    };
    // Solve A x = −g from x = 0.
    let mut x = vec![[0.0f64; 4]; n];
    let mut r: Vec<[f64; 4]> = (0..n)
        .map(|a| if live(a) { systems[a].as_ref().expect("live").1.map(|v| -v) } else { [0.0; 4] })
        .collect();
    let mut z = precondition(&r);
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let start = rz;
    for _ in 0..100 {
        if !(rz > 1e-14 * start) {
            break;
        }
        let ap = apply(&p);
        let pap = dot(&p, &ap);
        if !(pap > 0.0) {
            break;
        }
        let alpha = rz / pap;
        for a in 0..n {
            for q in 0..4 {
                x[a][q] += alpha * p[a][q];
                r[a][q] -= alpha * ap[a][q];
            }
        }
        z = precondition(&r);
        let rz_next = dot(&r, &z);
        let beta = rz_next / rz;
        rz = rz_next;
        for a in 0..n {
            for q in 0..4 {
                p[a][q] = z[a][q] + beta * p[a][q];
            }
        }
    }
    (0..n).map(|a| live(a).then_some(x[a]).filter(|v| v.iter().all(|c| c.is_finite()))).collect()
}

/// Centres closer than this fraction of the sum of radii are one sphere found twice, not two that touch.
const OVERLAPPING: f64 = 0.8;

/// Mean radius of each species (the previous value where a species has no particle).
fn mean_radii(spheres: &[Sphere], previous: [f64; 2]) -> [f64; 2] {
    let mut sum = [0.0; 2];
    let mut n = [0usize; 2];
    for s in spheres {
        sum[s.species] += s.radius;
        n[s.species] += 1;
    }
    [0, 1].map(|k| if n[k] >= MIN_SPECIES_MEAN { sum[k] / n[k] as f64 } else { previous[k] })
}

/// A species with fewer spheres keeps its given mean radius: so few cannot measure it, and the
/// candidates still being judged (ghosts in the gaps of the other species' packing) would pull it.
/// (A single small intruder among large spheres: its ghosts dragged the mean to 0.75 of the true
/// radius, and the intruder itself was then dropped as too far from its species' size.)
pub const MIN_SPECIES_MEAN: usize = 20;

#[allow(clippy::needless_range_loop)] // index form mirrors the algebra
/// The joint Gauss–Newton step of the shared parameters [amp, offset, R_small, R_large, σ_p², σ_y²]
/// with every particle's own unknowns eliminated: (H_θθ − Σ H_θp H_pp⁻¹ H_pθ) Δθ =
/// −(g_θ − Σ H_θp H_pp⁻¹ g_p).
fn model_step(
    spheres: &[Sphere],
    fresh: &[(Accum, bool)],
    systems: &[Option<System>],
    settings: &RefineSettings,
) -> Option<[f64; NG]> {
    let mut h = [[0.0f64; NG]; NG];
    let mut g = [0.0f64; NG];
    let mut count = [0usize; 2];
    for ((s, (a, _)), sys) in spheres.iter().zip(fresh).zip(systems) {
        let Some((hp, gp)) = sys else { continue };
        count[s.species] += 1;
        let map = global_map(s.species);
        let Some(inv) = crate::linalg::inverse(&hp.iter().map(|r| r.to_vec()).collect::<Vec<_>>()) else {
            continue;
        };
        let mut hmp = a.hmp;
        if settings.radius_prior.is_none() {
            for row in hmp.iter_mut() {
                row[3] = 0.0;
            }
        }
        // H_pp⁻¹ H_pθ (4×NS) and H_pp⁻¹ g_p.
        let x: Vec<[f64; NS]> = (0..4)
            .map(|p| {
                let mut col = [0.0; NS];
                for q in 0..NS {
                    col[q] = (0..4).map(|k| inv[p][k] * hmp[q][k]).sum();
                }
                col
            })
            .collect();
        let y: [f64; 4] = [0, 1, 2, 3].map(|p| (0..4).map(|k| inv[p][k] * gp[k]).sum());
        for p in 0..NS {
            g[map[p]] += a.gm[p] - (0..4).map(|k| hmp[p][k] * y[k]).sum::<f64>();
            for q in 0..NS {
                h[map[p]][map[q]] += a.hm[p][q] - (0..4).map(|k| hmp[p][k] * x[k][q]).sum::<f64>();
            }
        }
    }
    // Radii belong to the particles when they fit their own; a species with too few particles to
    // measure its mean keeps it.
    for sp in 0..2 {
        if count[sp] < MIN_SPECIES_MEAN || settings.radius_prior.is_some() {
            let idx = 2 + sp;
            for p in 0..NG {
                h[idx][p] = 0.0;
                h[p][idx] = 0.0;
            }
            h[idx][idx] = 1.0;
            g[idx] = 0.0;
        }
    }
    if !settings.fit_light {
        for idx in 6..NG {
            for p in 0..NG {
                h[idx][p] = 0.0;
                h[p][idx] = 0.0;
            }
            h[idx][idx] = 1.0;
            g[idx] = 0.0;
        }
    }
    for (p, row) in h.iter_mut().enumerate() {
        row[p] *= 1.0 + 1e-3;
    }
    solve(h, g.map(|v| -v))
}

/// Apply a shared-parameter step, capping relative changes so one step cannot wreck the model.
fn apply_model_step(model: &mut Model, step: Option<[f64; NG]>, settings: &RefineSettings) {
    let Some(step) = step else { return };
    let cap = |v: f64, dv: f64, rel: f64| v + dv.clamp(-rel * v.abs().max(1e-6), rel * v.abs().max(1e-6));
    model.amp = cap(model.amp, step[0], 0.2);
    model.offset += step[1].clamp(-0.1, 0.1);
    model.radius[0] = cap(model.radius[0], step[2], 0.05);
    model.radius[1] = cap(model.radius[1], step[3], 0.05);
    for a in 0..2 {
        // A variance may at most grow fourfold or halve per step.
        let s2 = model.sigma[a] * model.sigma[a];
        let next = (s2 + step[4 + a].clamp(-0.5 * s2, 3.0 * s2)).max(settings.min_sigma.powi(2));
        model.sigma[a] = next.sqrt();
    }
    if settings.fit_light {
        for i in 0..NL {
            model.light[i] += step[6 + i].clamp(-0.2, 0.2);
        }
    }
}

/// Where a voxel's shared-parameter entries go in the global vector.
fn global_map(species: usize) -> [usize; NS] {
    let mut map = [0; NS];
    map[..5].copy_from_slice(&[0, 1, 2 + species, 4, 5]);
    for i in 0..NL {
        map[5 + i] = 6 + i;
    }
    map
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::VoxelSize;

    #[test]
    fn index_ranges_match_floor_and_ceil() {
        // `range` and `floor_i64` stand in for f64::floor/ceil in the shell loops.
        let old = |lo: f64, hi: f64, n: usize| {
            let a = lo.floor().max(0.0) as usize;
            let b = (hi.ceil() as i64).clamp(-1, n as i64 - 1);
            (a, (b + 1).max(0) as usize)
        };
        // (Beyond ±2⁶³ the two differ only in where an empty range's ends saturate.)
        let xs =
            [-1e15, -7.0, -2.5, -1.0, -0.5, -1e-12, -0.0, 0.0, 1e-12, 0.5, 1.0, 2.5, 7.0, 9.999, 10.0, 1e15];
        for &lo in &xs {
            for &hi in &xs {
                for n in [0, 1, 10] {
                    assert_eq!(range(lo, hi, n), old(lo, hi, n), "range({lo}, {hi}, {n})");
                }
            }
        }
        for x in xs.iter().copied().chain([1e30, -1e30, f64::NAN, f64::INFINITY, f64::NEG_INFINITY]) {
            let want = x.floor();
            let want = if want.is_nan() { 0 } else { want as i64 };
            assert_eq!(floor_i64(x), want, "floor_i64({x})");
        }
        assert_eq!(range(f64::NAN, f64::NAN, 10), old(f64::NAN, f64::NAN, 10));
    }

    #[test]
    fn template_matches_the_isotropic_closed_form() {
        // A ball blurred by an isotropic Gaussian has a closed form (no approximation).
        let (r0, s) = (2.0, 0.3);
        let t = Template::build(r0, s, s, [0.01, 0.01]);
        let exact = |r: f64| {
            let q = std::f64::consts::SQRT_2 * s;
            0.5 * (libm::erf((r0 - r) / q) + libm::erf((r0 + r) / q))
                + s / (r * (std::f64::consts::TAU).sqrt())
                    * ((-(r0 + r).powi(2) / (2.0 * s * s)).exp() - (-(r0 - r).powi(2) / (2.0 * s * s)).exp())
        };
        let mut worst: f64 = 0.0;
        for n in 0..200 {
            let r = 1.0 + n as f64 * 0.01;
            for dir in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.6, 0.0, 0.8], [0.48, 0.6, 0.64]] {
                let v = dir.map(|c: f64| c * r);
                worst = worst.max((t.value(v, r0) - exact(r)).abs());
            }
        }
        assert!(worst < 2e-3, "worst {worst}");
    }

    #[test]
    fn sample_derivatives_match_finite_differences() {
        let t = Template::build(1.0, 0.12, 0.35, [0.01, 0.01]);
        let v = [0.7, 0.5, -0.45];
        let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let (smp, _) = t.sample(v, norm(v), 1.02, true).unwrap();
        let h = 1e-4;
        for a in 0..3 {
            let (mut p, mut m) = (v, v);
            p[a] += h;
            m[a] -= h;
            let fd = (t.value(p, 1.02) - t.value(m, 1.02)) / (2.0 * h);
            assert!(
                (fd - smp.grad[a]).abs() < 0.02 * smp.grad[a].abs().max(0.1),
                "axis {a}: {fd} vs {}",
                smp.grad[a]
            );
        }
        // Heat equation: ∂T/∂σ_y² = ½ ∂²T/∂y².
        let (tp, tm) = (
            Template::build(1.0, 0.12, (0.35f64.powi(2) + 1e-3).sqrt(), [0.01, 0.01]),
            Template::build(1.0, 0.12, (0.35f64.powi(2) - 1e-3).sqrt(), [0.01, 0.01]),
        );
        let fd = (tp.value(v, 1.0) - tm.value(v, 1.0)) / 2e-3;
        let (s0, _) = t.sample(v, norm(v), 1.0, true).unwrap();
        assert!((fd - s0.d_sy2).abs() < 0.05 * fd.abs().max(0.05), "{fd} vs {}", s0.d_sy2);
    }

    /// Spheres placed by an earlier call, with a model measured wrongly (as on a first pass that
    /// missed spheres): a call that fits the model measures it again among them and leaves every
    /// sphere where it belongs. More spheres than the model's sample, so the sample path is taken.
    #[test]
    fn remeasures_the_model_among_placed_spheres() {
        let grid = Grid::new(VoxelSize::isotropic(0.2).unwrap(), 64, 64, 64);
        let (r0, truth_sigma) = (0.8, [0.12, 0.3]);
        let tpl = Template::build(r0, truth_sigma[0], truth_sigma[1], [0.02, 0.02]);
        let centres: Vec<[f64; 3]> = (0..6 * 6 * 6)
            .map(|n| {
                let (a, b, c) = (n % 6, (n / 6) % 6, n / 36);
                let jitter = |k: usize| 0.05 * (((n * 7 + k * 13) % 11) as f64 / 10.0 - 0.5);
                [
                    1.6 + 2.0 * a as f64 + jitter(0),
                    1.6 + 2.0 * b as f64 + jitter(1),
                    1.6 + 2.0 * c as f64 + jitter(2),
                ]
            })
            .collect();
        let mut img = Array3::<f32>::zeros(grid.shape());
        let reach = r0 + 2.0;
        for ((j, k, i), v) in img.indexed_iter_mut() {
            let p = grid.to_mm([j as f64, k as f64, i as f64]);
            for c in &centres {
                let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                if d.iter().all(|x| x.abs() < reach) {
                    *v += tpl.value(d, r0) as f32;
                }
            }
        }
        let mut spheres: Vec<Sphere> = centres
            .iter()
            .map(|&c| Sphere {
                c,
                radius: r0,
                species: 0,
                residual: 0.0,
                sigma: 0.0,
                voxels: 0,
                contrast: 0.0,
                settled: true,
            })
            .collect();
        let mut model = Model::new([r0, 2.0 * r0], [0.1, 0.4], true);
        let settings = RefineSettings {
            iterations: 16,
            fit_model: true,
            radius_prior: Some(0.05),
            tolerance: 1e-4,
            max_step: 0.2,
            min_sigma: 0.01,
            fit_light: false,
            held: None,
            settle: true,
        };
        let rep = refine(&img, &grid, &mut spheres, &mut model, &settings, &mut TemplateCache::default());
        assert!(
            (model.sigma[0] - truth_sigma[0]).abs() < 3e-3 && (model.sigma[1] - truth_sigma[1]).abs() < 3e-3,
            "{model:?} {rep:?}"
        );
        let worst = spheres
            .iter()
            .zip(&centres)
            .map(|(s, c)| (0..3).map(|a| (s.c[a] - c[a]).powi(2)).sum::<f64>().sqrt())
            .fold(0.0f64, f64::max);
        assert!(worst < 2e-3, "worst centre error {worst} mm; {rep:?}");
        assert!(spheres.iter().all(|s| (s.radius - r0).abs() < 3e-3));
    }

    /// An image drawn with the model itself is fitted back: centres, radii and both widths.
    #[test]
    fn recovers_its_own_model() {
        let grid = Grid::new(VoxelSize::isotropic(0.2).unwrap(), 50, 50, 50);
        let truth = Model::new([1.0, 2.0], [0.12, 0.3], true);
        let centres = [([4.1, 5.03, 4.97], 1.05), ([6.2, 5.0, 5.1], 0.97)];
        let tpl = Template::build(1.0, 0.12, 0.3, [0.02, 0.02]);
        let mut img = Array3::<f32>::zeros(grid.shape());
        for ((j, k, i), v) in img.indexed_iter_mut() {
            let p = grid.to_mm([j as f64, k as f64, i as f64]);
            for (c, r0) in centres {
                *v += tpl.value([p[0] - c[0], p[1] - c[1], p[2] - c[2]], r0) as f32;
            }
        }
        let mut spheres: Vec<Sphere> = centres
            .iter()
            .map(|(c, _)| Sphere {
                c: [c[0] + 0.05, c[1] - 0.04, c[2] + 0.03],
                radius: 1.0,
                species: 0,
                residual: 0.0,
                sigma: 0.0,
                voxels: 0,
                contrast: 0.0,
                settled: false,
            })
            .collect();
        let mut model = Model { sigma: [0.1, 0.1], ..truth };
        let settings = RefineSettings {
            iterations: 40,
            fit_model: true,
            radius_prior: Some(0.5),
            tolerance: 1e-5,
            max_step: 0.2,
            min_sigma: 0.01,
            fit_light: false,
            held: None,
            settle: true,
        };
        let rep = refine(&img, &grid, &mut spheres, &mut model, &settings, &mut TemplateCache::default());
        for (s, (c, r0)) in spheres.iter().zip(centres) {
            let e = ((s.c[0] - c[0]).powi(2) + (s.c[1] - c[1]).powi(2) + (s.c[2] - c[2]).powi(2)).sqrt();
            assert!(e < 2e-3 && (s.radius - r0).abs() < 2e-3, "{s:?} vs {c:?} {r0}; {model:?} {rep:?}");
        }
        assert!((model.sigma[0] - 0.12).abs() < 3e-3 && (model.sigma[1] - 0.3).abs() < 3e-3, "{model:?}");
    }
}
