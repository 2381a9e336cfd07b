//! Sub-voxel refinement against a joint model of every particle and of the scan's imaging
//! (SCIENCE.md §2).
//!
//! Model image M(x) = b + a Σₙ I(x − cₙ; Rₙ, Σ). The point-spread function is a Gaussian with its own
//! width along each axis, Σ = diag(σ_x², σ_y², σ_z²): the laser sheet blurs along the scan axis y
//! independently of the optics in the image plane. Across a blurred sphere's surface along the normal
//! n the profile is P(u) with u = (r − R + δ(n))/σ_n, σ_n² = nᵀΣn (the blur across the surface) and
//! δ(n) = (tr Σ − nᵀΣn)/(2R), the inward shift of the half-intensity surface that the blur *along*
//! the surface causes on a curved boundary (for isotropic blur the familiar σ²/R). P is ½ erfc(u/√2)
//! for a Gaussian PSF, or a profile learned from the scan's own shells (`Profile::learn`).
//!
//! Each particle takes Gauss–Newton steps (centre and, unless fixed, its own radius) on the voxels of
//! its own shell, |u| < U, where the residual M − I includes the neighbours' model, so touching spheres
//! do not pull each other. Steps are computed for all particles from the same state (Jacobi, in
//! parallel) and capped. Between position sweeps the shared parameters — amplitude a, offset b and
//! the three PSF widths (and the species radii when radii are fixed) — take one joint Gauss–Newton step
//! until they settle.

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
    /// Whether its shell determined its radius (otherwise the radius stayed near the species mean).
    pub isolated: bool,
}

/// Parameters shared by all particles: the imaging model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    /// Species mean radii (mm).
    pub radius: [f64; 2],
    /// Standard deviations of the PSF along x, y, z (mm), the voxel's own averaging included.
    pub psf: [f64; 3],
    pub amp: f64,
    pub offset: f64,
}

impl Model {
    /// The width w of the tanh profile ½(1 − tanh(s/w)) with the same slope at the edge as this PSF's
    /// erfc profile (RMS over axes), for the χ² templates.
    pub fn tanh_width(&self) -> f64 {
        let s2 = self.psf.iter().map(|s| s * s).sum::<f64>() / 3.0;
        (std::f64::consts::TAU).sqrt() * 0.5 * s2.sqrt()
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
    /// Largest step per iteration (mm).
    pub max_step: f64,
    /// Smallest PSF width the model fit may reach (mm).
    pub min_sigma: f64,
}

/// Shell half-width in units of σ_n: beyond 3σ the erfc profile is flat to 0.14 %.
pub const SHELL: f64 = 3.0;

/// The edge profile P(u) tabulated over u ∈ [−SHELL, SHELL] with its slope, and what it is.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    ip: Vec<f64>,
    dip: Vec<f64>,
    scale: f64,
    pub learned: bool,
}

const LUT_STEPS: usize = 2048;

impl Profile {
    /// ½ erfc(u/√2): the edge of a Gaussian PSF.
    pub fn gaussian() -> Self {
        let scale = LUT_STEPS as f64 / (2.0 * SHELL);
        let ip: Vec<f64> = (0..=LUT_STEPS + 1)
            .map(|n| 0.5 * libm::erfc((n as f64 / scale - SHELL) / std::f64::consts::SQRT_2))
            .collect();
        Self::from_values(ip, scale, false)
    }

    fn from_values(ip: Vec<f64>, scale: f64, learned: bool) -> Self {
        // Slope by central differences of the table itself, so value and slope agree exactly.
        let n = ip.len();
        let dip = (0..n)
            .map(|i| {
                let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
                (ip[b] - ip[a]) * scale / (b - a) as f64
            })
            .collect();
        Self { ip, dip, scale, learned }
    }

    /// (P, dP/du) at u; beyond the table P is 1 or 0 and the slope 0.
    #[inline]
    fn at(&self, u: f64) -> (f64, f64) {
        let f = (u + SHELL) * self.scale;
        if f <= 0.0 {
            return (1.0, 0.0);
        }
        if f >= LUT_STEPS as f64 {
            return (0.0, 0.0);
        }
        let n = f as usize;
        let a = f - n as f64;
        (self.ip[n] + a * (self.ip[n + 1] - self.ip[n]), self.dip[n] + a * (self.dip[n + 1] - self.dip[n]))
    }

