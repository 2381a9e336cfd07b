//! Solver stability sweeps for `scripts/sweeps.sh` (both `#[ignore]`d, they write CSV tables):
//! the steady-state error against the closed form as the Péclet number grows on a fixed grid, and
//! the transient error against the exact inviscid solution as the time step (Courant number) grows.
//! A naive centred scheme runs on the same grids as the method that is expected to break.

mod common;

use common::naive_centred;
use indicatif::ProgressBar;
use rims::theory::{Flux, Initial, Limiter, Order, SolveParams, solve};
use std::io::Write;

/// Cell averages of g: 64 sub-intervals per cell, Gauss–Legendre (4 points) on each, so a front
/// sharper than a cell is still averaged exactly enough.
fn cell_averages(n: usize, dz: f64, g: impl Fn(f64) -> f64) -> Vec<f64> {
    let x = [-0.861_136_311_594_053, -0.339_981_043_584_856, 0.339_981_043_584_856, 0.861_136_311_594_053];
    let w = [0.347_854_845_137_454, 0.652_145_154_862_546, 0.652_145_154_862_546, 0.347_854_845_137_454];
    let sub = 64;
    let h = dz / sub as f64;
    (0..n)
        .map(|i| {
            (0..sub)
                .map(|s| {
                    let c = i as f64 * dz + (s as f64 + 0.5) * h;
                    (0..4).map(|q| w[q] * g(c + 0.5 * h * x[q])).sum::<f64>() / 2.0
                })
                .sum::<f64>()
                / sub as f64
        })
        .collect()
}

/// SCIENCE.md closed-form quadratic steady state, z̃ = z/H.
fn steady_quadratic(zt: f64, pe: f64, mean: f64) -> f64 {
    let a = 1.0 - (-pe * mean).exp();
    let b = (-pe * mean).exp() - (-pe).exp();
    a / (a + b * (pe * zt).exp())
}

/// Exact inviscid quadratic solution from the layered start before any wave reaches a wall
/// (t̃ ≤ min(φ̄, 1 − φ̄)): a fan between zi − t̃ and zi + t̃.
fn inviscid_fan(z: f64, t: f64, mean: f64) -> f64 {
    let zi = 1.0 - mean;
    if z > zi + t {
        1.0
    } else if z < zi - t {
        0.0
    } else {
        0.5 * (1.0 + (z - zi) / t)
    }
}

/// Max |error| (capped at 1, NaN counted as 1) and whether φ stayed in [0, 1].
fn errors(num: &[f64], exact: &[f64]) -> (f64, bool) {
    let err = num
        .iter()
        .zip(exact)
        .map(|(a, b)| if a.is_finite() { (a - b).abs() } else { 1.0 })
        .fold(0.0, f64::max);
    let bounded = num.iter().all(|v| v.is_finite() && (-1e-9..=1.0 + 1e-9).contains(v));
    (err.min(1.0), bounded)
}

fn write(path: &str, header: &str, rows: &[String]) {
    rims::io::write_atomic(std::path::Path::new(path), |w| {
        writeln!(w, "{header}")?;
        rows.iter().try_for_each(|r| writeln!(w, "{r}"))
    })
    .unwrap();
    eprintln!("wrote {path}");
}

/// Segregation coefficient of the time-step sweep (per cycle).
const FAN_SR: f64 = 0.01;

fn row(cfl: f64, dt: f64, name: &str, last: &[f64], exact: &[f64]) -> String {
    let (err, bounded) = errors(last, exact);
    let l1 = last
        .iter()
        .zip(exact)
        .map(|(a, b)| if a.is_finite() { (a - b).abs().min(1.0) } else { 1.0 })
        .sum::<f64>()
        / last.len() as f64;
    // The step is shortened to fit whole steps in a cycle: the Courant number actually run.
    let courant = FAN_SR * dt * last.len() as f64;
    format!("{cfl},{courant:.4},{dt:.6},{name},{l1:.6e},{err:.6e},{bounded}")
}

