//! The segregation equation ∂φ/∂t − ∂(S_r F(φ))/∂ẑ = ∂(D_r ∂φ/∂ẑ)/∂ẑ on 0 ≤ ẑ ≤ Ĥ with no flux
//! through floor and top (SCIENCE.md §4), t in cycles.
//!
//! Conservative finite volumes. The basic step is split: an explicit advective update with the
//! Godunov face flux of f = −S_r F (exact for the non-convex cubic, whose f has a single minimum at
//! φ*), optionally on MUSCL-reconstructed face states (second order in space), then backward-Euler
//! diffusion (a tridiagonal M-matrix). Both boundary faces carry zero flux in both parts, so mass is
//! conserved to round-off; a monotone advective step under the CFL limit and an M-matrix solve keep
//! φ in [0, 1]. Forward-then-backward Euler means the discrete steady state is exactly that of the
//! semi-discrete scheme, free of time-step error. The second-order scheme averages two such steps
//! (Heun/SSP-RK2): second order in time for advection, first order for the diffusive part.

use crate::theory::flux::{Flux, FluxError};
use indicatif::ProgressBar;

/// Spatial order of the advective flux.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Order {
    /// Piecewise-constant states: monotone, first order, CFL ≤ 1.
    #[default]
    First,
    /// MUSCL with a slope limiter: TVD, second order where smooth, CFL ≤ ½.
    Second(Limiter),
}

/// Slope limiter for [`Order::Second`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Limiter {
    #[default]
    Minmod,
    VanLeer,
}

impl Limiter {
    #[inline]
    fn slope(&self, left: f64, right: f64) -> f64 {
        if left * right <= 0.0 {
            return 0.0;
        }
        match self {
            Limiter::Minmod => {
                if left.abs() < right.abs() {
                    left
                } else {
                    right
                }
            }
            Limiter::VanLeer => 2.0 * left * right / (left + right),
        }
    }
}

/// Where the solve starts.
#[derive(Debug, Clone, PartialEq)]
pub enum Initial {
    /// The experiment's start: large below, small on top, interface at Ĥ(1 − Φ); the cell the
    /// interface cuts holds its exact average, so the mass is exactly Φ Ĥ.
    Layered { phi: f64 },
    /// Fully mixed at Φ everywhere.
    Mixed { phi: f64 },
    /// Any profile of cell averages over equal-height cells spanning [0, Ĥ], bottom first; it is
    /// remapped conservatively onto the solver's cells. NaN marks a gap and is an error.
    Profile(Vec<f64>),
}

/// Raw parameters, checked once by [`SolveParams::validate`].
#[derive(Debug, Clone, PartialEq)]
pub struct SolveParams {
    pub flux: Flux,
    /// Segregation coefficient S_r = qT/A (≥ 0).
    pub sr: f64,
    /// Diffusive remixing coefficient D_r = DT/A² (≥ 0).
    pub dr: f64,
    /// Domain height Ĥ = h/A in ẑ units (> 0).
    pub height: f64,
    /// Number of cells (≥ 2).
    pub cells: usize,
    pub initial: Initial,
    /// Snapshots at every whole cycle 0..=cycles.
    pub cycles: u32,
    pub order: Order,
    /// Advective Courant number; `None` takes 0.9 (first order) or 0.45 (second order).
    pub cfl: Option<f64>,
    /// Upper bound on the time step in cycles (always ≤ 1).
    pub max_dt: Option<f64>,
}

impl SolveParams {
    /// Parameters with the defaults: 200 cells, second order (MUSCL, van Leer), layered start.
    /// (First order adds a numerical diffusion ≈ ½ S_r A_κ Δẑ, which at the paper's coefficients and
    /// 200 cells is about a fifth of D_r.)
    pub fn new(flux: Flux, sr: f64, dr: f64, height: f64, phi: f64, cycles: u32) -> Self {
        Self {
            flux,
            sr,
            dr,
            height,
            cells: 200,
            initial: Initial::Layered { phi },
            cycles,
            order: Order::Second(Limiter::VanLeer),
            cfl: None,
            max_dt: None,
        }
    }

