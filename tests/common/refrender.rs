//! An independent reference renderer for judging the locator on scans it did not draw.
//!
//! It shares no code with `rims` (no `rims::` import at all): its own packing (random placement and
//! pairwise push-apart, so overlaps of a few % of d_s remain), its own occupancy (a union of spheres
//! sampled on a sub-voxel lattice, or a point-sampled linear ramp), its own separable anisotropic
//! Gaussian point-spread function, illumination falling across x, streaks along the beam and Gaussian
//! noise. Arrays are (slice y, row z from the top, column x), as the stack files are.
#![allow(dead_code)] // every test binary that includes it uses a different part

use ndarray::{Array3, Axis};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// How a sphere's boundary is drawn before the PSF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EdgeFamily {
    /// Exact-ish partial volume: the share of an n×n×n sub-voxel lattice inside the union of spheres.
    PartialVolume { sub: usize },
    /// A linear ramp of this full width (mm) across the surface, sampled at voxel centres; union by max.
    Ramp { width: f64 },
}

#[derive(Debug, Clone, PartialEq)]
pub struct RefScene {
    pub box_mm: [f64; 3],
    pub voxel: [f64; 3],
    pub diameters: [f64; 2],
    /// Small spheres' share of the solid volume.
    pub phi: f64,
    /// Relative standard deviation of each species' diameters.
    pub spread: f64,
    /// Target solid fraction of the packing.
    pub fraction: f64,
    pub edge: EdgeFamily,
    /// PSF standard deviations (mm) along x, y (the sheet) and z.
    pub psf: [f64; 3],
    /// Light lost across the box along x (0.35 = the far side gets 65 %).
    pub falloff: f64,
    /// Relative standard deviation of the per-line stripe factors along the beam (x).
    pub streaks: f64,
    /// Noise standard deviation as a share of the liquid–particle contrast.
    pub noise: f64,
    /// Grey levels of liquid and particle (dark particles by default).
    pub liquid: f64,
    pub particle: f64,
    pub seed: u64,
}

impl RefScene {
    /// The paper-scale scan of the imaging-model issue: 51 × 37 × 87 mm, 4/8 mm spheres, 0.2 mm voxels,
    /// 0.6 mm sheet, 0.7-voxel optics blur, 35 % light falloff, streaks, 6 % noise, linear one-voxel edge.
    pub fn paper() -> Self {
        Self {
            box_mm: [51.0, 37.0, 87.0],
            voxel: [0.2, 0.2, 0.2],
            diameters: [4.0, 8.0],
            phi: 0.5,
            spread: 0.0,
            fraction: 0.55,
            edge: EdgeFamily::Ramp { width: 0.2 },
            psf: [0.14, 0.6, 0.14],
            falloff: 0.35,
            streaks: 0.03,
            noise: 0.06,
            liquid: 200.0,
            particle: 30.0,
            seed: 1,
        }
    }

    /// A small scene for tests: 24 × 20 × 24 mm, 2/4 mm spheres, 0.2 mm voxels, no effects.
    pub fn small() -> Self {
        Self {
            box_mm: [24.0, 20.0, 24.0],
            voxel: [0.2, 0.2, 0.2],
            diameters: [2.0, 4.0],
            phi: 0.5,
            spread: 0.0,
            fraction: 0.5,
            edge: EdgeFamily::PartialVolume { sub: 4 },
            psf: [0.0, 0.0, 0.0],
            falloff: 0.0,
            streaks: 0.0,
            noise: 0.0,
            liquid: 200.0,
            particle: 30.0,
            seed: 1,
        }
    }

    pub fn dims(&self) -> [usize; 3] {
        // (nx, ny, nz)
        [0, 1, 2].map(|a| (self.box_mm[a] / self.voxel[a]).round() as usize)
    }
}