const METHODS: [(&str, Option<Order>); 3] = [
    ("rims order 1", Some(Order::First)),
    ("rims order 2", Some(Order::Second(Limiter::VanLeer))),
    ("naive centred", None),
];

/// Steady state on 100 cells, mixed start φ̄ = 0.405, for Pe = S H/D from 1 to 1,000.
#[test]
#[ignore]
fn solver_peclet_sweep() {
    // φ̄ = 0.405 puts the sharp high-Pe front inside a cell, not on a face where it would be exact.
    let (n, mean) = (100, 0.405);
    let mut rows = Vec::new();
    for pe in [1.0, 3.0, 10.0, 30.0, 100.0, 200.0, 400.0, 1000.0] {
        let exact = cell_averages(n, 1.0 / n as f64, |z| steady_quadratic(z, pe, mean));
        for (name, order) in METHODS {
            let mut p = SolveParams::new(Flux::quadratic(), 1.0, 1.0 / pe, 1.0, mean, 30);
            p.cells = n;
            p.initial = Initial::Mixed { phi: mean };
            p.order = order.unwrap_or(Order::First);
            let s = p.validate().unwrap();
            let last = match order {
                Some(_) => solve(&s, &ProgressBar::hidden()).phi.pop().unwrap(),
                None => {
                    let dt = s.dt();
                    naive_centred(s.initial_cells(), 1.0, 1.0 / pe, s.dz(), dt, (30.0 / dt).round() as usize)
                }
            };
            let (err, bounded) = errors(&last, &exact);
            let line = format!("{pe},{},{name},{err:.6e},{bounded}", pe / n as f64);
            eprintln!("{line}");
            rows.push(line);
        }
    }
    let path = std::env::var("RIMS_SOLVER_PE_SWEEP").unwrap_or_else(|_| "target/solver_pe_sweep.csv".into());
    write(&path, "peclet,cell_peclet,method,max_error,bounded", &rows);
}

/// Inviscid fan (D = 0, S = 0.01 per cycle, 1,000 cells) at cycle 30 against the exact solution, for
/// Courant numbers up to each scheme's limit (the solver refuses larger ones).
#[test]
#[ignore]
fn solver_time_step_sweep() {
    let (n, sr, mean, cycles) = (1000, FAN_SR, 0.4, 30u32);
    let exact = cell_averages(n, 1.0 / n as f64, |z| inviscid_fan(z, sr * cycles as f64, mean));
    let mut rows = Vec::new();
    for cfl in [0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.2, 1.5, 2.0] {
        for (name, order) in METHODS {
            let mut p = SolveParams::new(Flux::quadratic(), sr, 0.0, 1.0, mean, cycles);
            p.cells = n;
            p.order = order.unwrap_or(Order::First);
            p.cfl = Some(cfl);
            let line = match (order, p.clone().validate()) {
                // The naive scheme has no guard: run it at the same Courant number regardless.
                (None, _) => {
                    let dz = 1.0 / n as f64;
                    let dt = 1.0 / (sr / (cfl * dz)).ceil();
                    let phi0 =
                        SolveParams { cfl: None, ..p.clone() }.validate().unwrap().initial_cells().to_vec();
                    let last = naive_centred(&phi0, sr, 0.0, dz, dt, (cycles as f64 / dt).round() as usize);
                    row(cfl, dt, name, &last, &exact)
                }
                (Some(_), Err(e)) => {
                    eprintln!("cfl {cfl}: {e}");
                    format!("{cfl},,,{name},,,refused")
                }
                (Some(_), Ok(s)) => {
                    row(cfl, s.dt(), name, &solve(&s, &ProgressBar::hidden()).phi.pop().unwrap(), &exact)
                }
            };
            eprintln!("{line}");
            rows.push(line);
        }
    }
    let path = std::env::var("RIMS_SOLVER_DT_SWEEP").unwrap_or_else(|_| "target/solver_dt_sweep.csv".into());
    write(&path, "cfl,courant,dt_cycles,method,l1_error,max_error,bounded", &rows);
}