    #[inline]
    fn value(&self, u: f64) -> f64 {
        let f = (u + SHELL) * self.scale;
        if f <= 0.0 {
            return 1.0;
        }
        if f >= LUT_STEPS as f64 {
            return 0.0;
        }
        let n = f as usize;
        let a = f - n as f64;
        self.ip[n] + a * (self.ip[n + 1] - self.ip[n])
    }

    /// The profile measured from the shells of isolated spheres: mean normalised intensity
    /// (I − b)/a in bins of u, made monotone (pool adjacent violators), pinned to 1 and 0 at the ends
    /// and lightly smoothed. `None` if too few voxels support it.
    pub fn learn(img: &Array3<f32>, grid: &Grid, spheres: &[Sphere], model: &Model) -> Option<Self> {
        const BINS: usize = 96;
        let (sum, cnt) = spheres
            .par_iter()
            .filter(|s| s.isolated)
            .fold(
                || (vec![0.0f64; BINS], vec![0.0f64; BINS]),
                |(mut sum, mut cnt), s| {
                    shell_voxels(img, grid, s, model, |_, _, geo, value| {
                        let b = ((geo.u + SHELL) / (2.0 * SHELL) * BINS as f64) as usize;
                        if b < BINS {
                            sum[b] += (value - model.offset) / model.amp;
                            cnt[b] += 1.0;
                        }
                    });
                    (sum, cnt)
                },
            )
            .reduce(
                || (vec![0.0; BINS], vec![0.0; BINS]),
                |(mut a, mut c), (b, d)| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                    c.iter_mut().zip(&d).for_each(|(x, y)| *x += y);
                    (a, c)
                },
            );
        if cnt.iter().any(|&c| c < 50.0) {
            return None;
        }
        let mut mean: Vec<f64> = sum.iter().zip(&cnt).map(|(s, c)| s / c).collect();
        // Pool adjacent violators for a non-increasing sequence, weighted by counts.
        let mut blocks: Vec<(f64, f64, usize)> = Vec::new();
        for (i, &m) in mean.iter().enumerate() {
            blocks.push((m * cnt[i], cnt[i], 1));
            while blocks.len() > 1 {
                let (s1, w1, n1) = blocks[blocks.len() - 1];
                let (s0, w0, n0) = blocks[blocks.len() - 2];
                if s0 / w0 < s1 / w1 {
                    blocks.pop();
                    *blocks.last_mut().expect("two blocks") = (s0 + s1, w0 + w1, n0 + n1);
                } else {
                    break;
                }
            }
        }
        let mut i = 0;
        for (s, w, n) in blocks {
            for m in mean.iter_mut().skip(i).take(n) {
                *m = s / w;
            }
            i += n;
        }
        // Smooth over three bins, then map to the table's u grid by linear interpolation between bin
        // centres, with P = 1 and 0 just beyond the ends.
        let smooth: Vec<f64> = (0..BINS)
            .map(|b| {
                let (a, c) = (b.saturating_sub(1), (b + 1).min(BINS - 1));
                (mean[a] + 2.0 * mean[b] + mean[c]) / 4.0
            })
            .collect();
        let scale = LUT_STEPS as f64 / (2.0 * SHELL);
        let ip = (0..=LUT_STEPS + 1)
            .map(|n| {
                let u = n as f64 / scale - SHELL;
                let f = (u + SHELL) / (2.0 * SHELL) * BINS as f64 - 0.5;
                if f <= 0.0 {
                    smooth[0]
                } else if f >= (BINS - 1) as f64 {
                    smooth[BINS - 1]
                } else {
                    let k = f as usize;
                    let t = f - k as f64;
                    smooth[k] * (1.0 - t) + smooth[k + 1] * t
                }
            })
            .collect();
        Some(Self::from_values(ip, scale, true))
    }
}

/// Where a voxel sits on a sphere's blurred surface, and the derivatives refinement needs.
#[derive(Clone, Copy)]
struct Geo {
    u: f64,
    /// ∂u/∂c (centre), ∂u/∂R, ∂u/∂σ_a² for a = x, y, z.
    du_c: [f64; 3],
    du_r: f64,
    du_s: [f64; 3],
}

