//! The solver against the analytic oracles of SCIENCE.md §4 (each derivation re-checked here
//! numerically), its order under grid refinement, a demonstration that naive centred advection
//! fails where it holds, and fits that recover known parameters from noisy solver output.

mod common;

use common::naive_centred;
use indicatif::ProgressBar;
use rims::theory::fit::{self, Covariance, FitParams, FitSettings, ModelChoice, NoiseModel, TimesFitParams};
use rims::theory::{Flux, FluxKind, Initial, Limiter, Normalisation, Order, SolveParams, solve};

fn cubic(k: f64) -> Flux {
    Flux::cubic(k, Normalisation::Amplitude).unwrap()
}

/// Run to `cycles` and return the solution after checking mass and bounds at every snapshot.
fn run(p: SolveParams) -> rims::theory::Solution {
    let s = p.validate().unwrap();
    let sol = solve(&s, &ProgressBar::hidden());
    let m0 = sol.mass(0);
    for (t, snap) in sol.phi.iter().enumerate() {
        let drift = (sol.mass(t) - m0).abs();
        // Round-off only: a few ulps per step.
        let steps = t as f64 / sol.dt + 1.0;
        assert!(drift < 4.0 * f64::EPSILON * steps * m0.max(1.0), "mass drifts by {drift:e} at cycle {t}");
        for &v in snap {
            assert!((-1e-12..=1.0 + 1e-12).contains(&v), "φ = {v} leaves [0, 1] at cycle {t}");
        }
    }
    sol
}

/// Gauss–Legendre (4 points) cell averages of g over cells of width dz.
fn cell_averages(n: usize, dz: f64, g: impl Fn(f64) -> f64) -> Vec<f64> {
    let x = [-0.861_136_311_594_053, -0.339_981_043_584_856, 0.339_981_043_584_856, 0.861_136_311_594_053];
    let w = [0.347_854_845_137_454, 0.652_145_154_862_546, 0.652_145_154_862_546, 0.347_854_845_137_454];
    (0..n)
        .map(|i| {
            let c = (i as f64 + 0.5) * dz;
            (0..4).map(|q| w[q] * g(c + 0.5 * dz * x[q])).sum::<f64>() / 2.0
        })
        .collect()
}

fn l1(a: &[f64], b: &[f64], dz: f64) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f64>() * dz
}

