//! χ² template-matching maps (SCIENCE.md §2) on a coarse copy of the normalised volume.
//!
//! For a template of diameter D and edge width w, with a support ball W of radius D/2 + margin,
//! χ²(x₀) = Σ W(x−x₀)[I(x) − I_p(x−x₀)]² = (I² ⋆ W) − 2 (I ⋆ I_p W) + (1 ⋆ I_p² W),
//! normalised by the last term. The margin is what rejects a small template inside a large sphere:
//! there the ring around the small template is particle, not liquid. Correlating a ones-mask with zero
//! padding makes the last term (and so the normalisation) right at the borders. Template spectra and
//! the image-independent term depend only on the geometry, so a `Chi2Bank` is built once and reused for
//! every cycle.

use super::fft::{Fft3, fast_len};
use ndarray::Array3;
use rayon::prelude::*;
use rustfft::num_complex::Complex32;

/// Ideal particle profile ½[1 − tanh((r − R)/w)].
#[inline]
pub fn ideal(r: f64, radius: f64, w: f64) -> f64 {
    0.5 * (1.0 - ((r - radius) / w).tanh())
}

/// Geometry of the coarse grid the maps live on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarseGrid {
    /// Block size in fine voxels along (slice, row, column).
    pub block: [usize; 3],
    /// Coarse dimensions (slice, row, column).
    pub dims: [usize; 3],
    /// Fine voxel size along (slice, row, column) in mm, i.e. (dy, dz, dx).
    pub fine_mm: [f64; 3],
}

impl CoarseGrid {
    pub fn new(fine_dims: [usize; 3], block: [usize; 3], fine_mm: [f64; 3]) -> Self {
        let dims = [0, 1, 2].map(|a| fine_dims[a].div_ceil(block[a]));
        Self { block, dims, fine_mm }
    }
    /// Coarse voxel size along (slice, row, column) in mm.
    pub fn coarse_mm(&self) -> [f64; 3] {
        [0, 1, 2].map(|a| self.block[a] as f64 * self.fine_mm[a])
    }
    /// Fine fractional index of a fractional coarse index (block centre).
    pub fn to_fine(&self, c: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| c[a] * self.block[a] as f64 + (self.block[a] as f64 - 1.0) / 2.0)
    }
}

/// Block-average a fine volume (slice, row, column) onto the coarse grid.
pub fn downsample(fine: &Array3<f32>, g: &CoarseGrid) -> Array3<f32> {
    let (ny, nz, _) = fine.dim();
    let [by, bz, bx] = g.block;
    let [cy, cz, cx] = g.dims;
    let mut out = Array3::<f32>::zeros((cy, cz, cx));
    out.axis_iter_mut(ndarray::Axis(0)).into_par_iter().enumerate().for_each(|(jc, mut plane)| {
        let mut counts = vec![0u32; cz * cx];
        let mut sums = vec![0.0f32; cz * cx];
        for j in jc * by..((jc + 1) * by).min(ny) {
            for k in 0..nz {
                let row = fine.slice(ndarray::s![j, k, ..]);
                let kc = k / bz;
                for (i, &v) in row.iter().enumerate() {
                    let n = kc * cx + i / bx;
                    sums[n] += v;
                    counts[n] += 1;
                }
            }
        }
        for (n, v) in plane.iter_mut().enumerate() {
            *v = if counts[n] > 0 { sums[n] / counts[n] as f32 } else { 0.0 };
        }
    });
    out
}

/// One template size: its spectra and its image-independent χ² term.
struct SizeBank {
    f_w: Vec<Complex32>,
    f_ipw: Vec<Complex32>,
    /// (1 ⋆ I_p² W) over the coarse region, and its full (interior) value.
    norm: Array3<f32>,
    norm_full: f32,
}

/// Planned FFTs and template spectra for a set of sphere sizes on one coarse grid.
pub struct Chi2Bank {
    pub grid: CoarseGrid,
    fft: Fft3,
    padded: [usize; 3],
    sizes: Vec<SizeBank>,
}

/// A template specification in mm.
#[derive(Debug, Clone, Copy)]
pub struct TemplateSpec {
    pub radius: f64,
    pub edge: f64,
    /// Support radius of the weight ball W (radius + margin).
    pub support: f64,
}

impl Chi2Bank {
    pub fn new(grid: CoarseGrid, specs: &[TemplateSpec]) -> Self {
        let cmm = grid.coarse_mm();
        let reach = specs.iter().map(|s| s.support).fold(0.0, f64::max);
        let padded = [0, 1, 2].map(|a| fast_len(grid.dims[a] + (reach / cmm[a]).ceil() as usize + 2));
        let fft = Fft3::new(padded);
        let mut mask = vec![0.0f32; fft.real_len()];
        fill_region(&mut mask, padded, grid.dims, &|_| 1.0);
        let mut f_mask = vec![Complex32::new(0.0, 0.0); fft.complex_len()];
        fft.forward(&mut mask, &mut f_mask);
        let sizes = specs
            .iter()
            .map(|spec| {
                let (w, ipw, ip2w) = templates(&grid, padded, spec);
                let spectrum = |mut t: Vec<f32>| {
                    let mut f = vec![Complex32::new(0.0, 0.0); fft.complex_len()];
                    fft.forward(&mut t, &mut f);
                    f
                };
                let norm_full: f32 = ip2w.iter().sum();
                let f_ip2w = spectrum(ip2w);
                let norm = correlate(&fft, &f_mask, &f_ip2w, padded, grid.dims);
                SizeBank { f_w: spectrum(w), f_ipw: spectrum(ipw), norm, norm_full }
            })
            .collect();
        Self { grid, fft, padded, sizes }
    }

