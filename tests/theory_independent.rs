//! `rims fit` judged on φ(z, t) it did not compute: profiles from the independent reference solver
//! (tests/common/refsolve.rs, no code or method shared with `rims::theory`), checked first against
//! the analytic oracles of SCIENCE.md §4 and against `rims::theory::solve`, then fitted.

mod common;

use common::refsolve::{self, RefFlux, RefProblem};
use indicatif::ProgressBar;
use rand::{RngExt, SeedableRng};
use rims::theory::fit::{self, FitParams, ModelChoice};
use rims::theory::{Flux, FluxKind, Normalisation, SolveParams, solve};

/// The paper's geometry: fill height 87 mm, θ_max = 30°, Φ = 0.5, 29 bins of 3 mm.
const H_MM: f64 = 87.0;
const BINS: usize = 29;

fn amplitude() -> f64 {
    H_MM * 30f64.to_radians().tan()
}

fn paper_problem(flux: RefFlux, sr: f64, dr: f64, cells: usize) -> RefProblem {
    RefProblem { flux, sr, dr, height: H_MM / amplitude(), cells, start: refsolve::layered(cells, 0.5) }
}

#[test]
fn the_reference_solver_meets_the_steady_state_and_conserves_mass() {
    // Quadratic steady state (SCIENCE.md §4): with z̃ = z/H, Pe = S_r H/D_r and mean φ̄,
    // φ = (1 − e^{−Pe φ̄}) / [(1 − e^{−Pe φ̄}) + (e^{−Pe φ̄} − e^{−Pe}) e^{Pe z̃}].
    let (sr, pe, mean) = (0.05f64, 10.0f64, 0.4f64);
    let exact = |zt: f64| {
        let a = 1.0 - (-pe * mean).exp();
        a / (a + ((-pe * mean).exp() - (-pe).exp()) * (pe * zt).exp())
    };
    let mut errors = Vec::new();
    for cells in [40, 80] {
        let p = RefProblem {
            flux: RefFlux::Quadratic,
            sr,
            dr: sr / pe,
            height: 1.0,
            cells,
            start: refsolve::layered(cells, mean),
        };
        let snaps = p.solve(600);
        let dz = 1.0 / cells as f64;
        let m0: f64 = snaps[0].iter().sum::<f64>() * dz;
        assert!((m0 - mean).abs() < 1e-14);
        for (t, s) in snaps.iter().enumerate() {
            let m: f64 = s.iter().sum::<f64>() * dz;
            assert!((m - m0).abs() < 1e-12, "mass drifts by {:e} at cycle {t}", m - m0);
            assert!(s.iter().all(|&v| (-1e-12..=1.0 + 1e-12).contains(&v)), "φ leaves [0, 1] at cycle {t}");
        }
        // Midpoint values against cell averages differ by O(Δz²) too.
        let last = snaps.last().unwrap();
        let l1: f64 =
            last.iter().enumerate().map(|(i, v)| (v - exact((i as f64 + 0.5) * dz)).abs() * dz).sum();
        errors.push(l1);
    }
    eprintln!("steady-state L1 error: {:.2e} (40 cells), {:.2e} (80 cells)", errors[0], errors[1]);
    assert!(errors[1] < 2e-3, "{errors:?}");
    // Second order in the bulk, first at the limiter's extrema and the end cells: at least 1.5.
    assert!(errors[0] / errors[1] > 2.8, "{errors:?}");
}

#[test]
fn the_reference_solver_and_rims_agree_at_the_papers_coefficients() {
    // Both converge to one solution: on the paper's asymmetric case at 290 cells their binned
    // profiles agree far below the counting noise of a measured profile (~0.06 at 60 spheres a bin).
    let (sr, k) = (0.030, 0.89);
    let dr = sr / 29.6;
    let ours = paper_problem(RefFlux::cubic(k), sr, dr, 290).solve(120);
    let mut p = SolveParams::new(
        Flux::cubic(k, Normalisation::Amplitude).unwrap(),
        sr,
        dr,
        H_MM / amplitude(),
        0.5,
        120,
    );
    p.cells = 290;
    let theirs = solve(&p.validate().unwrap(), &ProgressBar::hidden());
    let mut worst = 0.0f64;
    for t in (0..=120).step_by(10) {
        let (a, b) = (refsolve::bin(&ours[t], BINS), refsolve::bin(&theirs.phi[t], BINS));
        let l1 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>() / BINS as f64;
        worst = worst.max(l1);
    }
    eprintln!("largest binned L1 difference over cycles 0–120: {worst:.2e}");
    assert!(worst < 2e-3, "{worst}");
}