/// One drawn sphere: centre (mm), diameter (mm), species (0 small, 1 large).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ball {
    pub c: [f64; 3],
    pub d: f64,
    pub species: usize,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller: no distribution crate needed.
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A layered packing (large at the bottom): spheres dropped at random in their layer, then pushed
/// apart pairwise and kept inside the walls for a fixed number of sweeps.
pub fn pack(s: &RefScene) -> Vec<Ball> {
    let mut rng = ChaCha8Rng::seed_from_u64(s.seed ^ 0x5eed_0f_ba11);
    let [lx, ly, lz] = s.box_mm;
    let vol = |d: f64| std::f64::consts::PI / 6.0 * d * d * d;
    let solid = s.fraction * lx * ly * lz;
    let n_small =
        if s.phi > 0.0 { (s.phi * solid / vol(s.diameters[0])).round().max(1.0) as usize } else { 0 };
    let n_large =
        if s.phi < 1.0 { ((1.0 - s.phi) * solid / vol(s.diameters[1])).round().max(1.0) as usize } else { 0 };
    let h_large = lz * (1.0 - s.phi);
    let mut balls = Vec::with_capacity(n_small + n_large);
    for (species, n, z0, z1) in [(1usize, n_large, 0.0, h_large), (0, n_small, h_large, lz)] {
        for _ in 0..n {
            let d = s.diameters[species] * (1.0 + s.spread * gauss(&mut rng)).max(0.5);
            let r = 0.5 * d;
            let lo = [r, r, (z0).max(r)];
            let hi = [lx - r, ly - r, (z1).min(lz - r).max(lo[2])];
            let c = [0, 1, 2].map(|a| lo[a] + rng.random::<f64>() * (hi[a] - lo[a]).max(0.0));
            balls.push(Ball { c, d, species });
        }
    }
    // Push apart: Jacobi sweeps over a cell list, each overlapping pair moved apart by half the overlap.
    let cell = s.diameters[1] * 1.6;
    let nc = [lx, ly, lz].map(|l| ((l / cell).ceil() as usize).max(1));
    for sweep in 0..400 {
        let mut cells: Vec<Vec<usize>> = vec![Vec::new(); nc[0] * nc[1] * nc[2]];
        let key = |c: [f64; 3]| {
            let k = [0, 1, 2].map(|a| ((c[a] / cell).floor().max(0.0) as usize).min(nc[a] - 1));
            (k, k[0] + nc[0] * (k[1] + nc[1] * k[2]))
        };
        for (n, b) in balls.iter().enumerate() {
            cells[key(b.c).1].push(n);
        }
        let moves: Vec<[f64; 3]> = (0..balls.len())
            .into_par_iter()
            .map(|n| {
                let b = balls[n];
                let (k, _) = key(b.c);
                let mut m = [0.0; 3];
                for a in k[0].saturating_sub(1)..=(k[0] + 1).min(nc[0] - 1) {
                    for bb in k[1].saturating_sub(1)..=(k[1] + 1).min(nc[1] - 1) {
                        for c in k[2].saturating_sub(1)..=(k[2] + 1).min(nc[2] - 1) {
                            for &o in &cells[a + nc[0] * (bb + nc[1] * c)] {
                                if o == n {
                                    continue;
                                }
                                let q = balls[o];
                                let dv = [0, 1, 2].map(|i| b.c[i] - q.c[i]);
                                let dist = (dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]).sqrt().max(1e-9);
                                let overlap = 0.5 * (b.d + q.d) - dist;
                                if overlap > 0.0 {
                                    for i in 0..3 {
                                        m[i] += 0.5 * overlap * dv[i] / dist;
                                    }
                                }
                            }
                        }
                    }
                }
                m
            })
            .collect();
        let mut worst: f64 = 0.0;
        for (b, m) in balls.iter_mut().zip(&moves) {
            let r = 0.5 * b.d;
            for a in 0..3 {
                // A small random kick early on breaks up jammed clusters.
                let kick = if sweep < 100 { 0.02 * r * (rng.random::<f64>() - 0.5) } else { 0.0 };
                b.c[a] = (b.c[a] + m[a] + kick).clamp(r, s.box_mm[a] - r);
                worst = worst.max(m[a].abs());
            }
        }
        if worst < 1e-4 * s.diameters[0] {
            break;
        }
    }
    balls
}