fn bisect(mut lo: f64, mut hi: f64, f: impl Fn(f64) -> f64) -> f64 {
    let flo = f(lo);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if (f(mid) > 0.0) == (flo > 0.0) { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// SCIENCE.md closed form, z̃ = z/H.
fn steady_quadratic(zt: f64, pe: f64, mean: f64) -> f64 {
    let a = 1.0 - (-pe * mean).exp();
    let b = (-pe * mean).exp() - (-pe).exp();
    a / (a + b * (pe * zt).exp())
}

/// SCIENCE.md implicit cubic steady state: G(φ) + A_κ Pe z̃ = C, C fixed by the mean.
fn steady_cubic(n: usize, pe: f64, mean: f64, k: f64) -> Vec<f64> {
    let a = cubic(k).amplitude_constant();
    let g = |p: f64| p.ln() - (1.0 - p).ln() / (1.0 - k) + k / (1.0 - k) * (1.0 - k * p).ln();
    let phi_at = |c: f64, zt: f64| bisect(1e-300, 1.0 - 1e-16, |p| g(p) + a * pe * zt - c);
    let dz = 1.0 / n as f64;
    let avg = |c: f64| cell_averages(n, dz, |z| phi_at(c, z)).iter().sum::<f64>() * dz;
    let c = bisect(-200.0, 200.0, |c| avg(c) - mean);
    cell_averages(n, dz, |z| phi_at(c, z))
}

#[test]
fn quadratic_steady_state_matches_closed_form() {
    // S = 1, H = 1, Pe = 10: the discrete steady state carries no time-step error.
    let (n, pe, mean) = (200, 10.0, 0.4);
    let mut p = SolveParams::new(Flux::quadratic(), 1.0, 1.0 / pe, 1.0, mean, 25);
    p.cells = n;
    p.initial = Initial::Mixed { phi: mean };
    p.order = Order::Second(Limiter::VanLeer);
    let sol = run(p);
    let last = sol.phi.last().unwrap();
    let prev = &sol.phi[sol.phi.len() - 2];
    assert!(l1(last, prev, sol.dz) < 1e-9, "not yet steady");
    let exact = cell_averages(n, sol.dz, |z| steady_quadratic(z, pe, mean));
    let err = last.iter().zip(&exact).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    eprintln!("quadratic steady state: max error {err:e}");
    assert!(err < 2e-4, "max error {err}");
}

#[test]
fn cubic_steady_state_matches_implicit_form() {
    let (n, pe, mean, k) = (200, 8.0, 0.5, 0.89);
    let mut p = SolveParams::new(cubic(k), 1.0, 1.0 / pe, 1.0, mean, 25);
    p.cells = n;
    p.order = Order::Second(Limiter::VanLeer);
    let sol = run(p);
    let last = sol.phi.last().unwrap();
    assert!(l1(last, &sol.phi[sol.phi.len() - 2], sol.dz) < 1e-9, "not yet steady");
    let exact = steady_cubic(n, pe, mean, k);
    let err = last.iter().zip(&exact).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    eprintln!("cubic steady state: max error {err:e}");
    assert!(err < 2e-4, "max error {err}");
}

/// Exact inviscid quadratic solution from the layered start, t̃ = S t/H, z̃ = z/H, all regimes.
fn inviscid_quadratic(z: f64, t: f64, mean: f64) -> f64 {
    let zi = 1.0 - mean;
    if t == 0.0 {
        return if z > zi { 1.0 } else { 0.0 };
    }
    let tc = 1.0 + 2.0 * (mean * (1.0 - mean)).sqrt();
    if t >= tc {
        return if z < mean { 1.0 } else { 0.0 };
    }
    // Upper edge of the fan region: the fan's φ = 1 edge zi + t until it meets the top, then the
    // top shock; lower edge likewise.
    let top = if t <= mean { zi + t } else { 1.0 - (t.sqrt() - mean.sqrt()).powi(2) };
    let bottom = if t <= 1.0 - mean { zi - t } else { (t.sqrt() - (1.0 - mean).sqrt()).powi(2) };
    if z > top {
        if t <= mean { 1.0 } else { 0.0 }
    } else if z < bottom {
        if t <= 1.0 - mean { 0.0 } else { 1.0 }
    } else {
        0.5 * (1.0 + (z - zi) / t)
    }
}

#[test]
fn inviscid_fan_shocks_and_segregation_time() {
    // S = 0.01 per cycle, H = 1: one cycle is t̃ = 0.01.
    let (n, sr, mean) = (400, 0.01, 0.4);
    let tc = 1.0 + 2.0 * (mean * (1.0f64 - mean)).sqrt();
    let mut p = SolveParams::new(Flux::quadratic(), sr, 0.0, 1.0, mean, (1.2 * tc / sr) as u32);
    p.cells = n;
    let sol = run(p);
    for cycle in [30, 60, 100, 150, 190] {
        let t = cycle as f64 * sr;
        let exact = cell_averages(n, sol.dz, |z| inviscid_quadratic(z, t, mean));
        let e = l1(&sol.phi[cycle], &exact, sol.dz);
        eprintln!("inviscid t̃ = {t}: L1 error {e:e}");
        assert!(e < 1.5e-3, "t̃ = {t}: L1 error {e}");
    }
    // Complete segregation: the first cycle with at most one partly filled cell.
    let mixed = |s: &Vec<f64>| s.iter().filter(|&&v| v > 0.05 && v < 0.95).count();
    let done = sol.phi.iter().skip(10).position(|s| mixed(s) <= 1).unwrap() + 10;
    let t_num = done as f64 * sr;
    eprintln!("complete segregation t̃_c: numerical {t_num}, exact {tc}");
    assert!((t_num - tc).abs() / tc < 0.03, "t̃_c numerical {t_num}, exact {tc}");
    // And the final interface sits at z̃ = φ̄.
    let last = sol.phi.last().unwrap();
    let below = last.iter().take_while(|&&v| v > 0.5).count() as f64 * sol.dz;
    assert!((below - mean).abs() <= 1.5 * sol.dz);
}

#[test]
fn cubic_semi_shock_for_large_kappa() {
    // κ = 0.89 > ½: a fan from φ = 0 up to 1/(2κ), then a semi-shock up to 1 moving at S A_κ/(4κ).
    let (n, sr, mean, k) = (400, 0.01, 0.5, 0.89);
    let f = cubic(k);
    let a = f.amplitude_constant();
    let mut p = SolveParams::new(f, sr, 0.0, 1.0, mean, 25);
    p.cells = n;
    p.order = Order::Second(Limiter::Minmod);
    let sol = run(p);
    let t = 25.0 * sr;
    let zi = 1.0 - mean;
    let phi_t = 0.5 / k;
    let shock = zi + a * t / (4.0 * k);
    let exact = |z: f64| {
        if z < zi - a * t {
            0.0
        } else if z > shock {
            1.0
        } else {
            // −F'(φ) = (z − zi)/t on [0, 1/(2κ)], where F' is decreasing.
            bisect(0.0, phi_t, |p| -f.df(p) - (z - zi) / t)
        }
    };
    let ex = cell_averages(n, sol.dz, exact);
    let num = &sol.phi[25];
    eprintln!(
        "semi-shock: L1 {:e}, state below {}, 1/(2κ) {phi_t}",
        l1(num, &ex, sol.dz),
        num[(shock / sol.dz) as usize - 4]
    );
    assert!(l1(num, &ex, sol.dz) < 3e-3, "L1 {}", l1(num, &ex, sol.dz));
    // The state just below the semi-shock is 1/(2κ), and the jump sits where predicted.
    let i_shock = (shock / sol.dz) as usize;
    let below = num[i_shock - 4];
    assert!((below - phi_t).abs() < 0.02, "state below the semi-shock {below}, expected {phi_t}");
    let first_full = num.iter().position(|&v| v > 0.5 * (phi_t + 1.0)).unwrap() as f64 * sol.dz;
    assert!((first_full - shock).abs() < 3.0 * sol.dz, "semi-shock at {first_full}, expected {shock}");
}

fn steady_error(n: usize, order: Order) -> f64 {
    let (pe, mean) = (6.0, 0.5);
    let mut p = SolveParams::new(Flux::quadratic(), 1.0, 1.0 / pe, 1.0, mean, 20);
    p.cells = n;
    p.initial = Initial::Mixed { phi: mean };
    p.order = order;
    let sol = run(p);
    let exact = cell_averages(n, sol.dz, |z| steady_quadratic(z, pe, mean));
    l1(sol.phi.last().unwrap(), &exact, sol.dz)
}

#[test]
fn convergence_order_under_refinement() {
    for (order, lo, hi) in [
        (Order::First, 0.8, 1.3),
        (Order::Second(Limiter::VanLeer), 1.7, 2.5),
        (Order::Second(Limiter::Minmod), 1.5, 2.5),
    ] {
        let e: Vec<f64> = [40, 80, 160].iter().map(|&n| steady_error(n, order)).collect();
        let p1 = (e[0] / e[1]).log2();
        let p2 = (e[1] / e[2]).log2();
        eprintln!("{order:?}: L1 errors {e:?}, observed orders {p1:.2} {p2:.2}");
        assert!(p1 > lo && p1 < hi && p2 > lo && p2 < hi, "{order:?}: errors {e:?}, orders {p1:.2} {p2:.2}");
    }
}

#[test]
fn naive_centred_advection_fails_where_the_solver_holds() {
    // Cell Péclet S Δz/D = 20 ≫ 2, the layered start of the experiment.
    let (n, sr, mean) = (100, 1.0, 0.5);
    let dz = 1.0 / n as f64;
    let dr = sr * dz / 20.0;
    let mut p = SolveParams::new(Flux::quadratic(), sr, dr, 1.0, mean, 2);
    p.cells = n;
    let s = p.clone().validate().unwrap();
    let dt = s.dt();
    let naive = naive_centred(s.initial_cells(), sr, dr, dz, dt, (2.0 / dt) as usize);
    let bad = naive.iter().any(|v| !v.is_finite() || *v < -0.01 || *v > 1.01);
    assert!(bad, "naive centred scheme stayed in [0, 1]: {naive:?}");
    run(p); // asserts bounds and mass at every cycle
}

#[test]
fn bad_settings_are_named() {
    let base = SolveParams::new(Flux::quadratic(), 0.01, 0.001, 1.7, 0.5, 10);
    let msg = |p: SolveParams| p.validate().unwrap_err().to_string();
    assert!(msg(SolveParams { sr: -1.0, ..base.clone() }).contains("sr"));
    assert!(msg(SolveParams { dr: f64::NAN, ..base.clone() }).contains("dr"));
    assert!(msg(SolveParams { height: 0.0, ..base.clone() }).contains("height"));
    assert!(
        msg(SolveParams {
            flux: Flux::Cubic { kappa: 1.0, a: 1.0, norm: Normalisation::Amplitude },
            ..base.clone()
        })
        .contains("kappa")
    );
    assert!(msg(SolveParams { initial: Initial::Layered { phi: 1.5 }, ..base.clone() }).contains("phi"));
    let e = msg(SolveParams { initial: Initial::Profile(vec![0.0, f64::NAN, 1.0]), ..base.clone() });
    assert!(e.contains("gap") && e.contains("cell 1"), "{e}");
    let e = msg(SolveParams { initial: Initial::Profile(vec![0.0, 1.2]), ..base.clone() });
    assert!(e.contains("outside [0, 1]") && e.contains("cell 1"), "{e}");
    assert!(
        msg(SolveParams { cfl: Some(0.8), order: Order::Second(Limiter::Minmod), ..base.clone() })
            .contains("cfl")
    );
    assert!(Flux::cubic(-0.2, Normalisation::Amplitude).unwrap_err().to_string().contains("kappa"));
}

#[test]
fn any_initial_profile_is_accepted_and_remapped() {
    let prof = vec![0.2, 0.9, 0.1, 0.6, 0.4];
    let mut p = SolveParams::new(cubic(0.5), 0.05, 0.005, 1.0, 0.0, 30);
    p.cells = 50;
    p.initial = Initial::Profile(prof.clone());
    let sol = run(p);
    let mean = prof.iter().sum::<f64>() / 5.0;
    assert!((sol.mass(30) - mean).abs() < 1e-13);
    // Segregating: the bottom ends richer in small particles than the top.
    let last = &sol.phi[30];
    assert!(last[0] > last[49] + 0.3);
}

// ---------------------------------------------------------------- fits

use rand::{RngExt, SeedableRng};

fn noisy_profiles(flux: Flux, sr: f64, dr: f64, sigma: f64, seed: u64) -> rims::Profiles {
    // The paper's geometry: h = 87 mm, θ_max = 30°, Φ = 0.5; 29 bins of 3 mm; a profile per cycle.
    let (h, a) = (87.0, 87.0 * 30f64.to_radians().tan());
    let mut p = SolveParams::new(flux, sr, dr, h / a, 0.5, 250);
    p.cells = 29 * 4;
    let sol = solve(&p.validate().unwrap(), &ProgressBar::hidden());
    let bins = fit::bin_solution(&sol, 29);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut rows = Vec::new();
    for (t, prof) in bins.iter().enumerate().step_by(5) {
        for (i, v) in prof.iter().enumerate() {
            let noise = sigma * (rng.random::<f64>() + rng.random::<f64>() + rng.random::<f64>() - 1.5) * 2.0;
            rows.push(rims::ProfileRow {
                frame: t as u32,
                z: (i as f64 + 0.5) * 3.0,
                phi: Some(if t == 0 { *v } else { (v + noise).clamp(0.0, 1.0) }),
                nu_small: None,
                nu_large: None,
            });
        }
    }
    rims::Profiles::new(rows)
}

fn settings(choice: ModelChoice) -> FitSettings {
    let mut s = FitParams::new(choice);
    s.amplitude = Some(87.0 * 30f64.to_radians().tan());
    s.validate().unwrap()
}

#[test]
fn fit_recovers_cubic_parameters_and_chooses_cubic() {
    let (sr, dr, k) = (0.030, 0.030 / 29.6, 0.89);
    let data = noisy_profiles(cubic(k), sr, dr, 0.03, 1);
    let report = fit::fit_profiles(&data, &settings(ModelChoice::Auto), &ProgressBar::hidden()).unwrap();
    let best = report.best();
    eprintln!("{report:#?}");
    assert_eq!(best.kind, FluxKind::Cubic, "{report:?}");
    assert!((best.sr.value / sr - 1.0).abs() < 0.1, "S_r {:?}", best.sr);
    assert!((best.dr.value / dr - 1.0).abs() < 0.1, "D_r {:?}", best.dr);
    let kappa = best.kappa.unwrap();
    assert!((kappa.value - k).abs() < 0.1 * k, "κ {kappa:?}");
    assert!(best.sr.sigma > 0.0 && best.sr.sigma < 0.1 * sr);
}

#[test]
fn cubic_fit_nests_the_quadratic_and_quadratic_data_choose_the_quadratic() {
    // The cubic at κ = 0 is the quadratic: its RSS can never be above the quadratic's (it was, by
    // optimiser noise, and then the choice followed the noise), and on quadratic data the cubic is
    // not chosen. Data from a finer grid than the fit's (800 cells), counting-like noise, 2 seeds.
    let (sr, dr) = (0.016, 0.016 / 20.9);
    let (h, a) = (87.0, 87.0 * 30f64.to_radians().tan());
    let mut p = SolveParams::new(Flux::quadratic(), sr, dr, h / a, 0.5, 250);
    p.cells = 800;
    let sol = solve(&p.validate().unwrap(), &ProgressBar::hidden());
    let bins = fit::bin_solution(&sol, 29);
    for seed in 0..2u64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100 + seed);
        let mut rows = Vec::new();
        for (t, prof) in bins.iter().enumerate().step_by(10) {
            for (i, v) in prof.iter().enumerate() {
                // Binomial-like: σ² ∝ φ(1 − φ) over ~60 spheres per bin.
                let sd = (v * (1.0 - v) / 60.0).max(0.0).sqrt();
                let xi: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
                rows.push(rims::ProfileRow {
                    frame: t as u32,
                    z: (i as f64 + 0.5) * 3.0,
                    phi: Some(if t == 0 { *v } else { (v + sd * xi).clamp(0.0, 1.0) }),
                    nu_small: None,
                    nu_large: None,
                });
            }
        }
        let data = rims::Profiles::new(rows);
        let report = fit::fit_profiles(&data, &settings(ModelChoice::Auto), &ProgressBar::hidden()).unwrap();
        let q = report.fits.iter().find(|f| f.kind == FluxKind::Quadratic).unwrap();
        let c = report.fits.iter().find(|f| f.kind == FluxKind::Cubic).unwrap();
        assert!(
            c.rss <= q.rss * (1.0 + 1e-9),
            "seed {seed}: cubic RSS {} above the quadratic's {}",
            c.rss,
            q.rss
        );
        assert_eq!(report.best().kind, FluxKind::Quadratic, "seed {seed}: {report:?}");
        assert!((q.sr.value / sr - 1.0).abs() < 0.1, "seed {seed}: S_r {:?}", q.sr);
    }
}