/// Binned profiles every 10 cycles, with counting noise of ~60 spheres a bin (σ = `scale` ·
/// √(φ(1 − φ)/60)); the start is given without noise, binned as a measured start is.
fn noisy(snaps: &[Vec<f64>], seed: u64, scale: f64) -> rims::Profiles {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut rows = Vec::new();
    for (t, cells) in snaps.iter().enumerate().step_by(10) {
        for (i, v) in refsolve::bin(cells, BINS).into_iter().enumerate() {
            let sd = scale * (v * (1.0 - v) / 60.0).max(0.0).sqrt();
            let xi: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
            rows.push(rims::ProfileRow {
                frame: t as u32,
                z: (i as f64 + 0.5) * H_MM / BINS as f64,
                phi: Some(if t == 0 { v } else { (v + sd * xi).clamp(0.0, 1.0) }),
                nu_small: None,
                nu_large: None,
            });
        }
    }
    rims::Profiles::new(rows)
}

/// `rims fit --flux auto` at its defaults, with `refine` solver cells a bin if given.
fn fit_auto(data: &rims::Profiles, refine: Option<usize>) -> fit::FitReport {
    let mut s = FitParams::new(ModelChoice::Auto);
    s.amplitude = Some(amplitude());
    if let Some(r) = refine {
        s.refine = r;
    }
    fit::fit_profiles(data, &s.validate().unwrap(), &ProgressBar::hidden()).unwrap()
}

#[test]
fn quadratic_data_from_the_reference_solver_choose_the_quadratic() {
    // The symmetric paper case (S_r = 0.016, S_r/D_r = 20.9), solved on coarse cells (4 a bin) and
    // fine ones (20 a bin): the cubic nests the quadratic (its RSS never above), the quadratic is
    // chosen, S_r and D_r within 10 % and within three of their reported σ.
    let (sr, dr) = (0.016, 0.016 / 20.9);
    for (cells, seed) in [(BINS * 4, 11), (BINS * 20, 12)] {
        let snaps = paper_problem(RefFlux::Quadratic, sr, dr, cells).solve(250);
        let report = fit_auto(&noisy(&snaps, seed, 1.0), None);
        let q = report.fits.iter().find(|f| f.kind == FluxKind::Quadratic).unwrap();
        let c = report.fits.iter().find(|f| f.kind == FluxKind::Cubic).unwrap();
        eprintln!(
            "{cells} cells: quadratic S_r {:.5} ± {:.5}, D_r {:.3e} ± {:.1e}, RSS {:.6}; cubic κ {:?}, RSS {:.6}; chosen {:?}",
            q.sr.value,
            q.sr.sigma,
            q.dr.value,
            q.dr.sigma,
            q.rss,
            c.kappa.map(|k| (k.value, k.sigma)),
            c.rss,
            report.best().kind
        );
        assert!(
            c.rss <= q.rss * (1.0 + 1e-9),
            "{cells} cells: cubic RSS {} above the quadratic's {}",
            c.rss,
            q.rss
        );
        assert_eq!(report.best().kind, FluxKind::Quadratic, "{cells} cells: {report:?}");
        for (name, est, truth) in [("S_r", q.sr, sr), ("D_r", q.dr, dr)] {
            assert!((est.value / truth - 1.0).abs() < 0.1, "{cells} cells: {name} {est:?} for {truth}");
            assert!((est.value - truth).abs() < 3.0 * est.sigma, "{cells} cells: {name} {est:?} for {truth}");
        }
    }
}

