//! An independent reference solver of the segregation equation (SCIENCE.md §4), for judging
//! `rims fit` on data it did not compute.
//!
//! It shares no code with `rims` (no `rims::` import at all) and no method with `rims::theory`: a
//! semi-discrete central scheme (Kurganov–Tadmor) with minmod-limited linear reconstruction and
//! local wave speeds, explicit centred diffusion, zero flux through both end faces, third-order
//! strong-stability-preserving Runge–Kutta steps, and the cubic's amplitude A_κ found by a
//! numerical search for the maximum of φ(1 − φ)(1 − κφ) rather than from its closed form.
//! (`rims::theory::solve` uses Godunov face fluxes, MUSCL with van Leer, backward-Euler diffusion.)
#![allow(dead_code)] // every test binary that includes it uses a different part

/// The flux function F(φ), small particles' share φ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RefFlux {
    /// F = φ(1 − φ).
    Quadratic,
    /// F = A_κ φ(1 − φ)(1 − κφ), A_κ giving max F = ¼ (the quadratic's maximum).
    Cubic { kappa: f64, a: f64 },
}

impl RefFlux {
    pub fn cubic(kappa: f64) -> Self {
        let g = |p: f64| p * (1.0 - p) * (1.0 - kappa * p);
        // g is unimodal on [0, 1]: golden-section search to round-off.
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        let r = (5f64.sqrt() - 1.0) / 2.0;
        for _ in 0..200 {
            let (m1, m2) = (hi - r * (hi - lo), lo + r * (hi - lo));
            if g(m1) < g(m2) { lo = m1 } else { hi = m2 }
        }
        RefFlux::Cubic { kappa, a: 0.25 / g(0.5 * (lo + hi)) }
    }

    pub fn f(&self, p: f64) -> f64 {
        match *self {
            RefFlux::Quadratic => p * (1.0 - p),
            RefFlux::Cubic { kappa, a } => a * p * (1.0 - p) * (1.0 - kappa * p),
        }
    }

    /// Where F″ = 0 (F′ has its extremum), if anywhere: the cubic's (1 + κ)/(3κ).
    pub fn inflection(&self) -> Option<f64> {
        match *self {
            RefFlux::Quadratic => None,
            RefFlux::Cubic { kappa, .. } => (kappa > 0.0).then(|| (1.0 + kappa) / (3.0 * kappa)),
        }
    }

    pub fn df(&self, p: f64) -> f64 {
        match *self {
            RefFlux::Quadratic => 1.0 - 2.0 * p,
            RefFlux::Cubic { kappa, a } => a * (1.0 - 2.0 * (1.0 + kappa) * p + 3.0 * kappa * p * p),
        }
    }
}

/// One problem: ∂φ/∂t − ∂/∂ẑ(S_r F(φ)) = ∂/∂ẑ(D_r ∂φ/∂ẑ) on [0, height], t in cycles.
#[derive(Debug, Clone)]
pub struct RefProblem {
    pub flux: RefFlux,
    pub sr: f64,
    pub dr: f64,
    /// Ĥ = h/A.
    pub height: f64,
    pub cells: usize,
    /// Cell averages at t = 0, bottom first.
    pub start: Vec<f64>,
}

/// Large below, small on top with the interface at height·(1 − phi); the cell it cuts holds its
/// share, so the mass is phi·height exactly.
pub fn layered(cells: usize, phi: f64) -> Vec<f64> {
    let zi = (1.0 - phi) * cells as f64;
    (0..cells).map(|i| (i as f64 + 1.0 - zi).clamp(0.0, 1.0)).collect()
}

fn minmod(a: f64, b: f64) -> f64 {
    if a * b <= 0.0 {
        0.0
    } else if a.abs() < b.abs() {
        a
    } else {
        b
    }
}

impl RefProblem {
    fn dz(&self) -> f64 {
        self.height / self.cells as f64
    }