/// Occupancy in [0, 1] per voxel (before the PSF): 1 inside the union of balls.
pub fn occupancy(s: &RefScene, balls: &[Ball]) -> Array3<f32> {
    let [nx, ny, nz] = s.dims();
    let [dx, dy, dz] = s.voxel;
    // Voxel centre (mm) of column i, slice j, row k (row 0 at the top).
    let centre = move |i: usize, j: usize, k: usize| {
        [(i as f64 + 0.5) * dx, (j as f64 + 0.5) * dy, (nz as f64 - k as f64 - 0.5) * dz]
    };
    // Balls touching each slice, so slices can be drawn in parallel.
    let mut by_slice: Vec<Vec<usize>> = vec![Vec::new(); ny];
    let reach = |b: &Ball| {
        0.5 * b.d
            + match s.edge {
                EdgeFamily::Ramp { width } => width,
                EdgeFamily::PartialVolume { .. } => 0.0,
            }
            + dx.max(dy).max(dz)
    };
    for (n, b) in balls.iter().enumerate() {
        let r = reach(b);
        let j0 = ((b.c[1] - r) / dy).floor().max(0.0) as usize;
        let j1 = (((b.c[1] + r) / dy).ceil() as usize).min(ny);
        for list in by_slice.iter_mut().take(j1).skip(j0) {
            list.push(n);
        }
    }
    let mut occ = Array3::<f32>::zeros((ny, nz, nx));
    occ.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(j, mut slice)| {
        let half_diag = 0.5 * (dx * dx + dy * dy + dz * dz).sqrt();
        match s.edge {
            EdgeFamily::Ramp { width } => {
                for &n in &by_slice[j] {
                    let b = balls[n];
                    let r = 0.5 * b.d;
                    let (k0, k1, i0, i1) = bounds(b.c, r + width, nx, nz, dx, dz);
                    for k in k0..k1 {
                        for i in i0..i1 {
                            let p = centre(i, j, k);
                            let d = dist(p, b.c);
                            let v = (0.5 - (d - r) / width).clamp(0.0, 1.0) as f32;
                            let cell = &mut slice[[k, i]];
                            *cell = cell.max(v);
                        }
                    }
                }
            }
            EdgeFamily::PartialVolume { sub } => {
                let sub = sub.clamp(1, 5);
                let full: u128 =
                    if sub * sub * sub == 128 { u128::MAX } else { (1u128 << (sub * sub * sub)) - 1 };
                let mut masks = vec![0u128; nz * nx];
                for &n in &by_slice[j] {
                    let b = balls[n];
                    let r = 0.5 * b.d;
                    let (k0, k1, i0, i1) = bounds(b.c, r, nx, nz, dx, dz);
                    for k in k0..k1 {
                        for i in i0..i1 {
                            let p = centre(i, j, k);
                            let d = dist(p, b.c);
                            let m = &mut masks[k * nx + i];
                            if *m == full || d - half_diag > r {
                                continue;
                            }
                            if d + half_diag < r {
                                *m = full;
                                continue;
                            }
                            let mut bit = 0;
                            for a in 0..sub {
                                for bb in 0..sub {
                                    for c in 0..sub {
                                        let f = |t: usize| (t as f64 + 0.5) / sub as f64 - 0.5;
                                        let q = [p[0] + f(a) * dx, p[1] + f(bb) * dy, p[2] + f(c) * dz];
                                        if dist(q, b.c) < r {
                                            *m |= 1u128 << bit;
                                        }
                                        bit += 1;
                                    }
                                }
                            }
                        }
                    }
                }
                let total = (sub * sub * sub) as f32;
                for ((k, i), v) in slice.indexed_iter_mut() {
                    *v = masks[k * nx + i].count_ones() as f32 / total;
                }
            }
        }
    });
    occ
}