/// Squared PSF widths and their trace.
#[derive(Clone, Copy)]
struct Psf {
    s2: [f64; 3],
    trace: f64,
    max: f64,
    min: f64,
}

impl Psf {
    fn new(m: &Model) -> Self {
        let s2 = m.psf.map(|s| s * s);
        let max = s2.iter().fold(0.0f64, |a, &b| a.max(b)).sqrt();
        let min = s2.iter().fold(f64::INFINITY, |a, &b| a.min(b)).sqrt();
        Self { s2, trace: s2[0] + s2[1] + s2[2], max, min }
    }
    /// The shell r ∈ [inner, outer] that holds every voxel with |u| < SHELL for radius `r0`.
    fn shell(&self, r0: f64) -> (f64, f64) {
        let dmax = (self.trace - self.min * self.min) / (2.0 * r0);
        let dmin = (self.trace - self.max * self.max) / (2.0 * r0);
        ((r0 - dmax - SHELL * self.max).max(0.0), r0 - dmin + SHELL * self.max)
    }
    /// u of offset v (from the centre, |v| = r) on a sphere of radius r0: value only.
    #[inline]
    fn u(&self, v: [f64; 3], r: f64, r0: f64) -> f64 {
        let inv2 = 1.0 / (r * r);
        let sn2 = (v[0] * v[0] * self.s2[0] + v[1] * v[1] * self.s2[1] + v[2] * v[2] * self.s2[2]) * inv2;
        (r - r0 + (self.trace - sn2) / (2.0 * r0)) / sn2.sqrt()
    }
    #[inline]
    fn geo(&self, v: [f64; 3], r: f64, r0: f64) -> Geo {
        let inv = 1.0 / r;
        let n = [v[0] * inv, v[1] * inv, v[2] * inv];
        let n2 = [n[0] * n[0], n[1] * n[1], n[2] * n[2]];
        let sn2 = n2[0] * self.s2[0] + n2[1] * self.s2[1] + n2[2] * self.s2[2];
        let sn = sn2.sqrt();
        let inv_sn = 1.0 / sn;
        let delta = (self.trace - sn2) / (2.0 * r0);
        let u = (r - r0 + delta) * inv_sn;
        let mut du_c = [0.0; 3];
        for a in 0..3 {
            // ∂σ_n²/∂c_a = −(2 n_a / r)(σ_a² − σ_n²); δ and σ_n follow.
            let dsn2 = -2.0 * n[a] * inv * (self.s2[a] - sn2);
            let ddelta = -dsn2 / (2.0 * r0);
            du_c[a] = (-n[a] + ddelta) * inv_sn - u * dsn2 * 0.5 * inv_sn * inv_sn;
        }
        let du_r = (-1.0 - delta / r0) * inv_sn;
        let du_s = [0, 1, 2].map(|b| (1.0 - n2[b]) / (2.0 * r0) * inv_sn - u * n2[b] * 0.5 * inv_sn * inv_sn);
        Geo { u, du_c, du_r, du_s }
    }
}

/// Visit every voxel of sphere `s`'s shell (|u| < SHELL, inside the volume):
/// f(offset v, r, geometry, value).
fn shell_voxels(
    img: &Array3<f32>,
    grid: &Grid,
    s: &Sphere,
    model: &Model,
    mut f: impl FnMut([f64; 3], f64, &Geo, f64),
) {
    let (ny, nz, nx) = img.dim();
    let psf = Psf::new(model);
    let r0 = s.radius;
    let (rin, rout) = psf.shell(r0);
    let (rin2, rout2) = (rin * rin, rout * rout);
    let dx = grid.voxel.dx();
    let (j0, j1) = range(grid.slice_of_y(s.c[1] - rout), grid.slice_of_y(s.c[1] + rout), ny);
    let (k0, k1) = range(grid.row_of_z(s.c[2] + rout), grid.row_of_z(s.c[2] - rout), nz);
    for j in j0..j1 {
        let y = grid.y_of_slice(j as f64) - s.c[1];
        for k in k0..k1 {
            let z = grid.z_of_row(k as f64) - s.c[2];
            let rho2 = y * y + z * z;
            if rho2 > rout2 {
                continue;
            }
            let xo = (rout2 - rho2).sqrt();
            let xi = if rho2 < rin2 { (rin2 - rho2).sqrt() } else { 0.0 };
            let line = img.slice(ndarray::s![j, k, ..]);
            let line = line.as_slice().expect("rows are contiguous");
            for (a, b) in [(s.c[0] - xo, s.c[0] - xi), (s.c[0] + xi, s.c[0] + xo)] {
                let (i0, i1) = range(grid.col_of_x(a), grid.col_of_x(b), nx);
                for (i, &value) in line.iter().enumerate().take(i1).skip(i0) {
                    let x = (i as f64 + 0.5) * dx - s.c[0];
                    let r = (x * x + rho2).sqrt().max(1e-9);
                    let geo = psf.geo([x, y, z], r, r0);
                    if geo.u.abs() < SHELL {
                        f([x, y, z], r, &geo, value as f64);
                    }
                }
            }
        }
    }
}