    /// Check every parameter, naming the one at fault.
    pub fn validate(self) -> Result<SolveSettings, SolveError> {
        if let Flux::Cubic { kappa, .. } = self.flux
            && !(kappa.is_finite() && (0.0..1.0).contains(&kappa))
        {
            return Err(SolveError::Flux(FluxError::Kappa(kappa)));
        }
        let coef = |name: &'static str, value: f64| {
            if value.is_finite() && value >= 0.0 {
                Ok(())
            } else {
                Err(SolveError::Coefficient { name, value })
            }
        };
        coef("sr", self.sr)?;
        coef("dr", self.dr)?;
        if !(self.height.is_finite() && self.height > 0.0) {
            return Err(SolveError::Height(self.height));
        }
        if self.cells < 2 {
            return Err(SolveError::Cells(self.cells));
        }
        // Refused before any work: the explicit steps grow as cells² per cycle, and every cycle's
        // snapshot is kept (and written by `rims solve`).
        if self.cells > MAX_CELLS {
            return Err(SolveError::TooManyCells { cells: self.cells, max: MAX_CELLS });
        }
        let values = (u64::from(self.cycles) + 1) * self.cells as u64;
        if values > MAX_SOLUTION_VALUES {
            return Err(SolveError::TooLarge {
                cycles: self.cycles,
                cells: self.cells,
                values,
                max: MAX_SOLUTION_VALUES,
            });
        }
        let cfl_max = match self.order {
            Order::First => 1.0,
            Order::Second(_) => 0.5,
        };
        let cfl = self.cfl.unwrap_or(0.9 * cfl_max);
        if !(cfl.is_finite() && cfl > 0.0 && cfl <= cfl_max) {
            return Err(SolveError::Cfl { value: cfl, max: cfl_max });
        }
        if let Some(dt) = self.max_dt
            && !(dt.is_finite() && dt > 0.0)
        {
            return Err(SolveError::MaxDt(dt));
        }
        let in_unit = |phi: f64| phi.is_finite() && (0.0..=1.0).contains(&phi);
        let phi0 = match &self.initial {
            Initial::Layered { phi } | Initial::Mixed { phi } if !in_unit(*phi) => {
                return Err(SolveError::GlobalPhi(*phi));
            }
            Initial::Layered { phi } => layered(*phi, self.cells),
            Initial::Mixed { phi } => vec![*phi; self.cells],
            Initial::Profile(p) => {
                if p.is_empty() {
                    return Err(SolveError::EmptyProfile);
                }
                for (cell, &v) in p.iter().enumerate() {
                    if v.is_nan() {
                        return Err(SolveError::ProfileGap { cell });
                    }
                    if !in_unit(v) {
                        return Err(SolveError::ProfileRange { cell, value: v });
                    }
                }
                remap(p, self.cells)
            }
        };
        Ok(SolveSettings { p: self, cfl, phi0 })
    }
}

/// Validated solver settings (see [`SolveParams`]).
#[derive(Debug, Clone, PartialEq)]
pub struct SolveSettings {
    p: SolveParams,
    cfl: f64,
    phi0: Vec<f64>,
}

impl SolveSettings {
    pub fn params(&self) -> &SolveParams {
        &self.p
    }
    /// The initial cell averages on the solver grid.
    pub fn initial_cells(&self) -> &[f64] {
        &self.phi0
    }
    pub fn dz(&self) -> f64 {
        self.p.height / self.p.cells as f64
    }
    /// The time step (cycles): the CFL limit Δt ≤ cfl·Δẑ/(S_r A_κ), capped by `max_dt` and 1, then
    /// shortened so a whole number of steps fills each cycle.
    pub fn dt(&self) -> f64 {
        let speed = self.p.sr * self.p.flux.max_speed();
        let mut dt: f64 = 1.0;
        if speed > 0.0 {
            dt = dt.min(self.cfl * self.dz() / speed);
        }
        if let Some(m) = self.p.max_dt {
            dt = dt.min(m);
        }
        1.0 / (1.0 / dt).ceil()
    }
}