#[test]
fn counting_noise_weights_the_fit_where_the_table_has_solid_fractions() {
    // Counting noise of bounded φ, Var φ = φ(1 − φ)/N with N from the bin's solids: bins alternate
    // between ν = 0.6 and 0.15 (4× the variance), φ(1 − φ) spans 0 to ¼ across the interface. The
    // weighted fit must say so in its record, find S_r, and be the tighter of the two (the
    // unweighted fit counts the noisy bins as much as the quiet ones).
    let (sr, dr) = (0.016, 0.016 / 20.9);
    let (h, a) = (87.0, 87.0 * 30f64.to_radians().tan());
    let mut p = SolveParams::new(Flux::quadratic(), sr, dr, h / a, 0.5, 250);
    p.cells = 29 * 4;
    let sol = solve(&p.validate().unwrap(), &ProgressBar::hidden());
    let bins = fit::bin_solution(&sol, 29);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut rows = Vec::new();
    for (t, prof) in bins.iter().enumerate().step_by(10) {
        for (i, v) in prof.iter().enumerate() {
            let nu = if i % 2 == 0 { 0.6 } else { 0.15 };
            let sd = (v * (1.0 - v) / (200.0 * nu)).max(0.0).sqrt();
            let xi: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
            rows.push(rims::ProfileRow {
                frame: t as u32,
                z: (i as f64 + 0.5) * 3.0,
                phi: Some(if t == 0 { *v } else { (v + sd * xi).clamp(0.0, 1.0) }),
                nu_small: Some(0.5 * nu),
                nu_large: Some(0.5 * nu),
            });
        }
    }
    let data = rims::Profiles::new(rows);
    let fit_with = |noise: NoiseModel, data: &rims::Profiles| {
        let mut s = FitParams::new(ModelChoice::Quadratic);
        s.amplitude = Some(a);
        s.noise = noise;
        fit::fit_profiles(data, &s.validate().unwrap(), &ProgressBar::hidden()).unwrap().fits[0].clone()
    };
    let w = fit_with(NoiseModel::Counts, &data);
    let u = fit_with(NoiseModel::Constant, &data);
    assert_eq!(w.errors.noise, NoiseModel::Counts);
    assert_eq!(w.errors.covariance, Covariance::Sandwich);
    assert_eq!(u.errors.noise, NoiseModel::Constant);
    assert!((w.sr.value / sr - 1.0).abs() < 0.05 && (w.sr.value - sr).abs() < 3.0 * w.sr.sigma, "{:?}", w.sr);
    assert!(w.sr.sigma < u.sr.sigma, "weighted σ {:?} not below unweighted {:?}", w.sr, u.sr);
    // Without ν columns the counts are unknown: the fit is unweighted and its record says so.
    let bare = rims::Profiles::new(
        data.rows.iter().map(|r| rims::ProfileRow { nu_small: None, nu_large: None, ..*r }).collect(),
    );
    let b = fit_with(NoiseModel::Counts, &bare);
    assert_eq!(b.errors.noise, NoiseModel::Constant);
    assert_eq!((b.sr, b.dr), (u.sr, u.dr));
}

