//! Sub-voxel refinement against a joint model of every particle (SCIENCE.md §2).
//!
//! Model image M(x) = b + a Σₙ I_p(x − cₙ; Rₛ(n), w). Each particle takes Gauss–Newton steps on the
//! voxels of its own edge shell, where the residual M − I includes its neighbours' model, so touching
//! spheres do not pull each other. Steps are computed for all particles from the same state (Jacobi,
//! in parallel) and capped. Between position sweeps the shared parameters — amplitude a, offset b, each
//! species' radius and the edge width w — take one joint Gauss–Newton step, so blur and partial-volume
//! effects do not bias the centres.

use crate::geometry::Grid;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use ndarray::Array3;
use rayon::prelude::*;

/// A sphere being refined: centre in mm (x, y, z) and species index (0 small, 1 large).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub c: [f64; 3],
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
}

/// Parameters shared by all particles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    pub radius: [f64; 2],
    pub edge: f64,
    pub amp: f64,
    pub offset: f64,
}

#[derive(Debug, Clone, Copy)]
pub struct RefineSettings {
    pub iterations: usize,
    /// Fit radii, edge width, amplitude and offset as well as positions.
    pub fit_model: bool,
    /// Stop when the largest step is below this (mm).
    pub tolerance: f64,
    /// Largest step per iteration (mm).
    pub max_step: f64,
    /// Smallest edge width the model fit may reach (mm).
    pub min_edge: f64,
}

/// Shell half-width in edge widths: beyond 3w the tanh profile is flat to 0.25 %.
const SHELL: f64 = 2.5;

/// The tanh profile tabulated over u = (r − R)/w ∈ [−SHELL, SHELL]: I_p and w·dI_p/dR. Linear
/// interpolation at this spacing is exact to ~1e-6, and several times faster than `tanh`.
struct Lut {
    ip: Vec<f64>,
    dip: Vec<f64>,
    scale: f64,
}

const LUT_STEPS: usize = 4096;