/// Errors in solver settings, each naming the parameter.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    #[error(transparent)]
    Flux(#[from] FluxError),
    #[error("{name} must be finite and ≥ 0, got {value}")]
    Coefficient { name: &'static str, value: f64 },
    #[error("height (in ẑ = z/A units) must be finite and > 0, got {0}")]
    Height(f64),
    #[error("cells must be ≥ 2, got {0}")]
    Cells(usize),
    #[error("cells = {cells} is finer than the solver takes (at most {max}; a scan's profile has ~100 bins)")]
    TooManyCells { cells: usize, max: usize },
    #[error(
        "{cycles} cycles × {cells} cells would keep {values} values ({} MB of snapshots); at most {max} \
         ({} MB): solve fewer cycles or cells",
        values * 8 / 1_000_000,
        max * 8 / 1_000_000
    )]
    TooLarge { cycles: u32, cells: usize, values: u64, max: u64 },
    #[error("cfl must be in (0, {max}] for this order, got {value}")]
    Cfl { value: f64, max: f64 },
    #[error("max_dt must be finite and > 0 cycles, got {0}")]
    MaxDt(f64),
    #[error("phi (global small fraction) must be in [0, 1], got {0}")]
    GlobalPhi(f64),
    #[error("initial profile is empty")]
    EmptyProfile,
    #[error("initial profile has a gap (missing phi) at cell {cell} (0 = bottom)")]
    ProfileGap { cell: usize },
    #[error("initial profile: phi at cell {cell} (0 = bottom) is {value}, outside [0, 1]")]
    ProfileRange { cell: usize, value: f64 },
}

/// Most cells the solver takes.
pub const MAX_CELLS: usize = 20_000;
/// Most φ values a solution keeps over all its snapshots (cycles + 1 times cells): 160 MB of f64.
pub const MAX_SOLUTION_VALUES: u64 = 20_000_000;

/// Snapshots of φ at whole cycles.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// Cell-centre heights ẑ, bottom first.
    pub zhat: Vec<f64>,
    /// Cell height Δẑ.
    pub dz: f64,
    /// Time step used (cycles).
    pub dt: f64,
    /// `phi[t][i]`: cell average in cell i after t cycles, t = 0..=cycles.
    pub phi: Vec<Vec<f64>>,
}

impl Solution {
    /// The snapshots as a profiles table, heights z = ẑ·A in the unit of `amplitude` (what `rims
    /// solve` writes).
    pub fn table(&self, amplitude: f64) -> crate::table::Profiles {
        let rows = self
            .phi
            .iter()
            .enumerate()
            .flat_map(|(t, snap)| {
                self.zhat.iter().zip(snap).map(move |(z, &v)| crate::table::ProfileRow {
                    frame: t as u32,
                    z: z * amplitude,
                    phi: Some(v.clamp(0.0, 1.0)),
                    nu_small: None,
                    nu_large: None,
                })
            })
            .collect();
        crate::table::Profiles::new(rows)
    }

    /// ∫ φ dẑ of snapshot t.
    pub fn mass(&self, t: usize) -> f64 {
        self.phi[t].iter().sum::<f64>() * self.dz
    }
}

/// Cell averages of the layered start: 0 below ẑ = Ĥ(1 − Φ), 1 above, in units of Ĥ = 1.
/// The layered start's cell averages over `n` equal cells: large below, small on top, the
/// interface at (1 − Φ) of the height, the cell it cuts holding its exact share.
pub(crate) fn layered(phi: f64, n: usize) -> Vec<f64> {
    let zi = (1.0 - phi) * n as f64; // interface in cell units
    (0..n).map(|i| (i as f64 + 1.0 - zi).clamp(0.0, 1.0)).collect()
}

/// Conservative remap of equal-width cell averages onto `n` equal-width cells over the same span.
pub fn remap(src: &[f64], n: usize) -> Vec<f64> {
    let m = src.len();
    if m == n {
        return src.to_vec();
    }
    // Work in units where the span is m·n long: source cells have width n, target cells width m.
    let (ws, wt) = (n as f64, m as f64);
    (0..n)
        .map(|i| {
            let (lo, hi) = (i as f64 * wt, (i + 1) as f64 * wt);
            let j0 = (lo / ws).floor() as usize;
            let j1 = ((hi / ws).ceil() as usize).min(m);
            let mut acc = 0.0;
            for (j, &v) in src.iter().enumerate().take(j1).skip(j0) {
                let overlap = (hi.min((j + 1) as f64 * ws) - lo.max(j as f64 * ws)).max(0.0);
                acc += v * overlap;
            }
            acc / wt
        })
        .collect()
}