#[test]
fn fit_chooses_quadratic_for_symmetric_data() {
    let (sr, dr) = (0.016, 0.016 / 20.9);
    let data = noisy_profiles(Flux::quadratic(), sr, dr, 0.03, 2);
    let report = fit::fit_profiles(&data, &settings(ModelChoice::Auto), &ProgressBar::hidden()).unwrap();
    let best = report.best();
    eprintln!("{report:#?}");
    assert_eq!(best.kind, FluxKind::Quadratic, "{report:?}");
    assert!((best.sr.value / sr - 1.0).abs() < 0.1, "S_r {:?}", best.sr);
    assert!((best.dr.value / dr - 1.0).abs() < 0.1, "D_r {:?}", best.dr);
}

#[test]
fn fit_segregation_times_recovers_sr_and_kappa() {
    let (sr, k, ratio) = (0.030, 0.89, 29.6);
    let mut ts = TimesFitParams::new(FluxKind::Cubic, ratio, 1.0 / 30f64.to_radians().tan());
    ts.cells = 60;
    let ts = ts.validate().unwrap();
    let phis = [0.25, 0.5, 0.75];
    let truth = fit::segregation_times(&phis, &cubic(k), sr, &ts).unwrap();
    // The times rise with Φ for the asymmetric model (the paper's Fig. 2b).
    assert!(truth[0] < truth[1] && truth[1] < truth[2], "{truth:?}");
    let measured: Vec<(f64, f64)> = phis.iter().zip(&truth).map(|(p, t)| (*p, t * 1.02)).collect();
    let r = fit::fit_segregation_times(&measured, None, &ts, &ProgressBar::hidden()).unwrap();
    eprintln!("times {truth:?} -> {r:#?}");
    assert!((r.sr.value / (sr / 1.02) - 1.0).abs() < 0.1, "{r:?}");
    assert!((r.kappa.unwrap().value - k).abs() < 0.1, "{r:?}");
}