fn bounds(c: [f64; 3], r: f64, nx: usize, nz: usize, dx: f64, dz: f64) -> (usize, usize, usize, usize) {
    let top = nz as f64 * dz;
    let k0 = ((top - c[2] - r) / dz).floor().max(0.0) as usize;
    let k1 = (((top - c[2] + r) / dz).ceil() as usize + 1).min(nz);
    let i0 = ((c[0] - r) / dx).floor().max(0.0) as usize;
    let i1 = (((c[0] + r) / dx).ceil() as usize + 1).min(nx);
    (k0, k1, i0, i1)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Separable Gaussian blur of `a` along `axis` with standard deviation `sigma` voxels; mirror borders.
fn blur_axis(a: &mut Array3<f32>, axis: usize, sigma: f64) {
    if sigma <= 0.0 {
        return;
    }
    let half = (4.0 * sigma).ceil() as isize;
    let mut k: Vec<f64> =
        (-half..=half).map(|t| (-(t as f64).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    let n = a.len_of(Axis(axis)) as isize;
    let reflect = |t: isize| -> usize {
        let mut t = t;
        while t < 0 || t >= n {
            t = if t < 0 { -t - 1 } else { 2 * n - t - 1 };
        }
        t as usize
    };
    let mut lanes: Vec<_> = a.lanes_mut(Axis(axis)).into_iter().collect();
    lanes.par_iter_mut().for_each(|lane| {
        let src: Vec<f32> = lane.iter().copied().collect();
        for (t, v) in lane.iter_mut().enumerate() {
            let mut acc = 0.0f64;
            for (o, w) in k.iter().enumerate() {
                acc += w * src[reflect(t as isize + o as isize - half)] as f64;
            }
            *v = acc as f32;
        }
    });
}

/// Render the scan: grey levels (f32, not yet quantised), and the balls drawn.
pub fn render(s: &RefScene) -> (Array3<f32>, Vec<Ball>) {
    let balls = pack(s);
    let mut img = occupancy(s, &balls);
    // Array axes: 0 = y (slices), 1 = z (rows), 2 = x (columns).
    blur_axis(&mut img, 2, s.psf[0] / s.voxel[0]);
    blur_axis(&mut img, 0, s.psf[1] / s.voxel[1]);
    blur_axis(&mut img, 1, s.psf[2] / s.voxel[2]);
    let [nx, ny, nz] = s.dims();
    let mut rng = ChaCha8Rng::seed_from_u64(s.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 7);
    let stripes: Vec<f64> = (0..ny * nz).map(|_| 1.0 + s.streaks * gauss(&mut rng)).collect();
    let contrast = s.liquid - s.particle;
    // One noise stream per slice, so the result does not depend on rayon's splits.
    img.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(j, mut slice)| {
        let mut r = ChaCha8Rng::seed_from_u64(s.seed ^ (j as u64 + 1).wrapping_mul(0x2545_f491_4f6c_dd1d));
        for ((k, i), v) in slice.indexed_iter_mut() {
            let light = (1.0 - s.falloff * (i as f64 + 0.5) / nx as f64) * stripes[j * nz + k];
            // The light falls on what fluoresces: the liquid around dark particles, bright
            // particles themselves (a bright scan is not a dark one inverted).
            let lit = if s.particle <= s.liquid {
                s.particle + contrast * light * (1.0 - *v as f64)
            } else {
                s.liquid + (s.particle - s.liquid) * light * *v as f64
            };
            let value = lit + s.noise * contrast * gauss(&mut r);
            *v = value as f32;
        }
    });
    (img, balls)
}