#[test]
fn cubic_data_from_the_reference_solver_choose_the_cubic() {
    // The asymmetric paper case (S_r = 0.030, S_r/D_r = 29.6) at κ = 0.89 and at κ = 0.5: the
    // cubic is chosen and S_r, D_r come back within 10 %, κ within 0.05.
    let (sr, dr) = (0.030, 0.030 / 29.6);
    for (k, seed) in [(0.89, 21), (0.5, 22)] {
        let snaps = paper_problem(RefFlux::cubic(k), sr, dr, BINS * 8).solve(250);
        let report = fit_auto(&noisy(&snaps, seed, 1.0), None);
        let best = report.best();
        assert_eq!(best.kind, FluxKind::Cubic, "κ {k}: {report:?}");
        let kappa = best.kappa.expect("a cubic fit has κ");
        eprintln!(
            "κ {k}: chosen {:?}, S_r {:.5} ± {:.5}, D_r {:.3e} ± {:.1e}, κ {:.3} ± {:.3}",
            best.kind, best.sr.value, best.sr.sigma, best.dr.value, best.dr.sigma, kappa.value, kappa.sigma
        );
        assert!((best.sr.value / sr - 1.0).abs() < 0.1, "κ {k}: S_r {:?}", best.sr);
        assert!((best.dr.value / dr - 1.0).abs() < 0.1, "κ {k}: D_r {:?}", best.dr);
        assert!((kappa.value - k).abs() < 0.05, "κ {k}: {kappa:?}");
    }
}

#[test]
fn a_layered_start_is_fitted_sharp_not_as_its_binned_average() {
    // Noise-free cubic data (κ 0.89) from a layered start whose interface (43.5 mm) falls mid-bin:
    // solved from that bin's average spread flat over it, the model's early interface is too wide
    // and S_r, D_r come out low (−0.35 %, −0.83 %); the start rebuilt sharp (the default `auto`
    // takes a binned layered frame as layered) leaves +0.12 %, +0.28 %.
    let (sr, dr) = (0.030, 0.030 / 29.6);
    let snaps = paper_problem(RefFlux::cubic(0.89), sr, dr, BINS * 8).solve(250);
    let data = noisy(&snaps, 31, 0.001);
    let fit_with = |initial: fit::InitialChoice| {
        let mut s = FitParams::new(ModelChoice::Cubic);
        s.amplitude = Some(amplitude());
        s.initial = initial;
        fit::fit_profiles(&data, &s.validate().unwrap(), &ProgressBar::hidden()).unwrap().best().clone()
    };
    let sharp = fit_with(fit::InitialChoice::Auto);
    let flat = fit_with(fit::InitialChoice::Measured);
    let start = sharp.initial.clone().expect("a profile fit records its start");
    assert_eq!(start.kind, "layered", "{start:?}");
    assert!((start.interface.unwrap() - 0.5 * H_MM).abs() < 1e-6, "{start:?}");
    let bias = |f: &fit::ModelFit| (f.sr.value / sr - 1.0, f.dr.value / dr - 1.0);
    let (b_sharp, b_flat) = (bias(&sharp), bias(&flat));
    eprintln!("S_r, D_r bias: sharp start {b_sharp:+.4?}, flat start {b_flat:+.4?}");
    assert!(b_sharp.0.abs() < 0.002 && b_sharp.1.abs() < 0.005, "{b_sharp:?}");
    assert!(b_flat.0 < -0.002 && b_flat.1 < -0.005, "{b_flat:?}");
}