#[test]
fn fit_rejects_bad_tables() {
    let s = settings(ModelChoice::Quadratic);
    let row = |frame, z, phi| rims::ProfileRow { frame, z, phi, nu_small: None, nu_large: None };
    let one_frame = rims::Profiles::new(vec![row(0, 1.5, Some(0.0)), row(0, 4.5, Some(1.0))]);
    let e = fit::fit_profiles(&one_frame, &s, &ProgressBar::hidden()).unwrap_err().to_string();
    assert!(e.contains("frame"), "{e}");
    let gap = rims::Profiles::new(vec![
        row(0, 1.5, None),
        row(0, 4.5, Some(1.0)),
        row(1, 1.5, Some(0.1)),
        row(1, 4.5, Some(0.9)),
    ]);
    let e = fit::fit_profiles(&gap, &s, &ProgressBar::hidden()).unwrap_err().to_string();
    assert!(e.contains("gap") && e.contains("frame 0"), "{e}");
    let out = rims::Profiles::new(vec![
        row(0, 1.5, Some(-0.2)),
        row(0, 4.5, Some(1.0)),
        row(1, 1.5, Some(0.1)),
        row(1, 4.5, Some(0.9)),
    ]);
    let e = fit::fit_profiles(&out, &s, &ProgressBar::hidden()).unwrap_err().to_string();
    assert!(e.contains("[0, 1]"), "{e}");
    // Wall margins: negative, or so wide no bulk bin is left.
    let mut p = FitParams::new(ModelChoice::Auto);
    p.wall_margin = Some(-1.0);
    assert_eq!(p.validate().unwrap_err().to_string(), "wall_margin: must be ≥ 0 (got -1)");
    let mut p = FitParams::new(ModelChoice::Quadratic);
    p.wall_margin = Some(3.0);
    let wide = p.validate().unwrap();
    let two = rims::Profiles::new(vec![
        row(0, 1.5, Some(0.0)),
        row(0, 4.5, Some(1.0)),
        row(1, 1.5, Some(0.1)),
        row(1, 4.5, Some(0.9)),
    ]);
    let e = fit::fit_profiles(&two, &wide, &ProgressBar::hidden()).unwrap_err().to_string();
    assert!(e.contains("no bulk bin"), "{e}");
}

