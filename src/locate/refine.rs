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
const SHELL: f64 = 3.0;

#[inline]
fn profile(r: f64, radius: f64, w: f64) -> (f64, f64) {
    let t = ((r - radius) / w).tanh();
    // I_p and dI_p/dR (= −dI_p/dr).
    (0.5 * (1.0 - t), 0.5 * (1.0 - t * t) / w)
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
    // Shared parameters: amp, offset, radius(own species), edge.
    gm: [f64; 4],
    hm: [[f64; 4]; 4],
}

fn neighbours(spheres: &[Sphere], model: &Model, tree: &ImmutableKdTree<f64, 3>, n: usize) -> Vec<Neighbour> {
    let s = &spheres[n];
    let reach = model.radius[s.species] + model.radius[1].max(model.radius[0]) + 2.0 * SHELL * model.edge;
    tree.query(&s.c)
        .within::<SquaredEuclidean<f64>>(reach * reach)
        .unsorted()
        .execute()
        .into_iter()
        .filter(|q| q.item as usize != n)
        .map(|q| {
            let o = &spheres[q.item as usize];
            Neighbour { c: o.c, radius: model.radius[o.species] }
        })
        .collect()
}

/// Accumulate gradient, Gauss–Newton matrix and residual of particle `n` over its edge shell.
fn accumulate(img: &Array3<f32>, grid: &Grid, s: &Sphere, nb: &[Neighbour], model: &Model) -> Accum {
    let (ny, nz, nx) = img.dim();
    let [dx, dy, dz] = grid.voxel.xyz();
    let r0 = model.radius[s.species];
    let w = model.edge;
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
    let mut row_nb: Vec<&Neighbour> = Vec::with_capacity(nb.len());
    for j in j0..j1 {
        let y = grid.y_of_slice(j as f64) - s.c[1];
        for k in k0..k1 {
            let z = grid.z_of_row(k as f64) - s.c[2];
            let rho2 = y * y + z * z;
            if rho2 > rout2 {
                continue;
            }
            // Neighbours whose shell reaches this row at all.
            row_nb.clear();
            for q in nb {
                let qy = grid.y_of_slice(j as f64) - q.c[1];
                let qz = grid.z_of_row(k as f64) - q.c[2];
                let reach = q.radius + SHELL * w;
                if qy * qy + qz * qz < reach * reach {
                    row_nb.push(q);
                }
            }
            // The shell crosses this row in one or two x intervals.
            let xo = (rout2 - rho2).sqrt();
            let xi = if rho2 < rin2 { (rin2 - rho2).sqrt() } else { 0.0 };
            let intervals = [(s.c[0] - xo, s.c[0] - xi), (s.c[0] + xi, s.c[0] + xo)];
            let line = img.slice(ndarray::s![j, k, ..]);
            for (a, b) in intervals {
                let (i0, i1) = range(grid.col_of_x(a), grid.col_of_x(b), nx);
                for i in i0..i1 {
                    let xv = grid.x_of_col(i as f64);
                    let x = xv - s.c[0];
                    let r2 = x * x + rho2;
                    if r2 < rin2 || r2 > rout2 {
                        continue;
                    }
                    let r = r2.sqrt().max(1e-9);
                    let (ip, dip) = profile(r, r0, w);
                    let mut m = ip;
                    for q in &row_nb {
                        let qx = xv - q.c[0];
                        let qy = grid.y_of_slice(j as f64) - q.c[1];
                        let qz = grid.z_of_row(k as f64) - q.c[2];
                        let qr2 = qx * qx + qy * qy + qz * qz;
                        let reach = q.radius + SHELL * w;
                        if qr2 < reach * reach {
                            m += profile(qr2.sqrt(), q.radius, w).0;
                        }
                    }
                    let d = model.offset + model.amp * m - line[i] as f64;
                    // ∂I_p/∂c = dI_p/dR · (x − c)/r.
                    let gr = [x / r * dip * model.amp, y / r * dip * model.amp, z / r * dip * model.amp];
                    for p in 0..3 {
                        acc.g[p] += d * gr[p];
                        for q in 0..3 {
                            acc.h[p][q] += gr[p] * gr[q];
                        }
                    }
                    acc.ss += d * d;
                    acc.n += 1;
                    let u = (r - r0) / w;
                    let jm = [m, 1.0, model.amp * dip, model.amp * dip * u];
                    for p in 0..4 {
                        acc.gm[p] += d * jm[p];
                        for q in 0..4 {
                            acc.hm[p][q] += jm[p] * jm[q];
                        }
                    }
                }
            }
        }
    }
    let _ = (dx, dy, dz);
    acc
}

