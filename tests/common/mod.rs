//! Helpers shared by integration tests.

pub mod refrender;
pub mod refsolve;

/// A little-endian TIFF of one 8-bit page whose header claims `width` × `height` pixels in one strip
/// of `count` bytes starting at `offset`, with `compression`: the file itself is only its header.
#[allow(dead_code)] // not every test binary uses every helper
pub fn claimed_tiff(width: u32, height: u32, compression: u16, offset: u32, count: u32) -> Vec<u8> {
    let entries: [(u16, u16, u32); 8] = [
        (256, 4, width),  // ImageWidth
        (257, 4, height), // ImageLength
        (258, 3, 8),      // BitsPerSample
        (259, 3, compression as u32),
        (262, 3, 1),      // BlackIsZero
        (273, 4, offset), // StripOffsets
        (278, 4, height), // RowsPerStrip
        (279, 4, count),  // StripByteCounts
    ];
    let mut b = b"II*\0".to_vec();
    b.extend_from_slice(&8u32.to_le_bytes());
    b.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for (tag, kind, value) in entries {
        b.extend_from_slice(&tag.to_le_bytes());
        b.extend_from_slice(&kind.to_le_bytes());
        b.extend_from_slice(&1u32.to_le_bytes());
        if kind == 3 {
            b.extend_from_slice(&(value as u16).to_le_bytes());
            b.extend_from_slice(&[0, 0]);
        } else {
            b.extend_from_slice(&value.to_le_bytes());
        }
    }
    b.extend_from_slice(&0u32.to_le_bytes());
    b
}

/// The textbook scheme that fails: centred face flux f((φ_i + φ_{i+1})/2) of the quadratic flux,
/// explicit, with backward-Euler diffusion and zero-flux ends. It oscillates above cell Péclet ≈ 2 and
/// leaves [0, 1], which the tests and sweeps hold against `rims::theory::solve`.
#[allow(dead_code)] // not every test binary uses every helper
pub fn naive_centred(phi0: &[f64], sr: f64, dr: f64, dz: f64, dt: f64, steps: usize) -> Vec<f64> {
    let n = phi0.len();
    let mut phi = phi0.to_vec();
    let r = dr * dt / (dz * dz);
    for _ in 0..steps {
        let mut face = vec![0.0; n + 1];
        for i in 0..n - 1 {
            let m = 0.5 * (phi[i] + phi[i + 1]);
            face[i + 1] = -sr * m * (1.0 - m);
        }
        for i in 0..n {
            phi[i] -= dt / dz * (face[i + 1] - face[i]);
        }
        // Thomas algorithm for (I − r L) x = phi, zero-flux ends.
        let (mut c, mut d) = (vec![0.0; n], phi.clone());
        for i in 0..n {
            let diag = if i == 0 || i == n - 1 { 1.0 + r } else { 1.0 + 2.0 * r };
            let denom = diag + if i > 0 { r * c[i - 1] } else { 0.0 };
            c[i] = -r / denom;
            d[i] = (d[i] + if i > 0 { r * d[i - 1] } else { 0.0 }) / denom;
        }
        for i in (0..n - 1).rev() {
            d[i] -= c[i] * d[i + 1];
        }
        phi = d;
    }
    phi
}
