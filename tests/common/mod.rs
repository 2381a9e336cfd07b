//! Helpers shared by integration tests.

pub mod refrender;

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