#[test]
#[ignore = "40 fits of each case, ~1.5 min: cargo test --release --test theory_independent -- --ignored --nocapture"]
fn error_bars_cover_on_the_reference_solvers_data() {
    // Coverage of the reported 2σ intervals over seeds of counting noise on one reference solution
    // per case. The noise is independent between bins and cycles, its variance following φ; without
    // ν columns the fit is unweighted, with the sandwich's bars. `REF_SEEDS` sets the number of
    // seeds (default 40), `REF_CELLS` the reference's cells a bin (default 8), `REF_REFINE` the
    // fit's (its default 4), `REF_NOISE` a factor on the noise's σ (`REF_NOISE=0.001 REF_SEEDS=1`:
    // the bias without noise; the spread column is then empty).
    fn env<T: std::str::FromStr>(name: &str, least: T) -> Option<T>
    where
        T: PartialOrd + std::fmt::Display + Copy,
    {
        let v = std::env::var(name).ok()?;
        let x: T = v.parse().unwrap_or_else(|_| panic!("{name}={v}: not a number"));
        assert!(x >= least, "{name}={v}: at least {least}");
        Some(x)
    }
    let seeds = env::<u64>("REF_SEEDS", 1).unwrap_or(40);
    let per = env::<usize>("REF_CELLS", 1).unwrap_or(8);
    let refine = env::<usize>("REF_REFINE", 1);
    let scale = env::<f64>("REF_NOISE", 0.0).unwrap_or(1.0);
    let cases = [
        ("quadratic, S_r 0.016, S_r/D_r 20.9", RefFlux::Quadratic, 0.016, 0.016 / 20.9, None),
        ("cubic κ 0.89, S_r 0.030, S_r/D_r 29.6", RefFlux::cubic(0.89), 0.030, 0.030 / 29.6, Some(0.89)),
    ];
    eprintln!(
        "| case | chosen as imposed | S_r − imposed (mean ± sd) | mean σ S_r | 2σ coverage S_r | D_r − imposed | mean σ D_r | 2σ coverage D_r | 2σ coverage κ |"
    );
    eprintln!("|---|---|---|---|---|---|---|---|---|");
    for (name, flux, sr, dr, kappa) in cases {
        let snaps = paper_problem(flux, sr, dr, BINS * per).solve(250);
        let want = if kappa.is_some() { FluxKind::Cubic } else { FluxKind::Quadratic };
        let (mut chosen, mut rel_sr, mut rel_dr, mut sig_sr, mut sig_dr) =
            (0, vec![], vec![], vec![], vec![]);
        let (mut cov_sr, mut cov_dr, mut cov_k) = (0, 0, 0);
        for seed in 0..seeds {
            let report = fit_auto(&noisy(&snaps, 1000 + seed, scale), refine);
            chosen += (report.best().kind == want) as usize;
            let f = report.fits.iter().find(|f| f.kind == want).unwrap();
            rel_sr.push(f.sr.value / sr - 1.0);
            rel_dr.push(f.dr.value / dr - 1.0);
            sig_sr.push(f.sr.sigma / sr);
            sig_dr.push(f.dr.sigma / dr);
            cov_sr += ((f.sr.value - sr).abs() <= 2.0 * f.sr.sigma) as usize;
            cov_dr += ((f.dr.value - dr).abs() <= 2.0 * f.dr.sigma) as usize;
            if let (Some(k), Some(e)) = (kappa, f.kappa) {
                cov_k += ((e.value - k).abs() <= 2.0 * e.sigma) as usize;
            }
        }
        let stats = |v: &[f64]| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0)).sqrt())
        };
        let pct = |c: usize| 100.0 * c as f64 / seeds as f64;
        let ((ms, ss), (md, sd)) = (stats(&rel_sr), stats(&rel_dr));
        eprintln!(
            "| {name} | {:.0} % | {:+.2} % ± {:.2} % | {:.2} % | {:.0} % | {:+.2} % ± {:.2} % | {:.2} % | {:.0} % | {} |",
            pct(chosen),
            100.0 * ms,
            100.0 * ss,
            100.0 * stats(&sig_sr).0,
            pct(cov_sr),
            100.0 * md,
            100.0 * sd,
            100.0 * stats(&sig_dr).0,
            pct(cov_dr),
            kappa.map_or("—".to_string(), |_| format!("{:.0} %", pct(cov_k)))
        );
        assert!(pct(chosen) >= 90.0, "{name}: the imposed model chosen in {:.0} %", pct(chosen));
    }
}

// ------------------------------------------------------------ segregation times

/// The demo campaign's kinematics (pipelines/demo_campaign.toml): cubic κ = 0.6, S_r = 0.06,
/// S_r/D_r = 276, θ_max = 30° (Ĥ = 1/tan 30°), at its five Φ; each time's 1σ the share of t_s the
/// campaign's own errors were (first passage for the near-intruders, bootstrap for the mixtures).
const TIMES_KAPPA: f64 = 0.6;
const TIMES_SR: f64 = 0.06;
const TIMES_RATIO: f64 = 276.0;
const TIMES_PHI: [f64; 5] = [0.05, 0.25, 0.5, 0.75, 0.95];
const TIMES_REL_SIGMA: [f64; 5] = [0.09, 0.007, 0.01, 0.018, 0.08];