fn range(lo: f64, hi: f64, n: usize) -> (usize, usize) {
    let a = lo.floor().max(0.0) as usize;
    let b = (hi.ceil() as i64).clamp(-1, n as i64 - 1);
    (a, (b + 1).max(0) as usize)
}

struct Neighbour {
    c: [f64; 3],
    radius: f64,
}

/// Per-particle accumulation over its shell.
#[derive(Default, Clone, Copy)]
struct Accum {
    /// Unknowns: centre x, y, z and radius.
    g: [f64; 4],
    h: [[f64; 4]; 4],
    ss: f64,
    n: usize,
    /// Σ (I − b − a·others)·P and Σ P², for the sphere's own contrast.
    sip: f64,
    sip2: f64,
    /// Shared parameters: amp, offset, radius (own species), σ_x², σ_y², σ_z².
    gm: [f64; 6],
    hm: [[f64; 6]; 6],
    /// Cross terms between the shared parameters and this particle's own unknowns.
    hmp: [[f64; 4]; 6],
}

fn neighbours(spheres: &[Sphere], reach_pad: f64, tree: &ImmutableKdTree<f64, 3>, n: usize) -> Vec<usize> {
    let s = &spheres[n];
    let largest = spheres.iter().fold(0.0f64, |a, q| a.max(q.radius));
    let reach = s.radius + largest + reach_pad;
    tree.query(&s.c)
        .within::<SquaredEuclidean<f64>>(reach * reach)
        .unsorted()
        .execute()
        .into_iter()
        .map(|q| q.item as usize)
        .filter(|&m| m != n)
        .collect()
}