#[test]
fn wall_margin_ignores_wall_bins() {
    // A solver-made profile with its wall bins spoiled (as exclusion spoils measured ones): the
    // spoiled fit is off, the fit with the margin recovers S_r and D_r.
    let mut p = SolveParams::new(Flux::Quadratic, 0.02, 0.001, 1.0, 0.5, 120);
    p.height = 1.0 / 30f64.to_radians().tan();
    p.cells = 29;
    let sol = run(p);
    let a = 87.0 * 30f64.to_radians().tan();
    let dz = 87.0 / 29.0;
    let mut rows = Vec::new();
    for (t, snap) in sol.phi.iter().enumerate().step_by(10) {
        for (i, &v) in snap.iter().enumerate() {
            let spoiled = if (i == 0 || i == 28) && t > 0 { (v + 0.3).min(1.0) } else { v };
            rows.push(rims::ProfileRow {
                frame: t as u32,
                z: (i as f64 + 0.5) * dz,
                phi: Some(spoiled),
                nu_small: None,
                nu_large: None,
            });
        }
    }
    let table = rims::Profiles::new(rows);
    let fit_with = |margin: f64| {
        let mut f = FitParams::new(ModelChoice::Quadratic);
        f.amplitude = Some(a);
        f.wall_margin = Some(margin);
        fit::fit_profiles(&table, &f.validate().unwrap(), &ProgressBar::hidden()).unwrap().fits[0].clone()
    };
    let spoiled = fit_with(0.0);
    let clean = fit_with(dz);
    // The data come from a 29-cell solve, the fit solves at 116 cells with its own time step: the two
    // discretisations differ by ~1 % in S_r (−1.0 % since both fluxes share the cubic's step rule).
    assert!(
        (clean.sr.value / 0.02 - 1.0).abs() < 0.015 && (clean.dr.value / 0.001 - 1.0).abs() < 0.02,
        "{clean:?}"
    );
    assert!((spoiled.dr.value / 0.001 - 1.0).abs() > 0.05, "spoiling the wall bins should show: {spoiled:?}");
}

// ---------------------------------------------------------------- command line

/// Run the binary with a whitespace-separated argument line.
fn rims(line: &str) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_rims")).args(line.split_whitespace()).output().unwrap()
}

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-theory-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn cli_solve_then_fit_round_trip() {
    let out = tmp("solve.csv");
    let o = rims(&format!(
        "solve --flux cubic --sr 0.03 --dr 0.001 --kappa 0.89 --phi 0.5 --height 87 --cycles 150 --cells 29 \
         --out {} -q",
        out.display()
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = rims::io::tables::read_profiles(&out).unwrap();
    let frames: Vec<u32> = table.frames().map(|(f, _)| f).collect();
    assert_eq!(frames, (0..=150).collect::<Vec<_>>());
    // Heights in mm: 29 cells of 3 mm; layered start with the interface at 43.5 mm.
    let f0: Vec<_> = table.frames().next().unwrap().1.to_vec();
    assert!((f0[0].z - 1.5).abs() < 1e-6 && (f0[28].z - 85.5).abs() < 1e-6);
    assert_eq!(f0[10].phi, Some(0.0));
    assert_eq!(f0[20].phi, Some(1.0));
    let o = rims(&format!("fit {} --flux auto --json --refine 2", out.display()));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["model"], "cubic", "{v}");
    let sr = v["sr"].as_f64().unwrap();
    let dr = v["dr"].as_f64().unwrap();
    let kappa = v["kappa"].as_f64().unwrap();
    assert!(
        (sr / 0.03 - 1.0).abs() < 0.05 && (dr / 0.001 - 1.0).abs() < 0.1 && (kappa - 0.89).abs() < 0.05,
        "{v}"
    );
}

#[test]
fn cli_bad_input_is_one_clear_line() {
    let out = tmp("bad.csv");
    let o = rims(&format!(
        "solve --flux cubic --sr 0.03 --dr 0.001 --kappa 1.2 --phi 0.5 --height 87 --cycles 10 --out {}",
        out.display()
    ));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("kappa") && err.lines().count() == 1, "{err}");
    let o = rims(&format!(
        "solve --flux quadratic --sr=-1 --dr 0.001 --phi 0.5 --height 87 --cycles 10 --out {}",
        out.display()
    ));
    assert!(String::from_utf8_lossy(&o.stderr).contains("sr must be"));
    assert!(!out.exists(), "a failed run wrote its output");
    let bad = tmp("gap.csv");
    std::fs::write(&bad, "frame,z,phi\n0,1.5,\n0,4.5,1\n1,1.5,0.2\n1,4.5,0.8\n").unwrap();
    let o = rims(&format!("fit {} --flux quadratic", bad.display()));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("gap.csv") && err.contains("gap"), "{err}");
    let o = rims(&format!("fit {} --wall-margin -2", bad.display()));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--wall-margin: must be ≥ 0") && err.lines().count() == 1,
        "{err}"
    );
}