impl Lut {
    fn new() -> Self {
        let scale = LUT_STEPS as f64 / (2.0 * SHELL);
        let (mut ip, mut dip) = (Vec::with_capacity(LUT_STEPS + 2), Vec::with_capacity(LUT_STEPS + 2));
        for n in 0..=LUT_STEPS + 1 {
            let t = (n as f64 / scale - SHELL).tanh();
            ip.push(0.5 * (1.0 - t));
            dip.push(0.5 * (1.0 - t * t));
        }
        Self { ip, dip, scale }
    }
    /// (I_p, w·dI_p/dR) at u; beyond the table I_p is 1 or 0 and the slope 0.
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
    fn ip(&self, u: f64) -> f64 {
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
}

struct Neighbour {
    c: [f64; 3],
    radius: f64,
}

/// Per-particle accumulation over its shell.
#[derive(Default, Clone, Copy)]
struct Accum {
    g: [f64; 3],
    h: [[f64; 3]; 3],
    ss: f64,
    n: usize,
    /// Σ (I − b − a·others)·I_p and Σ I_p², for the sphere's own contrast.
    sip: f64,
    sip2: f64,
    // Shared parameters: amp, offset, radius(own species), edge.
    gm: [f64; 4],
    hm: [[f64; 4]; 4],
}

fn neighbours(
    spheres: &[Sphere],
    model: &Model,
    tree: &ImmutableKdTree<f64, 3>,
    n: usize,
) -> (Vec<Neighbour>, Vec<usize>) {
    let s = &spheres[n];
    let reach = model.radius[s.species] + model.radius[1].max(model.radius[0]) + 2.0 * SHELL * model.edge;
    let idx: Vec<usize> = tree
        .query(&s.c)
        .within::<SquaredEuclidean<f64>>(reach * reach)
        .unsorted()
        .execute()
        .into_iter()
        .map(|q| q.item as usize)
        .filter(|&m| m != n)
        .collect();
    let nb = idx
        .iter()
        .map(|&m| {
            let o = &spheres[m];
            Neighbour { c: o.c, radius: model.radius[o.species] }
        })
        .collect();
    (nb, idx)
}

/// A neighbour's reach along one row: x interval (mm) where its profile is not yet zero.
struct RowNeighbour {
    cx: f64,
    rho2: f64,
    radius: f64,
    lo: f64,
    hi: f64,
}

/// Accumulate gradient, Gauss–Newton matrix and residual of particle `s` over its edge shell, with the
/// neighbours' model included in the residual. `with_model` also accumulates the shared parameters.
fn accumulate(
    img: &Array3<f32>,
    grid: &Grid,
    s: &Sphere,
    nb: &[Neighbour],
    model: &Model,
    lut: &Lut,
    with_model: bool,
) -> Accum {
    let (ny, nz, nx) = img.dim();
    let dx = grid.voxel.dx();
    let r0 = model.radius[s.species];
    let w = model.edge;
    let inv_w = 1.0 / w;
    let (rin, rout) = ((r0 - SHELL * w).max(0.0), r0 + SHELL * w);
    let (rin2, rout2) = (rin * rin, rout * rout);
    let mut acc = Accum::default();
    let range = |lo: f64, hi: f64, n: usize| -> (usize, usize) {
        let a = lo.floor().max(0.0) as usize;
        let b = (hi.ceil() as i64).clamp(-1, n as i64 - 1);
        (a, (b + 1).max(0) as usize)
    };
    let (j0, j1) = range(grid.slice_of_y(s.c[1] - rout), grid.slice_of_y(s.c[1] + rout), ny);
    // Rows run downwards in z.
    let (k0, k1) = range(grid.row_of_z(s.c[2] + rout), grid.row_of_z(s.c[2] - rout), nz);
    let amp = model.amp;
    // Near a border part of the shell lies outside the volume. Where the tanh model and the true edge
    // profile differ, the lost half of the shell would leave the mismatch unbalanced and pull the
    // centre towards the wall; so a voxel is weighted by how far its mirror image through the edge
    // (radius 2R − r, same direction) lies inside the volume, ramping from 0 to 1 over one voxel so
    // the objective stays smooth as the centre moves.
    let ext = grid.extent();
    let ramp = 1.0 / grid.voxel.dx().max(grid.voxel.dy()).max(grid.voxel.dz());
    let near_border = (0..3).any(|a| s.c[a] - rout < 0.0 || s.c[a] + rout > ext[a]);
    let mirror_weight = |x: f64, y: f64, z: f64, r: f64| {
        let f = (2.0 * r0 - r) / r;
        let m = [s.c[0] + x * f, s.c[1] + y * f, s.c[2] + z * f];
        let inside = (0..3).map(|a| m[a].min(ext[a] - m[a])).fold(f64::INFINITY, f64::min);
        (inside * ramp + 0.5).clamp(0.0, 1.0)
    };
    let mut row_nb: Vec<RowNeighbour> = Vec::with_capacity(nb.len());
    let mut slice_nb: Vec<&Neighbour> = Vec::with_capacity(nb.len());
    for j in j0..j1 {
        let yv = grid.y_of_slice(j as f64);
        let y = yv - s.c[1];
        slice_nb.clear();
        slice_nb.extend(nb.iter().filter(|q| (yv - q.c[1]).abs() < q.radius + SHELL * w));
        for k in k0..k1 {
            let zv = grid.z_of_row(k as f64);
            let z = zv - s.c[2];
            let rho2 = y * y + z * z;
            if rho2 > rout2 {
                continue;
            }
            row_nb.clear();
            for q in &slice_nb {
                let (qy, qz) = (yv - q.c[1], zv - q.c[2]);
                let qrho2 = qy * qy + qz * qz;
                let reach = q.radius + SHELL * w;
                if qrho2 < reach * reach {
                    let h = (reach * reach - qrho2).sqrt();
                    row_nb.push(RowNeighbour {
                        cx: q.c[0],
                        rho2: qrho2,
                        radius: q.radius,
                        lo: q.c[0] - h,
                        hi: q.c[0] + h,
                    });
                }
            }
            // The shell crosses this row in one or two x intervals.
            let xo = (rout2 - rho2).sqrt();
            let xi = if rho2 < rin2 { (rin2 - rho2).sqrt() } else { 0.0 };
            let line = img.slice(ndarray::s![j, k, ..]);
            let line = line.as_slice().expect("rows are contiguous");
            for (a, b) in [(s.c[0] - xo, s.c[0] - xi), (s.c[0] + xi, s.c[0] + xo)] {
                let (i0, i1) = range(grid.col_of_x(a), grid.col_of_x(b), nx);
                for (i, &value) in line.iter().enumerate().take(i1).skip(i0) {
                    let xv = (i as f64 + 0.5) * dx;
                    let x = xv - s.c[0];
                    let r2 = x * x + rho2;
                    if r2 < rin2 || r2 > rout2 {
                        continue;
                    }
                    let r = r2.sqrt().max(1e-9);
                    let weight = if near_border { mirror_weight(x, y, z, r) } else { 1.0 };
                    if weight == 0.0 {
                        continue;
                    }
                    let u = (r - r0) * inv_w;
                    let (ip, wdip) = lut.at(u);
                    let mut m = ip;
                    for q in &row_nb {
                        if xv > q.lo && xv < q.hi {
                            let qx = xv - q.cx;
                            m += lut.ip(((qx * qx + q.rho2).sqrt() - q.radius) * inv_w);
                        }
                    }
                    let d = model.offset + amp * m - value as f64;
                    // ∂I_p/∂c = dI_p/dR · (x − c)/r.
                    let f = amp * wdip * inv_w / r;
                    let gr = [x * f, y * f, z * f];
                    for p in 0..3 {
                        acc.g[p] += weight * d * gr[p];
                        for q in p..3 {
                            acc.h[p][q] += weight * gr[p] * gr[q];
                        }
                    }
                    acc.ss += d * d;
                    acc.n += 1;
                    acc.sip += (value as f64 - model.offset - amp * (m - ip)) * ip;
                    acc.sip2 += ip * ip;
                    if with_model {
                        let dr = amp * wdip * inv_w;
                        let jm = [m, 1.0, dr, dr * u];
                        for p in 0..4 {
                            acc.gm[p] += d * jm[p];
                            for q in p..4 {
                                acc.hm[p][q] += jm[p] * jm[q];
                            }
                        }
                    }
                }
            }
        }
    }
    // Only the upper triangles were summed.
    for p in 0..3 {
        for q in 0..p {
            acc.h[p][q] = acc.h[q][p];
        }
    }
    for p in 0..4 {
        for q in 0..p {
            acc.hm[p][q] = acc.hm[q][p];
        }
    }
    acc
}

/// Solve a small system with fixed size through `linalg::solve`.
fn solve<const N: usize>(a: [[f64; N]; N], b: [f64; N]) -> Option<[f64; N]> {
    let x = crate::linalg::solve(a.iter().map(|r| r.to_vec()).collect(), b.to_vec())?;
    x.try_into().ok()
}

/// Diagonal of the inverse of a 3×3 matrix.
fn inverse_diag(h: &[[f64; 3]; 3]) -> Option<[f64; 3]> {
    let inv = crate::linalg::inverse(&h.iter().map(|r| r.to_vec()).collect::<Vec<_>>())?;
    Some([inv[0][0], inv[1][1], inv[2][2]])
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

#[allow(clippy::needless_range_loop)] // index form mirrors the algebra
/// Refine `spheres` and (optionally) the shared `model` against the normalised image.
pub fn refine(
    img: &Array3<f32>,
    grid: &Grid,
    spheres: &mut [Sphere],
    model: &mut Model,
    settings: &RefineSettings,
) -> RefineReport {
    let mut report = RefineReport { iterations: 0, rms_residual: 0.0, steps: Vec::new() };
    if spheres.is_empty() {
        return report;
    }
    let mut accs: Vec<Accum> = vec![Accum::default(); spheres.len()];
    let lut = Lut::new();
    // A particle is re-fitted while it or a neighbour still moves; the others keep their last sums.
    let mut active = vec![true; spheres.len()];
    let mut moved = vec![f64::INFINITY; spheres.len()];
    // The shared model is fitted in the first half of the iterations, then held so positions settle.
    let model_iterations = if settings.fit_model { (settings.iterations / 2).min(3) } else { 0 };
    for it in 0..settings.iterations.max(1) {
        let with_model = it < model_iterations;
        let points: Vec<[f64; 3]> = spheres.iter().map(|s| s.c).collect();
        let tree = ImmutableKdTree::<f64, 3>::new_from_slice(&points).expect("finite positions");
        let snapshot: &[Sphere] = spheres;
        let previous = &accs;
        let fresh: Vec<(Accum, bool)> = (0..snapshot.len())
            .into_par_iter()
            .map(|n| {
                let (nb, idx) = neighbours(snapshot, model, &tree, n);
                let wake = with_model || active[n] || idx.iter().any(|&m| moved[m] > settings.tolerance);
                if wake {
                    (accumulate(img, grid, &snapshot[n], &nb, model, &lut, with_model), true)
                } else {
                    (previous[n], false)
                }
            })
            .collect();
        let mut largest: f64 = 0.0;
        for (n, (s, (a, fitted))) in spheres.iter_mut().zip(&fresh).enumerate() {
            moved[n] = 0.0;
            active[n] = false;
            if !*fitted || a.n < 10 {
                continue;
            }
            // Levenberg damping keeps a step sane where the shell is cut by the border.
            let mut h = a.h;
            for (p, row) in h.iter_mut().enumerate() {
                row[p] *= 1.0 + 1e-3;
            }
            if let Some(step) = solve(h, a.g.map(|v| -v)) {
                let len = (step[0] * step[0] + step[1] * step[1] + step[2] * step[2]).sqrt();
                let scale = if len > settings.max_step { settings.max_step / len } else { 1.0 };
                for p in 0..3 {
                    s.c[p] += step[p] * scale;
                }
                moved[n] = len * scale;
                active[n] = moved[n] > settings.tolerance;
                largest = largest.max(moved[n]);
            }
        }
        accs = fresh.into_iter().map(|(a, _)| a).collect();
        report.iterations = it + 1;
        report.steps.push(largest);
        if with_model {
            update_model(spheres, &accs, model, settings.min_edge);
        }
        if largest < settings.tolerance && !with_model && it > 0 {
            break;
        }
    }
    // Final residuals and uncertainties from the last accumulation.
    let (ss, n): (f64, usize) = accs.iter().fold((0.0, 0), |(s, c), a| (s + a.ss, c + a.n));
    let sigma2 = if n > 0 { ss / n as f64 } else { 0.0 };
    report.rms_residual = sigma2.sqrt();
    for (s, a) in spheres.iter_mut().zip(&accs) {
        s.voxels = a.n;
        s.contrast = if a.sip2 > 0.0 { a.sip / (model.amp * a.sip2) } else { 0.0 };
        s.residual = if a.n > 0 { (a.ss / a.n as f64).sqrt() } else { f64::INFINITY };
        s.sigma = match inverse_diag(&a.h) {
            Some(d) if a.n > 10 => (sigma2 * (d[0] + d[1] + d[2]) / 3.0).max(0.0).sqrt(),
            _ => f64::INFINITY,
        };
    }
    report
}

#[allow(clippy::needless_range_loop)] // index form mirrors the algebra
/// One joint Gauss–Newton step for amplitude, offset, radii and edge width.
fn update_model(spheres: &[Sphere], accs: &[Accum], model: &mut Model, min_edge: f64) {
    // Unknowns: [amp, offset, R_small, R_large, w].
    let mut h = [[0.0f64; 5]; 5];
    let mut g = [0.0f64; 5];
    let mut count = [0usize; 2];
    for (s, a) in spheres.iter().zip(accs) {
        count[s.species] += 1;
        let map = [0, 1, 2 + s.species, 4];
        for p in 0..4 {
            g[map[p]] += a.gm[p];
            for q in 0..4 {
                h[map[p]][map[q]] += a.hm[p][q];
            }
        }
    }
    // A species with no particles keeps its radius.
    for (sp, &c) in count.iter().enumerate() {
        if c == 0 {
            let idx = 2 + sp;
            for p in 0..5 {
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
    if let Some(step) = solve(h, g.map(|v| -v)) {
        // Cap relative changes so one step cannot wreck the model.
        let cap = |v: f64, dv: f64, rel: f64| v + dv.clamp(-rel * v.abs().max(1e-6), rel * v.abs().max(1e-6));
        model.amp = cap(model.amp, step[0], 0.2);
        model.offset += step[1].clamp(-0.1, 0.1);
        model.radius[0] = cap(model.radius[0], step[2], 0.05);
        model.radius[1] = cap(model.radius[1], step[3], 0.05);
        model.edge = cap(model.edge, step[4], 0.3).max(min_edge);
    }
}