/// Backward-Euler diffusion matrix I − Δt D_r L with zero-flux ends, factorised once (Thomas).
struct Tridiag {
    r: f64,
    /// Modified super-diagonal c'_i and the reciprocal pivots.
    cp: Vec<f64>,
    inv: Vec<f64>,
}

impl Tridiag {
    fn new(n: usize, r: f64) -> Self {
        let diag = |i: usize| if i == 0 || i == n - 1 { 1.0 + r } else { 1.0 + 2.0 * r };
        let (mut cp, mut inv) = (vec![0.0; n], vec![0.0; n]);
        let mut prev_cp = 0.0;
        for i in 0..n {
            let pivot = diag(i) + r * prev_cp; // a_i = −r
            inv[i] = 1.0 / pivot;
            cp[i] = if i + 1 < n { -r * inv[i] } else { 0.0 };
            prev_cp = cp[i];
        }
        Self { r, cp, inv }
    }

    fn solve(&self, d: &mut [f64]) {
        let n = d.len();
        d[0] *= self.inv[0];
        for i in 1..n {
            d[i] = (d[i] + self.r * d[i - 1]) * self.inv[i];
        }
        for i in (0..n - 1).rev() {
            d[i] -= self.cp[i] * d[i + 1];
        }
    }
}

/// The stepping machinery, reusable by fits and observers.
pub struct Stepper<'a> {
    s: &'a SolveSettings,
    dt: f64,
    diffusion: Option<Tridiag>,
    phi: Vec<f64>,
    stage: Vec<f64>,
    face: Vec<f64>,
    slope: Vec<f64>,
}

impl<'a> Stepper<'a> {
    pub fn new(s: &'a SolveSettings) -> Self {
        let n = s.p.cells;
        let dt = s.dt();
        let r = s.p.dr * dt / (s.dz() * s.dz());
        Self {
            s,
            dt,
            diffusion: (r > 0.0).then(|| Tridiag::new(n, r)),
            phi: s.phi0.clone(),
            stage: vec![0.0; n],
            face: vec![0.0; n + 1],
            slope: vec![0.0; n],
        }
    }

    pub fn dt(&self) -> f64 {
        self.dt
    }
    pub fn phi(&self) -> &[f64] {
        &self.phi
    }

    /// Godunov flux of f = −S_r F between left state a and right state b: f has one minimum, at
    /// φ*, so min over [a, b] is at clamp(φ*, a, b) and max over [b, a] at an end.
    #[inline]
    fn godunov(flux: &Flux, sr: f64, phi_star: f64, a: f64, b: f64) -> f64 {
        if a <= b { -sr * flux.f(phi_star.clamp(a, b)) } else { -sr * flux.f(a).min(flux.f(b)) }
    }

    /// One IMEX-Euler step in place: explicit conservative advection, then backward-Euler diffusion.
    /// Monotone under the CFL limit, conservative, and its fixed points are exactly the steady
    /// states of the semi-discrete scheme.
    fn euler(&mut self, in_stage: bool) {
        let p = &self.s.p;
        let n = p.cells;
        let phi = if in_stage { &mut self.stage } else { &mut self.phi };
        if p.sr > 0.0 {
            if let Order::Second(lim) = p.order {
                self.slope[0] = 0.0;
                self.slope[n - 1] = 0.0;
                for i in 1..n - 1 {
                    self.slope[i] = lim.slope(phi[i] - phi[i - 1], phi[i + 1] - phi[i]);
                }
            }
            let phi_star = p.flux.phi_star();
            // Boundary faces 0 and n stay at zero flux.
            for i in 0..n - 1 {
                let a = phi[i] + 0.5 * self.slope[i];
                let b = phi[i + 1] - 0.5 * self.slope[i + 1];
                self.face[i + 1] = Self::godunov(&p.flux, p.sr, phi_star, a, b);
            }
            let c = self.dt / self.s.dz();
            for (v, f) in phi.iter_mut().zip(self.face.windows(2)) {
                *v -= c * (f[1] - f[0]);
            }
        }
        if let Some(t) = &self.diffusion {
            t.solve(phi);
        }
    }

