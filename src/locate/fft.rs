//! 3D real-to-complex FFTs for correlations: planned once per padded size, shared by every map and
//! every cycle, parallel over lines with one scratch buffer per task.

use rayon::prelude::*;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

/// Smallest n' ≥ n whose prime factors are all ≤ 7 (fast FFT sizes).
pub fn fast_len(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut r = m;
        for p in [2, 3, 5, 7] {
            while r.is_multiple_of(p) {
                r /= p;
            }
        }
        if r == 1 {
            return m;
        }
        m += 1;
    }
}

/// A planned 3D real FFT of a row-major array `(n0, n1, n2)`; the spectrum has shape `(n0, n1, n2/2+1)`.
pub struct Fft3 {
    pub dims: [usize; 3],
    half: usize,
    r2c: Arc<dyn RealToComplex<f32>>,
    c2r: Arc<dyn ComplexToReal<f32>>,
    f1: Arc<dyn Fft<f32>>,
    i1: Arc<dyn Fft<f32>>,
    f0: Arc<dyn Fft<f32>>,
    i0: Arc<dyn Fft<f32>>,
}

/// A raw pointer that may be shared across rayon tasks that touch disjoint elements.
#[derive(Clone, Copy)]
struct SharedMut(*mut Complex32);
// SAFETY: only used for strided access where each task owns a disjoint set of indices.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl Fft3 {
    pub fn new(dims: [usize; 3]) -> Self {
        let mut rp = RealFftPlanner::<f32>::new();
        let mut cp = FftPlanner::<f32>::new();
        Self {
            dims,
            half: dims[2] / 2 + 1,
            r2c: rp.plan_fft_forward(dims[2]),
            c2r: rp.plan_fft_inverse(dims[2]),
            f1: cp.plan_fft_forward(dims[1]),
            i1: cp.plan_fft_inverse(dims[1]),
            f0: cp.plan_fft_forward(dims[0]),
            i0: cp.plan_fft_inverse(dims[0]),
        }
    }

    pub fn real_len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    pub fn complex_len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.half
    }

    /// Forward transform. `input` (length `real_len`) is used as scratch and left in an unspecified state.
    pub fn forward(&self, input: &mut [f32], output: &mut [Complex32]) {
        let [_, n1, n2] = self.dims;
        let h = self.half;
        assert_eq!(input.len(), self.real_len());
        assert_eq!(output.len(), self.complex_len());
        input.par_chunks_mut(n1 * n2).zip(output.par_chunks_mut(n1 * h)).for_each(|(inp, out)| {
            let mut scratch = self.r2c.make_scratch_vec();
            for (line_in, line_out) in inp.chunks_mut(n2).zip(out.chunks_mut(h)) {
                self.r2c.process_with_scratch(line_in, line_out, &mut scratch).expect("sizes match the plan");
            }
            self.plane_axis1(out, &*self.f1);
        });
        self.axis0(output, &*self.f0);
    }

    /// Inverse transform, unnormalised (multiply by `1 / real_len()` for the true inverse).
    /// `input` is used as scratch.
    pub fn inverse(&self, input: &mut [Complex32], output: &mut [f32]) {
        let [_, n1, n2] = self.dims;
        let h = self.half;
        assert_eq!(input.len(), self.complex_len());
        assert_eq!(output.len(), self.real_len());
        self.axis0(input, &*self.i0);
        input.par_chunks_mut(n1 * h).zip(output.par_chunks_mut(n1 * n2)).for_each(|(inp, out)| {
            self.plane_axis1(inp, &*self.i1);
            let mut scratch = self.c2r.make_scratch_vec();
            for (line_in, line_out) in inp.chunks_mut(h).zip(out.chunks_mut(n2)) {
                // The DC and Nyquist bins of a real signal are real; rounding leaves tiny imaginary parts
                // that realfft would report, so drop them.
                line_in[0].im = 0.0;
                if n2 % 2 == 0 {
                    line_in[h - 1].im = 0.0;
                }
                let _ = self.c2r.process_with_scratch(line_in, line_out, &mut scratch);
            }
        });
    }

    /// Transform along axis 1 within one plane `(n1, h)`, a batch of columns at a time.
    fn plane_axis1(&self, plane: &mut [Complex32], fft: &dyn Fft<f32>) {
        let n1 = self.dims[1];
        let h = self.half;
        const BATCH: usize = 16;
        let mut buf = vec![Complex32::new(0.0, 0.0); n1 * BATCH];
        let mut scratch = vec![Complex32::new(0.0, 0.0); fft.get_inplace_scratch_len()];
        let mut k0 = 0;
        while k0 < h {
            let nb = BATCH.min(h - k0);
            for b in 0..nb {
                for r in 0..n1 {
                    buf[b * n1 + r] = plane[r * h + k0 + b];
                }
            }
            fft.process_with_scratch(&mut buf[..nb * n1], &mut scratch);
            for b in 0..nb {
                for r in 0..n1 {
                    plane[r * h + k0 + b] = buf[b * n1 + r];
                }
            }
            k0 += nb;
        }
    }

    /// Transform along axis 0, parallel over rows of axis 1.
    fn axis0(&self, data: &mut [Complex32], fft: &dyn Fft<f32>) {
        let [n0, n1, _] = self.dims;
        let h = self.half;
        let plane = n1 * h;
        let ptr = SharedMut(data.as_mut_ptr());
        (0..n1).into_par_iter().for_each(|r| {
            let p = ptr;
            let mut buf = vec![Complex32::new(0.0, 0.0); n0 * h];
            let mut scratch = vec![Complex32::new(0.0, 0.0); fft.get_inplace_scratch_len()];
            // SAFETY: task `r` touches only indices `s*plane + r*h + k`, disjoint from other tasks.
            unsafe {
                for s in 0..n0 {
                    for k in 0..h {
                        buf[k * n0 + s] = *p.0.add(s * plane + r * h + k);
                    }
                }
            }
            fft.process_with_scratch(&mut buf, &mut scratch);
            unsafe {
                for s in 0..n0 {
                    for k in 0..h {
                        *p.0.add(s * plane + r * h + k) = buf[k * n0 + s];
                    }
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_lengths_have_small_factors() {
        assert_eq!(fast_len(1), 1);
        assert_eq!(fast_len(11), 12);
        assert_eq!(fast_len(127), 128);
        assert_eq!(fast_len(221), 224);
    }

    #[test]
    fn round_trip_and_circular_convolution() {
        let dims = [6, 10, 9];
        let fft = Fft3::new(dims);
        let n = fft.real_len();
        let a: Vec<f32> = (0..n).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
        // Delta at (1, 2, 3): convolution shifts `a` by that offset.
        let mut d = vec![0.0f32; n];
        d[(dims[1] + 2) * dims[2] + 3] = 1.0;
        let mut fa = vec![Complex32::new(0.0, 0.0); fft.complex_len()];
        let mut fd = fa.clone();
        fft.forward(&mut a.clone(), &mut fa);
        fft.forward(&mut d, &mut fd);
        for (x, y) in fa.iter_mut().zip(&fd) {
            *x *= *y;
        }
        let mut out = vec![0.0f32; n];
        fft.inverse(&mut fa, &mut out);
        for s in 0..dims[0] {
            for r in 0..dims[1] {
                for c in 0..dims[2] {
                    let src = (
                        (s + dims[0] - 1) % dims[0],
                        (r + dims[1] - 2) % dims[1],
                        (c + dims[2] - 3) % dims[2],
                    );
                    let want = a[(src.0 * dims[1] + src.1) * dims[2] + src.2];
                    let got = out[(s * dims[1] + r) * dims[2] + c] / n as f32;
                    assert!((got - want).abs() < 1e-4, "{got} vs {want}");
                }
            }
        }
    }
}