    /// dφ/dt of the semi-discrete scheme.
    fn rate(&self, phi: &[f64], out: &mut [f64]) {
        let n = phi.len();
        let dz = self.dz();
        // Limited slopes (zero in the end cells: no ghost states are needed with zero-flux ends).
        let slope: Vec<f64> = (0..n)
            .map(
                |i| if i == 0 || i + 1 == n { 0.0 } else { minmod(phi[i] - phi[i - 1], phi[i + 1] - phi[i]) },
            )
            .collect();
        // Transport flux f = −S_r F(φ) plus diffusion, through interior faces; the end faces carry none.
        let mut face = vec![0.0; n + 1];
        for j in 1..n {
            let left = phi[j - 1] + 0.5 * slope[j - 1];
            let right = phi[j] - 0.5 * slope[j];
            // The local speed is the largest |f′| between the two states: at the ends, or where
            // F′ has its extremum (the cubic's inflection, φ = (1 + κ)/(3κ)) if it lies between.
            let (lo, hi) = (left.min(right), left.max(right));
            let inner = self.flux.inflection().map_or(0.0, |p| self.flux.df(p.clamp(lo, hi)).abs());
            let speed = self.sr * self.flux.df(left).abs().max(self.flux.df(right).abs()).max(inner);
            let adv =
                -0.5 * self.sr * (self.flux.f(left) + self.flux.f(right)) - 0.5 * speed * (right - left);
            let diff = -self.dr * (phi[j] - phi[j - 1]) / dz;
            face[j] = adv + diff;
        }
        for i in 0..n {
            out[i] = -(face[i + 1] - face[i]) / dz;
        }
    }

    /// The largest stable step: advective Courant number ⅛ (where the scheme keeps φ in [0, 1] per
    /// forward-Euler stage on the reconstruction; the SSP stages keep that), diffusion number ¼.
    fn max_dt(&self) -> f64 {
        let dz = self.dz();
        let speed = (0..=1000).map(|k| self.flux.df(k as f64 / 1000.0).abs()).fold(0.0, f64::max) * self.sr;
        let adv = if speed > 0.0 { 0.125 * dz / speed } else { f64::INFINITY };
        let diff = if self.dr > 0.0 { 0.25 * dz * dz / self.dr } else { f64::INFINITY };
        adv.min(diff).min(1.0)
    }

    /// Cell averages at cycles 0, 1, …, `cycles`.
    pub fn solve(&self, cycles: u32) -> Vec<Vec<f64>> {
        let n = self.cells;
        assert_eq!(self.start.len(), n);
        let steps = (1.0 / self.max_dt()).ceil() as usize;
        let dt = 1.0 / steps as f64;
        let mut phi = self.start.clone();
        let mut out = vec![phi.clone()];
        let (mut k, mut u1, mut u2) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for _ in 0..cycles {
            for _ in 0..steps {
                // Shu–Osher SSP-RK3.
                self.rate(&phi, &mut k);
                for i in 0..n {
                    u1[i] = phi[i] + dt * k[i];
                }
                self.rate(&u1, &mut k);
                for i in 0..n {
                    u2[i] = 0.75 * phi[i] + 0.25 * (u1[i] + dt * k[i]);
                }
                self.rate(&u2, &mut k);
                for i in 0..n {
                    phi[i] = phi[i] / 3.0 + 2.0 / 3.0 * (u2[i] + dt * k[i]);
                }
            }
            out.push(phi.clone());
        }
        out
    }
}

/// Mean of consecutive groups of cells: `bins` equal bins (the cells a multiple of them).
pub fn bin(cells: &[f64], bins: usize) -> Vec<f64> {
    assert_eq!(cells.len() % bins, 0, "{} cells do not split into {bins} bins", cells.len());
    let per = cells.len() / bins;
    cells.chunks(per).map(|c| c.iter().sum::<f64>() / per as f64).collect()
}