/// Solve a small symmetric positive system by Gaussian elimination with partial pivoting.
fn solve<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    for col in 0..N {
        let piv = (col..N).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[piv][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        for row in col + 1..N {
            let f = a[row][col] / a[col][col];
            for c in col..N {
                a[row][c] -= f * a[col][c];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; N];
    for row in (0..N).rev() {
        let mut s = b[row];
        for c in row + 1..N {
            s -= a[row][c] * x[c];
        }
        x[row] = s / a[row][row];
    }
    Some(x)
}

/// Diagonal of the inverse of a 3×3 symmetric matrix.
fn inverse_diag(h: &[[f64; 3]; 3]) -> Option<[f64; 3]> {
    let mut out = [0.0; 3];
    for (p, o) in out.iter_mut().enumerate() {
        let mut e = [0.0; 3];
        e[p] = 1.0;
        *o = solve(*h, e)?[p];
    }
    Some(out)
}

/// What refinement did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineReport {
    pub iterations: usize,
    /// Largest position step of the last iteration (mm).
    pub last_step: f64,
    /// RMS residual over all shell voxels, in contrast units.
    pub rms_residual: f64,
}

/// Refine `spheres` and (optionally) the shared `model` against the normalised image.
pub fn refine(
    img: &Array3<f32>,
    grid: &Grid,
    spheres: &mut [Sphere],
    model: &mut Model,
    settings: &RefineSettings,
) -> RefineReport {
    let mut report = RefineReport { iterations: 0, last_step: 0.0, rms_residual: 0.0 };
    if spheres.is_empty() {
        return report;
    }
    let mut accs: Vec<Accum> = Vec::new();
    for it in 0..settings.iterations.max(1) {
        let points: Vec<[f64; 3]> = spheres.iter().map(|s| s.c).collect();
        let tree = ImmutableKdTree::<f64, 3>::new_from_slice(&points).expect("finite positions");
        let snapshot: &[Sphere] = spheres;
        accs = (0..snapshot.len())
            .into_par_iter()
            .map(|n| {
                let nb = neighbours(snapshot, model, &tree, n);
                accumulate(img, grid, &snapshot[n], &nb, model)
            })
            .collect();
        let mut largest: f64 = 0.0;
        for (s, a) in spheres.iter_mut().zip(&accs) {
            if a.n < 10 {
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
                largest = largest.max(len * scale);
            }
        }
        report.iterations = it + 1;
        report.last_step = largest;
        if settings.fit_model && it + 1 < settings.iterations {
            update_model(spheres, &accs, model, settings.min_edge);
        }
        if largest < settings.tolerance && it > 0 {
            break;
        }
    }
    // Final residuals and uncertainties from the last accumulation.
    let (ss, n): (f64, usize) = accs.iter().fold((0.0, 0), |(s, c), a| (s + a.ss, c + a.n));
    let sigma2 = if n > 0 { ss / n as f64 } else { 0.0 };
    report.rms_residual = sigma2.sqrt();
    for (s, a) in spheres.iter_mut().zip(&accs) {
        s.voxels = a.n;
        s.residual = if a.n > 0 { (a.ss / a.n as f64).sqrt() } else { f64::INFINITY };
        s.sigma = match inverse_diag(&a.h) {
            Some(d) if a.n > 10 => (sigma2 * (d[0] + d[1] + d[2]) / 3.0).max(0.0).sqrt(),
            _ => f64::INFINITY,
        };
    }
    report
}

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