/// Accumulate gradient, Gauss–Newton matrix and residual of particle `s` over its shell, with the
/// neighbours' model included in the residual. `with_model` also accumulates the shared parameters.
#[allow(clippy::too_many_arguments)]
fn accumulate(
    img: &Array3<f32>,
    grid: &Grid,
    s: &Sphere,
    nb: &[Neighbour],
    model: &Model,
    profile: &Profile,
    with_model: bool,
) -> Accum {
    let psf = Psf::new(model);
    let r0 = s.radius;
    let amp = model.amp;
    let mut acc = Accum::default();
    // Near a border part of the shell lies outside the volume. Where the model and the true edge
    // profile differ, the lost half of the shell would leave the mismatch unbalanced and pull the
    // centre towards the wall; so a voxel is weighted by how far its mirror image through the edge
    // (radius 2R − r, same direction) lies inside the volume, ramping from 0 to 1 over one voxel so
    // the objective stays smooth as the centre moves.
    let ext = grid.extent();
    let ramp = 1.0 / grid.voxel.dx().max(grid.voxel.dy()).max(grid.voxel.dz());
    let rout = psf.shell(r0).1;
    let near_border = (0..3).any(|a| s.c[a] - rout < 0.0 || s.c[a] + rout > ext[a]);
    let mirror_weight = |v: [f64; 3], r: f64| {
        let f = (2.0 * r0 - r) / r;
        let m = [s.c[0] + v[0] * f, s.c[1] + v[1] * f, s.c[2] + v[2] * f];
        let inside = (0..3).map(|a| m[a].min(ext[a] - m[a])).fold(f64::INFINITY, f64::min);
        (inside * ramp + 0.5).clamp(0.0, 1.0)
    };
    // A neighbour's profile is zero beyond its own shell.
    let nb_reach: Vec<f64> = nb.iter().map(|q| psf.shell(q.radius).1).collect();
    shell_voxels(img, grid, s, model, |v, r, geo, value| {
        let weight = if near_border { mirror_weight(v, r) } else { 1.0 };
        if weight == 0.0 {
            return;
        }
        let (ip, dip) = profile.at(geo.u);
        let mut m = ip;
        let p = [s.c[0] + v[0], s.c[1] + v[1], s.c[2] + v[2]];
        for (q, &reach) in nb.iter().zip(&nb_reach) {
            let w = [p[0] - q.c[0], p[1] - q.c[1], p[2] - q.c[2]];
            let rq2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
            if rq2 < reach * reach {
                let rq = rq2.sqrt().max(1e-9);
                m += profile.value(psf.u(w, rq, q.radius));
            }
        }
        // Blurred indicators of spheres that do not overlap add up to at most 1; where the sum of
        // models exceeds it, spheres overlap (or a fit has grown into its neighbour) and the scan
        // shows solid particle, which no small change of this sphere alters.
        let others = m - ip;
        let clipped = m > 1.0;
        let m = m.min(1.0);
        let d = model.offset + amp * m - value;
        let f = if clipped { 0.0 } else { amp * dip };
        let gr = [f * geo.du_c[0], f * geo.du_c[1], f * geo.du_c[2], f * geo.du_r];
        for a in 0..4 {
            acc.g[a] += weight * d * gr[a];
            for b in a..4 {
                acc.h[a][b] += weight * gr[a] * gr[b];
            }
        }
        acc.ss += d * d;
        acc.n += 1;
        acc.sip += (value - model.offset - amp * others) * ip;
        acc.sip2 += ip * ip;
        if with_model {
            let jm = [m, 1.0, gr[3], f * geo.du_s[0], f * geo.du_s[1], f * geo.du_s[2]];
            for a in 0..6 {
                acc.gm[a] += weight * d * jm[a];
                for b in a..6 {
                    acc.hm[a][b] += weight * jm[a] * jm[b];
                }
                for b in 0..4 {
                    acc.hmp[a][b] += weight * jm[a] * gr[b];
                }
            }
        }
    });
    // Only the upper triangles were summed.
    for a in 0..4 {
        for b in 0..a {
            acc.h[a][b] = acc.h[b][a];
        }
    }
    for a in 0..6 {
        for b in 0..a {
            acc.hm[a][b] = acc.hm[b][a];
        }
    }
    acc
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
}