#[test]
fn transient_fan_converges_under_refinement() {
    // The fan has kinks, so L1 converges at first order for both schemes; MUSCL with Heun steps is
    // several times more accurate (forward Euler + MUSCL stalled here, steepening the fan's foot).
    let err = |n: usize, order: Order| {
        let mut p = SolveParams::new(Flux::quadratic(), 0.01, 0.0, 1.0, 0.4, 30);
        p.cells = n;
        p.order = order;
        let sol = run(p);
        let exact = cell_averages(n, sol.dz, |z| inviscid_quadratic(z, 0.3, 0.4));
        l1(&sol.phi[30], &exact, sol.dz)
    };
    for order in [Order::First, Order::Second(Limiter::VanLeer)] {
        let e: Vec<f64> = [100, 200, 400].iter().map(|&n| err(n, order)).collect();
        eprintln!("fan {order:?}: L1 {e:?}");
        for w in e.windows(2) {
            let p = (w[0] / w[1]).log2();
            assert!(p > 0.85 && p < 1.3, "{order:?}: {e:?}");
        }
    }
    assert!(err(200, Order::Second(Limiter::VanLeer)) < 0.25 * err(200, Order::First));
}

#[test]
fn a_solve_too_large_to_hold_is_refused_before_any_work() {
    use rims::theory::solve::{MAX_CELLS, MAX_SOLUTION_VALUES, SolveError};
    let p = SolveParams::new(Flux::Quadratic, 0.04, 0.004, 2.0, 0.5, 1_000_000_000);
    match p.validate() {
        Err(e @ SolveError::TooLarge { .. }) => {
            let m = e.to_string();
            assert!(m.contains("1000000000 cycles") && m.contains("MB"), "{m}");
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
    let mut p = SolveParams::new(Flux::Quadratic, 0.04, 0.004, 2.0, 0.5, 10);
    p.cells = 1_000_000_000;
    assert!(matches!(p.validate(), Err(SolveError::TooManyCells { .. })));
    // The limits themselves are accepted.
    let mut p =
        SolveParams::new(Flux::Quadratic, 0.04, 0.004, 2.0, 0.5, (MAX_SOLUTION_VALUES / 200 - 1) as u32);
    p.cells = 200;
    assert!(p.validate().is_ok());
    let mut p = SolveParams::new(Flux::Quadratic, 0.04, 0.004, 2.0, 0.5, 1);
    p.cells = MAX_CELLS;
    assert!(p.validate().is_ok());
}

#[test]
fn parameters_the_data_cannot_determine_are_named() {
    // Two frames of a layered bed that has not moved: no S_r, D_r or κ can be read from them, and
    // the fit says so instead of printing numbers with error bars larger than themselves.
    let rows = (0..2u32)
        .flat_map(|f| {
            (0..30).map(move |i| {
                let z = i as f64 + 0.5;
                let jitter = if f == 1 { 0.01 * ((i * 7) % 3) as f64 - 0.01 } else { 0.0 };
                let phi = if z > 15.0 { 1.0 } else { 0.0 } + jitter;
                rims::ProfileRow {
                    frame: f,
                    z,
                    phi: Some(phi.clamp(0.0, 1.0)),
                    nu_small: None,
                    nu_large: None,
                }
            })
        })
        .collect();
    let table = rims::Profiles::new(rows);
    let mut p = FitParams::new(ModelChoice::Auto);
    p.amplitude = Some(17.3);
    let report = fit::fit_profiles(&table, &p.validate().unwrap(), &ProgressBar::hidden()).unwrap();
    let names = |f: &fit::ModelFit| f.undetermined().into_iter().map(|u| u.parameter).collect::<Vec<_>>();
    assert_eq!(report.best().kind, FluxKind::Quadratic, "{report:?}");
    assert!(names(&report.fits[0]).contains(&"S_r".to_string()), "{report:?}");
    assert!(names(&report.fits[1]).contains(&"κ".to_string()), "{report:?}");
    // Well-determined data name nothing.
    let data = noisy_profiles(Flux::quadratic(), 0.016, 0.016 / 20.9, 0.03, 2);
    let good = fit::fit_profiles(&data, &settings(ModelChoice::Quadratic), &ProgressBar::hidden()).unwrap();
    assert!(good.fits[0].undetermined().is_empty(), "{good:?}");
}

/// The bootstrap coarse-grains its replicates with the kernel the profiles were made with: from the
/// same layered start, a Gaussian kernel of 2 bins gives a smoother start profile than the slab
/// volumes, with the same mean composition; a kernel's width is checked where it is given.
#[test]
fn bootstrap_replicates_are_coarse_grained_with_the_profiles_kernel() {
    use rims::fields::{Kernel, KernelKind};
    use rims::theory::particles::ParticleModel;
    // 40 bins of 1 mm: small spheres (2 mm) above z = 20, large (4 mm) below, ν = 0.55.
    let first: Vec<[f64; 2]> = (0..40).map(|b| if b >= 20 { [0.55, 0.0] } else { [0.0, 0.55] }).collect();
    let times = [4usize, 8];
    let start = |kernel: Kernel| {
        let m = ParticleModel {
            flux: Flux::quadratic(),
            sr: 0.05,
            dr: 0.005,
            amplitude: 40.0 * 30f64.to_radians().tan(),
            dz: 1.0,
            refine: 4,
            radii: [1.0, 2.0],
            area: 400.0,
            kernel,
            first: &first,
            times: &times,
        };
        let r = m.replicate(8, 1).unwrap();
        assert_eq!(r.runs.len(), 8);
        assert!(r.runs.iter().all(|run| run.len() == times.len() && run.iter().all(|p| p.len() == 40)));
        r.start.iter().map(|v| v.unwrap_or(0.0)).collect::<Vec<f64>>()
    };
    let (slab, smooth) = (start(Kernel::Slab), start(Kernel::Gaussian { width: 2.0 }));
    let steepest = |p: &[f64]| p.windows(2).map(|w| (w[1] - w[0]).abs()).fold(0.0, f64::max);
    assert!(steepest(&smooth) < 0.6 * steepest(&slab), "slab {slab:?}\ngaussian {smooth:?}");
    let mean = |p: &[f64]| p.iter().sum::<f64>() / p.len() as f64;
    assert!((mean(&smooth) - mean(&slab)).abs() < 0.02, "{} {}", mean(&smooth), mean(&slab));
    // The settings: a width only with a smoothing kernel, and always with one.
    let with = |kind: KernelKind, width: Option<f64>| {
        FitParams { profile_kernel: kind, profile_width: width, ..FitParams::default() }.validate()
    };
    assert!(with(KernelKind::Gaussian, Some(1.0)).is_ok() && with(KernelKind::Slab, None).is_ok());
    for (kind, width) in
        [(KernelKind::Slab, Some(1.0)), (KernelKind::Lucy, None), (KernelKind::Gaussian, Some(-1.0))]
    {
        let e = with(kind, width).unwrap_err().to_string();
        assert!(e.contains("profile_width"), "{e}");
    }
}

#[test]
fn bootstrap_bars_come_from_the_particles_and_the_same_seed_gives_the_same_bytes() {
    // The continuum itself as the data (no noise: the residuals' sandwich sees almost nothing),
    // with the solid fractions of a 20 × 20 mm cross-section of 2 and 4 mm spheres (≈ 860 small,
    // 110 large): the bootstrap's bars are the spread of the fitted dynamics on those spheres.
    let (sr, dr, h) = (0.05, 0.005, 40.0);
    let a = h * 30f64.to_radians().tan();
    let mut p = SolveParams::new(Flux::quadratic(), sr, dr, h / a, 0.5, 40);
    p.cells = 40 * 4;
    let sol = solve(&p.validate().unwrap(), &ProgressBar::hidden());
    let bins = fit::bin_solution(&sol, 40);
    let rows = bins
        .iter()
        .enumerate()
        .step_by(4)
        .flat_map(|(t, prof)| {
            prof.iter().enumerate().map(move |(i, &v)| rims::ProfileRow {
                frame: t as u32,
                z: i as f64 + 0.5,
                phi: Some(v),
                nu_small: Some(0.45 * v),
                nu_large: Some(0.45 * (1.0 - v)),
            })
        })
        .collect();
    let data = rims::Profiles::new(rows);
    let fit_with = |area: Option<f64>, seed: u64| {
        let mut s = FitParams::new(ModelChoice::Quadratic).for_diameters([2.0, 4.0]);
        s.cross_section = area;
        s.wall_margin = Some(6.0);
        s.error_bars = fit::ErrorBars::Bootstrap;
        s.bootstrap_replicates = 12;
        s.bootstrap_seed = seed;
        let r = fit::fit_profiles(&data, &s.validate().unwrap(), &ProgressBar::hidden()).unwrap();
        r.fits[0].clone()
    };
    let f = fit_with(Some(400.0), 1);
    assert_eq!(f.errors.covariance, Covariance::Bootstrap);
    let b = f.errors.bootstrap.expect("a bootstrap record");
    assert_eq!(b.replicates, 12);
    let expect = [
        0.45 * 0.5 * 400.0 * 40.0 / (std::f64::consts::PI / 6.0 * 8.0),
        0.45 * 0.5 * 400.0 * 40.0 / (std::f64::consts::PI / 6.0 * 64.0),
    ];
    for (n, e) in b.spheres.iter().zip(expect) {
        assert!((*n as f64 - e).abs() <= 0.02 * e + 1.0, "spheres {:?}, expected {expect:?}", b.spheres);
    }
    // Some 970 spheres depart from their continuum by far more than the noise-free residuals say,
    // and σ is the larger of the two.
    assert!(b.sr_rel_sigma_replicates > 3.0 * b.sr_rel_sigma_sandwich, "{b:?}");
    assert!((f.sr.sigma / f.sr.value - b.sr_rel_sigma_replicates).abs() < 1e-12, "{:?} {b:?}", f.sr);
    assert!((0.002..0.1).contains(&b.sr_rel_sigma_replicates), "{b:?}");
    let json = |f: &fit::ModelFit| serde_json::to_string(&fit::ModelRecord::from(f)).unwrap();
    assert_eq!(json(&f), json(&fit_with(Some(400.0), 1)), "the same seed must give the same record");
    // On any number of threads (one stream per replicate, not per thread).
    for threads in [1, 3] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let other = pool.install(|| fit_with(Some(400.0), 1));
        assert_eq!(json(&f), json(&other), "{threads} threads gave another record");
    }
    assert_ne!(f.sr.sigma, fit_with(Some(400.0), 2).sr.sigma);
    // Without a cross-section the spheres cannot be counted: the sandwich, and the record says why.
    let s = fit_with(None, 1);
    assert_eq!(s.errors.covariance, Covariance::Sandwich);
    assert!(
        s.errors.bootstrap_skipped.as_deref().is_some_and(|w| w.contains("cross-section")),
        "{:?}",
        s.errors
    );
}