/// t_s (cycles) by the reference solver: the last time either species' centre of mass is farther
/// than `tol` × its total travel from its final value, linearly interpolated between cycles.
fn reference_time(phi: f64, tol: f64) -> f64 {
    let height = 1.0 / 30f64.to_radians().tan();
    let cells = 200;
    let p = RefProblem {
        flux: RefFlux::cubic(TIMES_KAPPA),
        sr: TIMES_SR,
        dr: TIMES_SR / TIMES_RATIO,
        height,
        cells,
        start: refsolve::layered(cells, phi),
    };
    let snaps = p.solve(400);
    let dz = height / cells as f64;
    let com: Vec<(f64, f64)> = snaps
        .iter()
        .map(|s| {
            let (mut ms, mut ml, mut zs, mut zl) = (0.0, 0.0, 0.0, 0.0);
            for (i, &v) in s.iter().enumerate() {
                let z = (i as f64 + 0.5) * dz;
                (ms, ml, zs, zl) = (ms + v, ml + 1.0 - v, zs + z * v, zl + z * (1.0 - v));
            }
            (zs / ms, zl / ml)
        })
        .collect();
    let last = snaps.len() - 1;
    let change: f64 = snaps[last].iter().zip(&snaps[last - 1]).map(|(a, b)| (a - b).abs()).sum::<f64>() * dz;
    assert!(change < 1e-7, "Φ = {phi}: not steady after 400 cycles ({change})");
    let (end, start) = (com[last], com[0]);
    let band = (tol * (start.0 - end.0).abs(), tol * (start.1 - end.1).abs());
    let dist = |c: (f64, f64)| ((c.0 - end.0).abs() - band.0).max((c.1 - end.1).abs() - band.1);
    let i = com.iter().rposition(|&c| dist(c) > 0.0).expect("starts outside its band");
    // Each species crosses into its band between cycles i and i + 1: the later crossing.
    let cross = |a: f64, b: f64, e: f64, w: f64| {
        let (da, db) = ((a - e).abs() - w, (b - e).abs() - w);
        if da > 0.0 && db <= 0.0 { da / (da - db) } else { 0.0 }
    };
    let (a, b) = (com[i], com[i + 1]);
    i as f64 + cross(a.0, b.0, end.0, band.0).max(cross(a.1, b.1, end.1, band.1))
}

/// The times fit's settings; `cells` of the fit's solver (its default 100).
fn times_settings(kind: FluxKind, cells: usize) -> fit::TimesFitSettings {
    let mut p = fit::TimesFitParams::new(kind, TIMES_RATIO, 1.0 / 30f64.to_radians().tan());
    p.tol = 0.05;
    p.cells = cells;
    p.validate().unwrap()
}

#[test]
fn segregation_times_agree_with_the_reference_solver_and_carry_their_errors() {
    // Half the default cells keep the suite fast (two fits); the times still agree within 1 %.
    const CELLS: usize = 50;
    let settings = times_settings(FluxKind::Cubic, CELLS);
    let truth: Vec<f64> = TIMES_PHI.iter().map(|&p| reference_time(p, 0.05)).collect();
    let flux = Flux::cubic(TIMES_KAPPA, Normalisation::Amplitude).unwrap();
    let ours = fit::segregation_times(&TIMES_PHI, &flux, TIMES_SR, &settings).unwrap();
    for ((p, a), b) in TIMES_PHI.iter().zip(&truth).zip(&ours) {
        assert!((b / a - 1.0).abs() < 0.01, "Φ = {p}: rims {b:.3} against the reference's {a:.3} cycles");
    }
    // Fitted to the reference's times with the errors a campaign has: the imposed values back, and
    // bars from those errors, not from the (here vanishing) scatter about the fit.
    let data: Vec<(f64, f64)> = TIMES_PHI.iter().copied().zip(truth.iter().copied()).collect();
    let sigma: Vec<f64> = truth.iter().zip(TIMES_REL_SIGMA).map(|(t, r)| t * r).collect();
    let fit_with = |errors: &[f64]| {
        fit::fit_segregation_times(&data, Some(errors), &settings, &ProgressBar::hidden()).unwrap()
    };
    let f = fit_with(&sigma);
    let k = f.kappa.unwrap();
    eprintln!(
        "noise-free: S_r {} ± {}, κ {} ± {}, χ² {:.2e}",
        f.sr.value, f.sr.sigma, k.value, k.sigma, f.rss
    );
    assert_eq!(f.errors.covariance, fit::Covariance::GivenErrors);
    assert!((f.sr.value / TIMES_SR - 1.0).abs() < 0.01 && (k.value - TIMES_KAPPA).abs() < 0.02, "{f:?}");
    assert!(f.rss < 0.5, "{f:?}");
    // Known errors: BIC = χ² + k ln n.
    assert!((f.bic - (f.rss + 2.0 * 5f64.ln())).abs() < 1e-9, "{f:?}");
    // The noise-free χ² would have shrunk σ̂²(JᵀJ)⁻¹ to nearly nothing; the bars are the errors'
    // (over 40 noisy seeds κ scattered by 0.72 of this σ, `segregation_time_fits_cover_…`).
    assert!((0.015..0.06).contains(&k.sigma) && f.sr.sigma > 1e-3 * TIMES_SR, "{f:?}");
    // Errors twice as large: bars twice as wide (σ̂²(JᵀJ)⁻¹ does not move with the errors).
    let g = fit_with(&sigma.iter().map(|e| 2.0 * e).collect::<Vec<f64>>());
    let gk = g.kappa.unwrap();
    assert!((gk.sigma / k.sigma - 2.0).abs() < 0.05 && (g.sr.sigma / f.sr.sigma - 2.0).abs() < 0.05, "{g:?}");
}