    /// One time step. First order: one IMEX-Euler step E. Second order: Heun's SSP form
    /// φ ← ½(φ + E(E(φ))), a convex combination of monotone steps (so still bounded and
    /// conservative, TVD for CFL ≤ ½) that keeps E's exact steady states; plain forward Euler with
    /// MUSCL is not stable enough and steepens the foot of a rarefaction fan.
    pub fn step(&mut self) {
        match self.s.p.order {
            Order::First => self.euler(false),
            Order::Second(_) => {
                self.stage.copy_from_slice(&self.phi);
                self.euler(true);
                self.euler(true);
                for (p, s) in self.phi.iter_mut().zip(&self.stage) {
                    *p = 0.5 * (*p + s);
                }
            }
        }
    }
}

/// Solve from the settings, recording φ at every whole cycle; `bar` advances once per cycle.
pub fn solve(settings: &SolveSettings, bar: &ProgressBar) -> Solution {
    solve_observed(settings, bar, |_, _| {})
}

/// As [`solve`], calling `observe(t, φ)` after every time step (t in cycles), e.g. to time the
/// approach to the steady state finer than one cycle.
pub fn solve_observed(
    settings: &SolveSettings,
    bar: &ProgressBar,
    mut observe: impl FnMut(f64, &[f64]),
) -> Solution {
    let mut st = Stepper::new(settings);
    let dt = st.dt();
    let per_cycle = (1.0 / dt).round() as u64;
    let n = settings.p.cells;
    let dz = settings.dz();
    let mut snaps = Vec::with_capacity(settings.p.cycles as usize + 1);
    snaps.push(st.phi().to_vec());
    observe(0.0, st.phi());
    for cycle in 0..settings.p.cycles as u64 {
        for k in 0..per_cycle {
            st.step();
            observe(cycle as f64 + (k + 1) as f64 * dt, st.phi());
        }
        snaps.push(st.phi().to_vec());
        bar.inc(1);
    }
    Solution { zhat: (0..n).map(|i| (i as f64 + 0.5) * dz).collect(), dz, dt, phi: snaps }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remap_conserves_and_refines() {
        let src = [0.0, 0.25, 1.0];
        let fine = remap(&src, 6);
        assert_eq!(fine, vec![0.0, 0.0, 0.25, 0.25, 1.0, 1.0]);
        let coarse = remap(&[0.0, 0.5, 1.0, 1.0], 3);
        let m_src: f64 = [0.0, 0.5, 1.0, 1.0].iter().sum::<f64>() / 4.0;
        let m_dst: f64 = coarse.iter().sum::<f64>() / 3.0;
        assert!((m_src - m_dst).abs() < 1e-15);
    }

    #[test]
    fn layered_start_has_exact_mass() {
        let l = layered(0.37, 10);
        assert!((l.iter().sum::<f64>() / 10.0 - 0.37).abs() < 1e-15);
        assert_eq!(l[0], 0.0);
        assert_eq!(l[9], 1.0);
    }

    #[test]
    fn thomas_matches_matrix() {
        let (n, r) = (5, 0.7);
        let t = Tridiag::new(n, r);
        let x = [0.1, 0.9, 0.3, 0.5, 0.2];
        // b = M x
        let mut b: Vec<f64> = (0..n)
            .map(|i| {
                let d = if i == 0 || i == n - 1 { 1.0 + r } else { 1.0 + 2.0 * r };
                let mut v = d * x[i];
                if i > 0 {
                    v -= r * x[i - 1];
                }
                if i + 1 < n {
                    v -= r * x[i + 1];
                }
                v
            })
            .collect();
        t.solve(&mut b);
        for i in 0..n {
            assert!((b[i] - x[i]).abs() < 1e-14);
        }
    }
}