    /// Normalised χ̃² map per size for a coarse normalised image (particle ≈ 1, liquid ≈ 0). Voxels whose
    /// template lies mostly outside the volume get +∞.
    pub fn maps(&self, coarse: &Array3<f32>) -> Vec<Array3<f32>> {
        let dims = self.grid.dims;
        let src = coarse.as_slice().expect("standard layout");
        let spectrum = |value: &(dyn Fn(usize) -> f32 + Sync)| {
            let mut buf = vec![0.0f32; self.fft.real_len()];
            fill_region(&mut buf, self.padded, dims, value);
            let mut f = vec![Complex32::new(0.0, 0.0); self.fft.complex_len()];
            self.fft.forward(&mut buf, &mut f);
            f
        };
        // One image spectrum alive at a time keeps the peak memory down.
        let f_i2 = spectrum(&|n| src[n] * src[n]);
        let mut out: Vec<Array3<f32>> =
            self.sizes.iter().map(|s| correlate(&self.fft, &f_i2, &s.f_w, self.padded, dims)).collect();
        drop(f_i2);
        let f_i = spectrum(&|n| src[n]);
        for (o, s) in out.iter_mut().zip(&self.sizes) {
            let b = correlate(&self.fft, &f_i, &s.f_ipw, self.padded, dims);
            ndarray::Zip::from(o).and(&b).and(&s.norm).par_for_each(|o, &b, &c| {
                *o = if c > 0.6 * s.norm_full { ((*o - 2.0 * b + c) / c).max(0.0) } else { f32::INFINITY };
            });
        }
        out
    }
}

/// Write `value(n)` (n = flat index in the coarse region) into the corner of a padded buffer.
fn fill_region(buf: &mut [f32], padded: [usize; 3], dims: [usize; 3], value: &(dyn Fn(usize) -> f32 + Sync)) {
    buf.par_chunks_mut(padded[1] * padded[2]).enumerate().take(dims[0]).for_each(|(j, plane)| {
        for k in 0..dims[1] {
            for i in 0..dims[2] {
                plane[k * padded[2] + i] = value((j * dims[1] + k) * dims[2] + i);
            }
        }
    });
}

/// Inverse transform of a product of spectra, cropped to the coarse region and normalised.
fn correlate(
    fft: &Fft3,
    fa: &[Complex32],
    fb: &[Complex32],
    padded: [usize; 3],
    dims: [usize; 3],
) -> Array3<f32> {
    let mut prod: Vec<Complex32> = fa.par_iter().zip(fb).map(|(a, b)| a * b).collect();
    let mut real = vec![0.0f32; fft.real_len()];
    fft.inverse(&mut prod, &mut real);
    let scale = 1.0 / fft.real_len() as f32;
    let mut out = Array3::<f32>::zeros((dims[0], dims[1], dims[2]));
    out.axis_iter_mut(ndarray::Axis(0)).into_par_iter().enumerate().for_each(|(j, mut plane)| {
        for ((k, i), v) in plane.indexed_iter_mut() {
            *v = real[(j * padded[1] + k) * padded[2] + i] * scale;
        }
    });
    out
}

/// The three template arrays W, I_p W, I_p² W, centred at index 0 (wrapped), block-averaged over the
/// fine voxels of each coarse voxel so they match the block-averaged image.
fn templates(g: &CoarseGrid, padded: [usize; 3], spec: &TemplateSpec) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let n = padded.iter().product();
    let (mut w, mut ipw, mut ip2w) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
    let cmm = g.coarse_mm();
    let reach = [0, 1, 2].map(|a| (spec.support / cmm[a]).ceil() as i64 + 1);
    let sub = |a: usize, c: i64| -> Vec<f64> {
        let b = g.block[a];
        (0..b)
            .map(|s| {
                (c * b as i64) as f64 * g.fine_mm[a] + (s as f64 - (b as f64 - 1.0) / 2.0) * g.fine_mm[a]
            })
            .collect()
    };
    for a in -reach[0]..=reach[0] {
        let ya = sub(0, a);
        for b in -reach[1]..=reach[1] {
            let zb = sub(1, b);
            for c in -reach[2]..=reach[2] {
                let xc = sub(2, c);
                let (mut sw, mut sp, mut sp2, mut cnt) = (0.0, 0.0, 0.0, 0.0);
                for y in &ya {
                    for z in &zb {
                        for x in &xc {
                            let r = (x * x + y * y + z * z).sqrt();
                            let inside = if r <= spec.support { 1.0 } else { 0.0 };
                            let ip = ideal(r, spec.radius, spec.edge);
                            sw += inside;
                            sp += inside * ip;
                            sp2 += inside * ip * ip;
                            cnt += 1.0;
                        }
                    }
                }
                if sw == 0.0 {
                    continue;
                }
                let idx = |v: i64, p: usize| (v.rem_euclid(p as i64)) as usize;
                let flat =
                    (idx(a, padded[0]) * padded[1] + idx(b, padded[1])) * padded[2] + idx(c, padded[2]);
                w[flat] = (sw / cnt) as f32;
                ipw[flat] = (sp / cnt) as f32;
                ip2w[flat] = (sp2 / cnt) as f32;
            }
        }
    }
    (w, ipw, ip2w)
}