#[test]
#[ignore = "40 noisy fits, ~3 min: cargo test --release --test theory_independent time_fits_cover -- --ignored --nocapture"]
fn segregation_time_fits_cover_the_imposed_kinematics() {
    // Coverage of the times fit's 2σ intervals over seeds of Gaussian noise, each time's σ as in
    // the demo campaign, on the reference solver's times. `REF_SEEDS` sets the number of seeds.
    let seeds: u64 = std::env::var("REF_SEEDS").ok().and_then(|v| v.parse().ok()).unwrap_or(40);
    let truth: Vec<f64> = TIMES_PHI.iter().map(|&p| reference_time(p, 0.05)).collect();
    let sigma: Vec<f64> = truth.iter().zip(TIMES_REL_SIGMA).map(|(t, r)| t * r).collect();
    let s = times_settings(FluxKind::Cubic, 100);
    let (mut cov_sr, mut cov_k, mut pulls_k, mut chi2) = (0, 0, vec![], vec![]);
    // What σ̂²(JᵀJ)⁻¹ alone, the bars before 2026-12-25, would have covered with the same fits.
    let (mut old_sr, mut old_k) = (0, 0);
    for seed in 0..seeds {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7000 + seed);
        let data: Vec<(f64, f64)> = TIMES_PHI
            .iter()
            .zip(truth.iter().zip(&sigma))
            .map(|(&p, (&t, &e))| {
                // Box–Muller: a standard normal from two uniforms.
                let (u, v): (f64, f64) = (rng.random(), rng.random());
                (p, t + e * (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos())
            })
            .collect();
        let f = fit::fit_segregation_times(&data, Some(&sigma), &s, &ProgressBar::hidden()).unwrap();
        let k = f.kappa.unwrap();
        cov_sr += ((f.sr.value - TIMES_SR).abs() <= 2.0 * f.sr.sigma) as usize;
        cov_k += ((k.value - TIMES_KAPPA).abs() <= 2.0 * k.sigma) as usize;
        pulls_k.push((k.value - TIMES_KAPPA) / k.sigma);
        chi2.push(f.rss);
        let shrink = ((f.rss / 3.0) / (f.rss / 3.0).max(1.0)).sqrt();
        old_sr += ((f.sr.value - TIMES_SR).abs() <= 2.0 * shrink * f.sr.sigma) as usize;
        old_k += ((k.value - TIMES_KAPPA).abs() <= 2.0 * shrink * k.sigma) as usize;
    }
    let pct = |c: usize| 100.0 * c as f64 / seeds as f64;
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    eprintln!(
        "{seeds} seeds: 2σ coverage S_r {:.0} %, κ {:.0} % (with σ̂²(JᵀJ)⁻¹ alone {:.0} %, {:.0} %); RMS pull κ {:.2}; mean χ² {:.2} (3 dof)",
        pct(cov_sr),
        pct(cov_k),
        pct(old_sr),
        pct(old_k),
        rms(&pulls_k),
        chi2.iter().sum::<f64>() / seeds as f64
    );
    assert!(pct(cov_sr) >= 90.0 && pct(cov_k) >= 90.0);
}