/// Refine `spheres` and (optionally) the shared `model` against the normalised image.
pub fn refine(
    img: &Array3<f32>,
    grid: &Grid,
    spheres: &mut [Sphere],
    model: &mut Model,
    profile: &Profile,
    settings: &RefineSettings,
) -> RefineReport {
    let mut report = RefineReport { iterations: 0, rms_residual: 0.0, steps: Vec::new() };
    if spheres.is_empty() {
        return report;
    }
    let mut accs: Vec<Accum> = vec![Accum::default(); spheres.len()];
    // A particle is re-fitted while it or a neighbour still moves; the others keep their last sums.
    let mut active = vec![true; spheres.len()];
    let mut moved = vec![f64::INFINITY; spheres.len()];
    let mut model_settled = !settings.fit_model;
    // Residual variance for the radius prior's weight, updated as the fit improves.
    let mut sigma2 = 0.01;
    let mut species_radius = model.radius;
    let mut model_changed = f64::INFINITY;
    for it in 0..settings.iterations.max(1) {
        let with_model = !model_settled;
        let points: Vec<[f64; 3]> = spheres.iter().map(|s| s.c).collect();
        let tree = ImmutableKdTree::<f64, 3>::new_from_slice(&points).expect("finite positions");
        let snapshot: &[Sphere] = spheres;
        let previous = &accs;
        let pad = 2.0 * SHELL * Psf::new(model).max;
        let fresh: Vec<(Accum, bool, bool)> = (0..snapshot.len())
            .into_par_iter()
            .map(|n| {
                let idx = neighbours(snapshot, pad, &tree, n);
                let wake = with_model || active[n] || idx.iter().any(|&m| moved[m] > settings.tolerance);
                // Isolated: no neighbour's shell reaches into this sphere's shell.
                let s = &snapshot[n];
                let isolated = idx.iter().all(|&m| {
                    let q = &snapshot[m];
                    let gap = dist(q.c, s.c) - q.radius - s.radius;
                    gap > pad
                });
                if wake {
                    let nb: Vec<Neighbour> =
                        idx.iter().map(|&m| Neighbour { c: snapshot[m].c, radius: snapshot[m].radius }).collect();
                    (accumulate(img, grid, s, &nb, model, profile, with_model), true, isolated)
                } else {
                    (previous[n], false, isolated)
                }
            })
            .collect();
        // Each particle's own normal equations (centre, radius), with the radius prior or pinned.
        let systems: Vec<Option<([[f64; 4]; 4], [f64; 4])>> = spheres
            .iter()
            .zip(&fresh)
            .map(|(s, (a, fitted, _))| {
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
            let d = [
                model.amp - before.amp,
                model.offset - before.offset,
                model.radius[0] - before.radius[0],
                model.radius[1] - before.radius[1],
                model.psf[0].powi(2) - before.psf[0].powi(2),
                model.psf[1].powi(2) - before.psf[1].powi(2),
                model.psf[2].powi(2) - before.psf[2].powi(2),
            ];
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
            let change = (0..3)
                .map(|a| rel(model.psf[a], before.psf[a]))
                .chain([rel(model.amp, before.amp), rel(model.radius[0], before.radius[0])])
                .fold(0.0f64, f64::max);
            model_changed = change;
            Some(d)
        } else {
            None
        };
        let mut largest: f64 = 0.0;
        for (n, (s, ((a, _, isolated), sys))) in spheres.iter_mut().zip(fresh.iter().zip(&systems)).enumerate() {
            s.isolated = *isolated;
            moved[n] = 0.0;
            active[n] = false;
            let Some((h, mut g)) = *sys else { continue };
            if let Some(d) = applied {
                let map = [0, 1, 2 + s.species, 4, 5, 6];
                for p in 0..4 {
                    for (q, &m) in map.iter().enumerate() {
                        g[p] += a.hmp[q][p] * d[m];
                    }
                }
                if settings.radius_prior.is_none() {
                    g[3] = 0.0;
                }
            }
            let mean_r = species_radius[s.species];
            if let Some(step) = solve(h, g.map(|v| -v)) {
                let len = (step[0] * step[0] + step[1] * step[1] + step[2] * step[2]).sqrt();
                let scale = if len > settings.max_step { settings.max_step / len } else { 1.0 };
                for p in 0..3 {
                    s.c[p] += step[p] * scale;
                }
                let dr = step[3].clamp(-0.05 * mean_r, 0.05 * mean_r);
                s.radius += dr;
                moved[n] = (len * scale).max(dr.abs());
                active[n] = moved[n] > settings.tolerance;
                largest = largest.max(moved[n]);
            }
        }
        accs = fresh.into_iter().map(|(a, _, _)| a).collect();
        let (ss, cnt): (f64, usize) = accs.iter().fold((0.0, 0), |(s, c), a| (s + a.ss, c + a.n));
        if cnt > 0 {
            sigma2 = (ss / cnt as f64).max(1e-8);
        }
        report.iterations = it + 1;
        report.steps.push(largest);
        if with_model {
            model_settled = model_changed < 1e-3;
        }
        if settings.radius_prior.is_some() {
            species_radius = mean_radii(spheres, model.radius);
            model.radius = species_radius;
        } else {
            for s in spheres.iter_mut() {
                s.radius = model.radius[s.species];
            }
            species_radius = model.radius;
        }
        if largest < settings.tolerance && model_settled && it > 0 {
            break;
        }
    }
    // Final residuals and uncertainties from the last accumulation.
    report.rms_residual = sigma2.sqrt();
    for (s, a) in spheres.iter_mut().zip(&accs) {
        s.voxels = a.n;
        s.contrast = if a.sip2 > 0.0 { a.sip / (model.amp * a.sip2) } else { 0.0 };
        s.residual = if a.n > 0 { (a.ss / a.n as f64).sqrt() } else { f64::INFINITY };
        let h3 = [0, 1, 2].map(|p| [a.h[p][0], a.h[p][1], a.h[p][2]]);
        s.sigma = match crate::linalg::inverse(&h3.iter().map(|r| r.to_vec()).collect::<Vec<_>>()) {
            Some(inv) if a.n > 10 => (sigma2 * (inv[0][0] + inv[1][1] + inv[2][2]) / 3.0).max(0.0).sqrt(),
            _ => f64::INFINITY,
        };
    }
    report
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Mean radius of each species (the previous value where a species has no particle).
fn mean_radii(spheres: &[Sphere], previous: [f64; 2]) -> [f64; 2] {
    let mut sum = [0.0; 2];
    let mut n = [0usize; 2];
    for s in spheres {
        sum[s.species] += s.radius;
        n[s.species] += 1;
    }
    [0, 1].map(|k| if n[k] > 0 { sum[k] / n[k] as f64 } else { previous[k] })
}

#[allow(clippy::needless_range_loop)] // index form mirrors the algebra
/// The joint Gauss–Newton step of the shared parameters [amp, offset, R_small, R_large, σ_x², σ_y²,
/// σ_z²] with every particle's own unknowns eliminated: (H_θθ − Σ H_θp H_pp⁻¹ H_pθ) Δθ =
/// −(g_θ − Σ H_θp H_pp⁻¹ g_p).
fn model_step(
    spheres: &[Sphere],
    fresh: &[(Accum, bool, bool)],
    systems: &[Option<([[f64; 4]; 4], [f64; 4])>],
    settings: &RefineSettings,
) -> Option<[f64; 7]> {
    let mut h = [[0.0f64; 7]; 7];
    let mut g = [0.0f64; 7];
    let mut count = [0usize; 2];
    for ((s, (a, _, _)), sys) in spheres.iter().zip(fresh).zip(systems) {
        let Some((hp, gp)) = sys else { continue };
        count[s.species] += 1;
        let map = [0, 1, 2 + s.species, 4, 5, 6];
        // H_pp⁻¹ H_pθ (4×6) and H_pp⁻¹ g_p by solving with each column.
        let Some(inv) = crate::linalg::inverse(&hp.iter().map(|r| r.to_vec()).collect::<Vec<_>>()) else {
            continue;
        };
        let mut hmp = a.hmp;
        if settings.radius_prior.is_none() {
            for row in hmp.iter_mut() {
                row[3] = 0.0;
            }
        }
        let x: Vec<[f64; 6]> = (0..4)
            .map(|p| {
                let mut col = [0.0; 6];
                for q in 0..6 {
                    col[q] = (0..4).map(|k| inv[p][k] * hmp[q][k]).sum();
                }
                col
            })
            .collect();
        let y: [f64; 4] = [0, 1, 2, 3].map(|p| (0..4).map(|k| inv[p][k] * gp[k]).sum());
        for p in 0..6 {
            g[map[p]] += a.gm[p] - (0..4).map(|k| hmp[p][k] * y[k]).sum::<f64>();
            for q in 0..6 {
                h[map[p]][map[q]] += a.hm[p][q] - (0..4).map(|k| hmp[p][k] * x[k][q]).sum::<f64>();
            }
        }
    }
    // Radii belong to the particles when they fit their own; a species with no particles keeps its.
    for sp in 0..2 {
        if count[sp] == 0 || settings.radius_prior.is_some() {
            let idx = 2 + sp;
            for p in 0..7 {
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
fn apply_model_step(model: &mut Model, step: Option<[f64; 7]>, settings: &RefineSettings) {
    let Some(step) = step else { return };
    let cap = |v: f64, dv: f64, rel: f64| v + dv.clamp(-rel * v.abs().max(1e-6), rel * v.abs().max(1e-6));
    model.amp = cap(model.amp, step[0], 0.2);
    model.offset += step[1].clamp(-0.1, 0.1);
    model.radius[0] = cap(model.radius[0], step[2], 0.05);
    model.radius[1] = cap(model.radius[1], step[3], 0.05);
    for a in 0..3 {
        // A variance may at most double or halve per step.
        let s2 = model.psf[a] * model.psf[a];
        let next = (s2 + step[4 + a].clamp(-0.5 * s2, s2)).max(settings.min_sigma.powi(2));
        model.psf[a] = next.sqrt();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derivatives_match_finite_differences() {
        let m = Model { radius: [1.0, 2.0], psf: [0.1, 0.4, 0.15], amp: 1.0, offset: 0.0 };
        let psf = Psf::new(&m);
        let (c, r0) = ([0.3, -0.2, 0.1], 1.0);
        let p = [1.1, 0.4, -0.5];
        let v = |c: [f64; 3]| [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let g = psf.geo(v(c), norm(v(c)), r0);
        assert!((g.u - psf.u(v(c), norm(v(c)), r0)).abs() < 1e-12);
        let h = 1e-6;
        for a in 0..3 {
            let mut cp = c;
            cp[a] += h;
            let mut cm = c;
            cm[a] -= h;
            let fd = (psf.u(v(cp), norm(v(cp)), r0) - psf.u(v(cm), norm(v(cm)), r0)) / (2.0 * h);
            assert!((fd - g.du_c[a]).abs() < 1e-5, "axis {a}: {fd} vs {}", g.du_c[a]);
        }
        let fd = (psf.u(v(c), norm(v(c)), r0 + h) - psf.u(v(c), norm(v(c)), r0 - h)) / (2.0 * h);
        assert!((fd - g.du_r).abs() < 1e-5);
        for b in 0..3 {
            let mut mp = m;
            mp.psf[b] = (m.psf[b].powi(2) + h).sqrt();
            let mut mm = m;
            mm.psf[b] = (m.psf[b].powi(2) - h).sqrt();
            let fd = (Psf::new(&mp).u(v(c), norm(v(c)), r0) - Psf::new(&mm).u(v(c), norm(v(c)), r0)) / (2.0 * h);
            assert!((fd - g.du_s[b]).abs() < 1e-4, "σ² {b}: {fd} vs {}", g.du_s[b]);
        }
    }

    #[test]
    fn isotropic_shift_is_sigma_squared_over_r() {
        // At r = R − σ²/R the isotropic model sits at half intensity.
        let m = Model { radius: [2.0, 2.0], psf: [0.3; 3], amp: 1.0, offset: 0.0 };
        let psf = Psf::new(&m);
        let r = 2.0 - 0.09 / 2.0;
        assert!(psf.u([r, 0.0, 0.0], r, 2.0).abs() < 1e-12);
        let p = Profile::gaussian();
        assert!((p.value(0.0) - 0.5).abs() < 1e-9 && (p.value(-1.0) - 0.841_344_7).abs() < 1e-6);
    }
}

#[cfg(test)]
mod converge {
    use super::*;
    use crate::geometry::VoxelSize;

    /// An image drawn with the model itself is fitted back exactly, radii included.
    #[test]
    fn recovers_its_own_model() {
        let grid = Grid::new(VoxelSize::isotropic(0.2).unwrap(), 50, 50, 50);
        let truth = Model { radius: [1.0, 2.0], psf: [0.12, 0.3, 0.15], amp: 1.0, offset: 0.0 };
        let centres = [([4.1, 5.03, 4.97], 1.05), ([6.2, 5.0, 5.1], 0.97)];
        let psf = Psf::new(&truth);
        let prof = Profile::gaussian();
        let mut img = Array3::<f32>::zeros(grid.shape());
        for ((j, k, i), v) in img.indexed_iter_mut() {
            let p = grid.to_mm([j as f64, k as f64, i as f64]);
            for (c, r0) in centres {
                let w = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                let r = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt().max(1e-9);
                *v += prof.value(psf.u(w, r, r0)) as f32;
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
                isolated: false,
            })
            .collect();
        let mut model = Model { psf: [0.12; 3], ..truth };
        let settings = RefineSettings {
            iterations: 40,
            fit_model: true,
            radius_prior: Some(0.5),
            tolerance: 1e-5,
            max_step: 0.2,
            min_sigma: 0.01,
        };
        let rep = refine(&img, &grid, &mut spheres, &mut model, &prof, &settings);
        for (s, (c, r0)) in spheres.iter().zip(centres) {
            let e = dist(s.c, c);
            assert!(e < 1e-3 && (s.radius - r0).abs() < 1e-3, "{s:?} vs {c:?} {r0}; {model:?} {rep:?}");
        }
        for a in 0..3 {
            assert!((model.psf[a] - truth.psf[a]).abs() < 2e-3, "{model:?}");
        }
    }
}
