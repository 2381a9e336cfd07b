//! End to end from synthetic experiments to the segregation theory: a series moved by known
//! S_r, D_r, κ (the continuum drive of `synth::series`), rendered, located, coarse-grained into
//! φ(z, t) and fitted; the fit must recover the parameters and choose the right model.

use indicatif::ProgressBar;
use rims::fields::{Kernel, ProfileSettings, frame_profiles};
use rims::geometry::{BoxMm, VoxelSize};
use rims::locate::{LocateSettings, Locator};
use rims::synth::series::{Experiment, SeriesSettings, make_series};
use rims::synth::{Effects, PackSettings, SceneSettings};
use rims::table::{Particle, Positions, Profiles};
use rims::theory::FluxKind;
use rims::theory::fit::{ErrorBars, FitParams, FitReport, ModelChoice, NoiseModel, fit_profiles};

fn env(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn scene() -> SceneSettings {
    let l = env("E2E_L", 40.0);
    let h = env("E2E_H", 40.0);
    SceneSettings {
        seed: env("E2E_SEED", 11.0) as u64,
        voxel: VoxelSize::isotropic(0.25).unwrap(),
        packing: PackSettings {
            fraction: env("E2E_FRACTION", 0.45),
            mixed: env("E2E_MIXED", 0.0) > 0.0,
            ..PackSettings::new(
                BoxMm::new(l, l, h).unwrap(),
                env("E2E_DS", 2.0),
                2.0 * env("E2E_DS", 2.0),
                0.5,
            )
        },
        effects: Effects::default(),
    }
}

fn profiles(positions: &Positions, bx: BoxMm, bin: f64) -> Profiles {
    let ps = ProfileSettings::new(bx, bin, Kernel::Slab).unwrap();
    let frames = frame_profiles(positions, &ps, &ProgressBar::hidden()).unwrap();
    Profiles::new(frames.iter().flat_map(|f| f.rows()).collect())
}

fn fit(table: &Profiles, h: f64) -> FitReport {
    let l = env("E2E_L", 40.0);
    fit_margin(table, h, l * l, env("E2E_MARGIN", 0.0))
}

fn every(t: &Positions, k: u32) -> Positions {
    Positions::new(t.rows.iter().filter(|p| p.frame % k == 0).cloned().collect())
}

fn report(r: &FitReport) -> String {
    r.fits
        .iter()
        .map(|f| {
            format!(
                "{:?}: S_r {:.4} ± {:.4}, D_r {:.5} ± {:.5}, κ {:?}, rss {:.3} n {} bic {:.1}",
                f.kind,
                f.sr.value,
                f.sr.sigma,
                f.dr.value,
                f.dr.sigma,
                f.kappa.map(|k| k.value),
                f.rss,
                f.n,
                f.bic
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
        + &format!("\nchosen {:?}", r.best().kind)
}

/// The coverage seeds' experiment: the quadratic series of `scene()` (seed 100 + `seed`), 61
/// cycles at S_r = `sr`, D_r = `dr`, θ_max 30°; with its box.
fn quadratic_series(seed: u64, sr: f64, dr: f64) -> (Experiment, BoxMm) {
    let mut sc = scene();
    sc.seed = 100 + seed;
    let bx = sc.packing.box_mm;
    let a = bx.lz() * 30f64.to_radians().tan();
    let series = SeriesSettings {
        flux: FluxKind::Quadratic,
        sr,
        theta_max_deg: 30.0,
        rms_step: (6.0 * dr * a * a).sqrt(),
        ..SeriesSettings::new(61)
    };
    (make_series(&sc, &series, &ProgressBar::hidden()).unwrap(), bx)
}

/// The scene of the end-to-end fits: 80 × 80 × 40 mm, d 2 / 4 mm, Φ 0.5 layered (large below),
/// solid fraction 0.45, 0.3 mm voxels (d_s = 6.7 voxels), the default imaging effects.
fn fit_scene(seed: u64) -> SceneSettings {
    SceneSettings {
        seed,
        voxel: VoxelSize::isotropic(0.3).unwrap(),
        packing: PackSettings {
            fraction: 0.45,
            ..PackSettings::new(BoxMm::new(80.0, 80.0, 40.0).unwrap(), 2.0, 4.0, 0.5)
        },
        effects: Effects::default(),
    }
}

/// Known kinematics on top of `base`: the cubic flux for κ > 0 (else the quadratic), S_r, θ_max =
/// 30°, and D_r through the RMS step for A = `a` mm.
fn kinematics(kappa: f64, sr: f64, dr: f64, a: f64, base: SeriesSettings) -> SeriesSettings {
    SeriesSettings {
        flux: if kappa > 0.0 { FluxKind::Cubic } else { FluxKind::Quadratic },
        kappa,
        sr,
        theta_max_deg: 30.0,
        rms_step: (6.0 * dr * a * a).sqrt(),
        ..base
    }
}

/// Known kinematics: S_r = 0.05, S_r/D_r = 10, θ_max = 30° (A = 23.1 mm), 61 cycles.
fn fit_series(kappa: f64) -> SeriesSettings {
    kinematics(kappa, 0.05, 0.005, 40.0 * 30f64.to_radians().tan(), SeriesSettings::new(61))
}

/// Render and locate every `k`-th cycle (frame = cycle).
fn locate_every(exp: &Experiment, sc: &SceneSettings, k: usize) -> Positions {
    let loc =
        Locator::new(exp.grid(sc), LocateSettings { diameters: [2.0, 4.0], ..Default::default() }).unwrap();
    let mut rows: Vec<Particle> = Vec::new();
    for frame in (0..exp.cycles.len()).step_by(k) {
        let volume = exp.render_cycle(frame, sc, &ProgressBar::hidden()).unwrap();
        let found = loc.locate(volume, &ProgressBar::hidden()).unwrap();
        rows.extend(found.particles.into_iter().map(|mut p| {
            p.frame = frame as u32;
            p
        }));
    }
    Positions::new(rows)
}

/// The error bars of the fits: `E2E_ERRORS=sandwich` for the residuals' alone, else the parametric
/// bootstrap of the dynamics (`E2E_REPLICATES`, default the library's).
fn error_bars() -> ErrorBars {
    match std::env::var("E2E_ERRORS").as_deref() {
        Ok("sandwich") => ErrorBars::Sandwich,
        _ => ErrorBars::Bootstrap,
    }
}

/// The noise model of the fits: `E2E_NOISE=constant` for ordinary least squares, else counts.
fn noise() -> NoiseModel {
    match std::env::var("E2E_NOISE").as_deref() {
        Ok("constant") => NoiseModel::Constant,
        _ => NoiseModel::Counts,
    }
}

/// Fit with `fit.model = auto` (or `model`) over the cross-section `area` (mm²) and the wall margin `margin`.
fn fit_margin(table: &Profiles, h: f64, area: f64, margin: f64) -> FitReport {
    fit_model(table, h, area, margin, ModelChoice::Auto)
}

fn fit_model(table: &Profiles, h: f64, area: f64, margin: f64, model: ModelChoice) -> FitReport {
    fit_seeded(table, h, area, margin, model, error_bars(), FitParams::default().bootstrap_seed)
}

/// [`fit_model`] with the error bars `bars` and the bootstrap's seed `boot_seed`.
fn fit_seeded(
    table: &Profiles,
    h: f64,
    area: f64,
    margin: f64,
    model: ModelChoice,
    bars: ErrorBars,
    boot_seed: u64,
) -> FitReport {
    let mut p = FitParams::new(model)
        .for_diameters([env("E2E_DS", 2.0), 2.0 * env("E2E_DS", 2.0)])
        .for_cross_section(area);
    p.noise = noise();
    p.error_bars = bars;
    p.bootstrap_seed = boot_seed;
    if let Ok(r) = std::env::var("E2E_REPLICATES") {
        p.bootstrap_replicates = r.parse().unwrap();
    }
    p.wall_margin = Some(margin);
    p.theta_max = 30.0;
    p.fill_height = Some(h);
    fit_profiles(table, &p.validate().unwrap(), &ProgressBar::hidden()).unwrap()
}

fn rel(v: f64, truth: f64) -> f64 {
    v / truth - 1.0
}

/// Render → locate → φ(z, t) → fit, for one κ; returns (fit of located, fit of truth).
fn end_to_end(kappa: f64) -> (FitReport, FitReport) {
    let sc = fit_scene(5);
    let bx = sc.packing.box_mm;
    let t0 = std::time::Instant::now();
    let exp = make_series(&sc, &fit_series(kappa), &ProgressBar::hidden()).unwrap();
    let t1 = std::time::Instant::now();
    let located = locate_every(&exp, &sc, 5);
    let t2 = std::time::Instant::now();
    let margin = 1.5 * sc.packing.d_large;
    let measured = fit_margin(&profiles(&located, bx, 1.0), bx.lz(), bx.lx() * bx.ly(), margin);
    let truth = fit_margin(&profiles(&every(&exp.truth(), 5), bx, 1.0), bx.lz(), bx.lx() * bx.ly(), margin);
    eprintln!(
        "κ = {kappa}: {} spheres, series {:.1} s, render + locate {} frames {:.1} s, fits {:.1} s\nlocated:\n{}\ntruth:\n{}",
        exp.cycles[0].len(),
        (t1 - t0).as_secs_f64(),
        located.n_frames(),
        (t2 - t1).as_secs_f64(),
        t2.elapsed().as_secs_f64(),
        report(&measured),
        report(&truth)
    );
    (measured, truth)
}

#[test]
// Heavy (13 stacks rendered and located, ~5 min each on two cores): run with `--ignored`.
#[ignore]
fn cubic_series_recovers_its_parameters_and_the_cubic_is_chosen() {
    let (measured, _) = end_to_end(0.89);
    let best = measured.best();
    assert_eq!(best.kind, FluxKind::Cubic, "{}", report(&measured));
    let k = best.kappa.unwrap().value;
    for (name, err) in
        [("S_r", rel(best.sr.value, 0.05)), ("D_r", rel(best.dr.value, 0.005)), ("κ", rel(k, 0.89))]
    {
        assert!(err.abs() < 0.10, "{name} off by {:+.1} %\n{}", 100.0 * err, report(&measured));
    }
}

#[test]
// Heavy (13 stacks rendered and located, ~5 min each on two cores): run with `--ignored`.
#[ignore]
fn quadratic_series_recovers_its_parameters_and_the_quadratic_is_chosen() {
    let (measured, _) = end_to_end(0.0);
    let best = measured.best();
    assert_eq!(best.kind, FluxKind::Quadratic, "{}", report(&measured));
    for (name, err) in [("S_r", rel(best.sr.value, 0.05)), ("D_r", rel(best.dr.value, 0.005))] {
        assert!(err.abs() < 0.10, "{name} off by {:+.1} %\n{}", 100.0 * err, report(&measured));
    }
}

/// The spread and bias of the truth-level fit over seeds (ignored: ~5 s per seed). Quadratic,
/// S_r = 0.05, S_r/D_r = 10, in the box of `scene()` (default 40 × 40 × 40 mm, ~3,900 spheres);
/// E2E_SEEDS, E2E_MARGIN (wall margin, mm), E2E_L, E2E_H, E2E_SR, E2E_RATIO, E2E_SWEEPS, E2E_SKIP
/// (first frame kept) vary it. Measured (6 seeds): margin 4 or 6 mm S_r +4.2 %, D_r −0.8 % ± 1.2 %
/// (sd); 8 mm +4.2 %, −2.3 %. S_r/D_r = 30: D_r +12 %; 100: +41 % (the interface is thinner than a
/// sphere).
#[test]
#[ignore]
fn seed_spread_of_the_truth_level_fit() {
    let seeds = env("E2E_SEEDS", 4.0) as u64;
    let mut sum: std::collections::BTreeMap<(u32, i64), (f64, usize)> = Default::default();
    let mut h = 0.0;
    for seed in 1..=seeds {
        let mut sc = scene();
        sc.seed = seed;
        let bx = sc.packing.box_mm;
        h = bx.lz();
        let a = bx.lz() * 30f64.to_radians().tan();
        let (sr, dr) = (env("E2E_SR", 0.05), env("E2E_SR", 0.05) / env("E2E_RATIO", 10.0));
        let series = SeriesSettings {
            flux: FluxKind::Quadratic,
            sr,
            theta_max_deg: 30.0,
            rms_step: (6.0 * dr * a * a).sqrt(),
            relax_sweeps: env("E2E_SWEEPS", 2000.0) as usize,
            ..SeriesSettings::new(61)
        };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        let skip = env("E2E_SKIP", 0.0) as u32;
        let table = profiles(&every(&exp.truth(), 4), bx, 1.0);
        let table = Profiles::new(table.rows.into_iter().filter(|r| r.frame >= skip).collect());
        let single = fit(&table, h);
        eprintln!("seed {seed}: S_r {:.4} D_r {:.5}", single.fits[0].sr.value, single.fits[0].dr.value);
        for r in &table.rows {
            let e = sum.entry((r.frame, (r.z * 1000.0).round() as i64)).or_insert((0.0, 0));
            if let Some(p) = r.phi {
                e.0 += p;
                e.1 += 1;
            }
        }
    }
    let rows = sum
        .into_iter()
        .map(|((f, z), (s, n))| rims::table::ProfileRow {
            frame: f,
            z: z as f64 / 1000.0,
            phi: (n > 0).then(|| s / n as f64),
            nu_small: None,
            nu_large: None,
        })
        .collect();
    let r = fit(&Profiles::new(rows), h);
    eprintln!("average of {seeds} seeds:\n{}", report(&r));
    let (sr, dr) = (env("E2E_SR", 0.05), env("E2E_SR", 0.05) / env("E2E_RATIO", 10.0));
    assert!(
        rel(r.fits[0].sr.value, sr).abs() < 0.1 && rel(r.fits[0].dr.value, dr).abs() < 0.1,
        "{}",
        report(&r)
    );
}

/// Coverage of the fitted error bars over seeds of synthetic truth (the spheres' true positions,
/// slab profiles in 1 mm bins, a 6 mm wall margin, every 4th of 61 cycles): the 2σ intervals of S_r
/// and D_r must contain the imposed values in 90–98 % of the seeds. `E2E_SEEDS` (default 20),
/// `E2E_RATIO` (S_r/D_r, default 10), `E2E_NOISE` (`constant` for unweighted fits). Prints one line
/// per seed and the coverage, also of the same spheres' profiles at their continuum heights ζ
/// ([`sphere_profiles`]), where the series' continuum is defined (the same heights as z outside the
/// wall layers; until the wall layers the whole-height map put S_r about 3 % high at z,
/// [`bias_decomposition`]); the assertion is on the slab profiles, what a user measures.
#[test]
#[ignore]
fn error_bars_cover_the_imposed_values() {
    let seeds = env("E2E_SEEDS", 20.0) as u64;
    let first = env("E2E_FIRST_SEED", 1.0) as u64;
    let (sr, dr) = (env("E2E_SR", 0.05), env("E2E_SR", 0.05) / env("E2E_RATIO", 10.0));
    // [slab profiles at z, the same at ζ] × [S_r, D_r]: seeds whose 2σ interval holds the truth,
    // and per seed (relative error, relative σ, relative σ of the sandwich alone).
    let mut inside = [[0usize; 2]; 2];
    let mut errs: [[Vec<(f64, f64, f64)>; 2]; 2] = Default::default();
    let mut fit_time = 0.0;
    for seed in first..first + seeds {
        let (exp, bx) = quadratic_series(seed, sr, dr);
        let tables = [profiles(&every(&exp.truth(), 4), bx, 1.0), sphere_profiles(&exp, 4, 1.0, true, true)];
        for (which, (table, count)) in tables.iter().zip(&mut inside).enumerate() {
            let t0 = std::time::Instant::now();
            // The quadratic alone: it is the model of the truth, and `auto` fits it alike. Each seed's
            // bootstrap on streams of its own: with one bootstrap seed for all, every experiment's
            // replicates drew the same numbers and the bars' own sampling error (±11 % at 40
            // replicates) was one error shared by all seeds, not averaged over them.
            let r = fit_seeded(
                table,
                bx.lz(),
                bx.lx() * bx.ly(),
                6.0,
                ModelChoice::Quadratic,
                error_bars(),
                seed,
            );
            fit_time += t0.elapsed().as_secs_f64();
            let q = &r.fits[0];
            let (s_ok, d_ok) =
                ((q.sr.value - sr).abs() < 2.0 * q.sr.sigma, (q.dr.value - dr).abs() < 2.0 * q.dr.sigma);
            count[0] += usize::from(s_ok);
            count[1] += usize::from(d_ok);
            let boot = q.errors.bootstrap;
            let sandwich = |rel: Option<f64>, own: f64| rel.unwrap_or(own);
            errs[which][0].push((
                rel(q.sr.value, sr),
                q.sr.sigma / sr,
                sandwich(boot.map(|b| b.sr_rel_sigma_sandwich * q.sr.value / sr), q.sr.sigma / sr),
            ));
            errs[which][1].push((
                rel(q.dr.value, dr),
                q.dr.sigma / dr,
                sandwich(boot.map(|b| b.dr_rel_sigma_sandwich * q.dr.value / dr), q.dr.sigma / dr),
            ));
            eprintln!(
                "seed {seed} {}: S_r {:.5} ± {:.5} ({:+.2} %, {}) D_r {:.6} ± {:.6} ({:+.1} %, {}){}",
                ["z", "ζ"][which],
                q.sr.value,
                q.sr.sigma,
                100.0 * rel(q.sr.value, sr),
                if s_ok { "in" } else { "out" },
                q.dr.value,
                q.dr.sigma,
                100.0 * rel(q.dr.value, dr),
                if d_ok { "in" } else { "out" },
                boot.map_or(String::new(), |b| format!(
                    " | bootstrap S_r ±{:.2} % (sandwich ±{:.2} %) shift {:+.2} %, D_r ±{:.1} % (±{:.1} %) shift {:+.1} %",
                    100.0 * b.sr_rel_sigma_replicates,
                    100.0 * b.sr_rel_sigma_sandwich,
                    100.0 * b.sr_rel_shift,
                    100.0 * b.dr_rel_sigma_replicates,
                    100.0 * b.dr_rel_sigma_sandwich,
                    100.0 * b.dr_rel_shift
                ))
            );
        }
    }
    let cover = |n: usize| n as f64 / seeds as f64;
    let ms = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0).max(1.0)).sqrt())
    };
    for (which, c) in inside.iter().enumerate() {
        let mut line = format!("profiles at {}:", ["z (slab)", "ζ (continuum heights)"][which]);
        for (p, name) in ["S_r", "D_r"].iter().enumerate() {
            let e = &errs[which][p];
            let (m, sd) = ms(&e.iter().map(|x| x.0).collect::<Vec<_>>());
            let (sig, _) = ms(&e.iter().map(|x| x.1).collect::<Vec<_>>());
            let (sand, _) = ms(&e.iter().map(|x| x.2).collect::<Vec<_>>());
            // (fit − truth)/σ over the seeds: sd 1 where the bars are as wide as the scatter; a
            // sharper check than 20 seeds' coverage, whose binomial sd is ±5 points.
            let (zm, zsd) = ms(&e.iter().map(|x| x.0 / x.1).collect::<Vec<_>>());
            line += &format!(
                " {name} {:+.2} % ± {:.2} % (sd), mean σ {:.2} % (sandwich {:.2} %), error/σ {zm:+.2} ± {zsd:.2}, 2σ coverage {:.0} %;",
                100.0 * m,
                100.0 * sd,
                100.0 * sig,
                100.0 * sand,
                100.0 * cover(c[p])
            );
        }
        eprintln!("{seeds} seeds from {first}, {line}");
    }
    eprintln!("fits: {:.1} s each (mean over {} fits)", fit_time / (2 * seeds) as f64, 2 * seeds);
    let (cs, cd) = (cover(inside[0][0]), cover(inside[0][1]));
    assert!((0.9..=0.98).contains(&cs) && (0.9..=0.98).contains(&cd), "coverage S_r {cs}, D_r {cd}");
}

/// The recovery of S_r, D_r and κ at truth level over a grid of Péclet number S_r/D_r and κ (the
/// issue's table): the spheres' true positions of `scene()` (40 mm box, ~3,900 spheres, 2/4 mm),
/// every 4th of 61 cycles, S_r = 0.03 (`E2E_SR`), θ_max = 30°, slab profiles in 1 mm bins, a 6 mm
/// wall margin, `fit.model = auto`. Prints one CSV row per case (`E2E_SEEDS` seeds, default 2);
/// asserts nothing: it is the measurement (README, "Recovery over Péclet and κ").
#[test]
#[ignore]
fn pe_kappa_recovery_grid() {
    let seeds = env("E2E_SEEDS", 2.0) as u64;
    let sr = env("E2E_SR", 0.03);
    println!(
        "pe,kappa,seed,followed,chosen,sr_ratio,sr_sigma_rel,dr_ratio,dr_sigma_rel,kappa_fit,kappa_sigma"
    );
    for pe in [5.0, 10.0, 30.0, 100.0, 200.0] {
        for kappa in [0.0, 0.5, 0.89] {
            for seed in 1..=seeds {
                let mut sc = scene();
                sc.seed = 200 + seed;
                let bx = sc.packing.box_mm;
                let a = bx.lz() * 30f64.to_radians().tan();
                let dr = sr / pe;
                let series =
                    kinematics(kappa, sr, dr, a, SeriesSettings::for_diameter(61, sc.packing.d_small));
                let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
                let followed = exp.followed().map_or(f64::NAN, |f| f.ratio());
                let table = profiles(&every(&exp.truth(), 4), bx, 1.0);
                let r = fit_margin(&table, bx.lz(), bx.lx() * bx.ly(), 6.0);
                let b = r.best();
                let (k, ks) = b.kappa.map_or((f64::NAN, f64::NAN), |k| (k.value, k.sigma));
                println!(
                    "{pe},{kappa},{seed},{followed:.3},{:?},{:.3},{:.3},{:.3},{:.3},{k:.3},{ks:.3}",
                    b.kind,
                    b.sr.value / sr,
                    b.sr.sigma / b.sr.value,
                    b.dr.value / dr,
                    b.dr.sigma / b.dr.value,
                );
            }
        }
    }
}

/// φ(z, t) of every `k`-th cycle from the spheres themselves, without the slab code: each sphere's
/// volume at its centre (`slab` false) or spread over its height (`slab` true), at its centre height
/// z or at its continuum height ζ (`zeta`: the series' wall map, the identity outside the wall
/// layers). Bins of `bin` mm; ν in volume fractions of the box's slabs.
fn sphere_profiles(exp: &Experiment, k: usize, bin: f64, zeta: bool, slab: bool) -> Profiles {
    let (h, lx, ly) = (exp.box_mm.lz(), exp.box_mm.lx(), exp.box_mm.ly());
    let nb = (h / bin).round() as usize;
    let mut rows = Vec::new();
    for (f, spheres) in exp.cycles.iter().enumerate().step_by(k) {
        let mut nu = [vec![0.0; nb], vec![0.0; nb]];
        for s in spheres {
            let r = s.radius;
            let u = if zeta { exp.continuum_height(s) } else { s.center[2] };
            let sp = usize::from(s.species == rims::table::Species::Large);
            if slab {
                let cum = |z: f64| {
                    let t = (z - u).clamp(-r, r);
                    std::f64::consts::PI * (r * r * t - t * t * t / 3.0)
                };
                let lo = ((u - r) / bin).floor().max(0.0) as usize;
                let hi = (((u + r) / bin).ceil() as usize).min(nb);
                for b in lo..hi {
                    nu[sp][b] += cum((b + 1) as f64 * bin) - cum(b as f64 * bin);
                }
            } else {
                let b = ((u / bin) as usize).min(nb - 1);
                nu[sp][b] += 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
            }
        }
        let vol = lx * ly * bin;
        // Bins no centre reaches (the walls, for centres at z) take the nearest bin's φ: the first
        // frame must have no gaps, and the wall margin leaves them out of the fit.
        let phi: Vec<Option<f64>> =
            (0..nb).map(|b| (nu[0][b] + nu[1][b] > 0.0).then(|| nu[0][b] / (nu[0][b] + nu[1][b]))).collect();
        let near = |b: usize| {
            (0..nb).filter(|&j| phi[j].is_some()).min_by_key(|&j| j.abs_diff(b)).and_then(|j| phi[j])
        };
        for b in 0..nb {
            let (s, l) = (nu[0][b] / vol, nu[1][b] / vol);
            rows.push(rims::table::ProfileRow {
                frame: f as u32,
                z: (b as f64 + 0.5) * bin,
                phi: near(b),
                nu_small: Some(s),
                nu_large: Some(l),
            });
        }
    }
    Profiles::new(rows)
}

/// Where the truth-level S_r bias comes from: the same series fitted from (a) the continuum that
/// drove it, (b) sphere volumes at their continuum heights ζ (the particles' following and noise
/// only), (c) at their centre heights z (adds the wall map, the identity outside the wall layers),
/// (d) spread over their height in ζ (adds finite size, no map), (e) the slab profiles of `fields` (both: what the test of
/// the error bars fits). Quadratic, S_r = 0.05, S_r/D_r = 10, the 40 mm box, every 4th of 61
/// cycles, 1 mm bins, 6 mm wall margin; `E2E_SEEDS` seeds (default 8). Prints mean and sd of the
/// relative errors per method; asserts nothing.
#[test]
#[ignore]
fn bias_decomposition() {
    let seeds = env("E2E_SEEDS", 8.0) as u64;
    let (sr, dr) = (env("E2E_SR", 0.05), env("E2E_SR", 0.05) / env("E2E_RATIO", 10.0));
    let names = [
        "continuum",
        "centres ζ",
        "centres z",
        "slab ζ",
        "slab z (fields)",
        "continuum, start ζ",
        "continuum, start slab",
    ];
    let mut errs = vec![Vec::new(); names.len()];
    let mut slabs: Vec<Profiles> = Vec::new();
    for seed in 1..=seeds {
        let (exp, bx) = quadratic_series(seed, sr, dr);
        let cont = exp.continuum_profiles().unwrap();
        let cells = cont.frames().next().unwrap().1.len();
        let per = cells / bx.lz().round() as usize;
        let cont = Profiles::new(
            cont.frames()
                .filter(|(f, _)| f % 4 == 0)
                .flat_map(|(f, rows)| {
                    rows.chunks(per)
                        .enumerate()
                        .map(move |(b, c)| rims::table::ProfileRow {
                            frame: f,
                            z: b as f64 + 0.5,
                            phi: Some(c.iter().map(|r| r.phi.unwrap()).sum::<f64>() / c.len() as f64),
                            nu_small: None,
                            nu_large: None,
                        })
                        .collect::<Vec<_>>()
                })
                .collect(),
        );
        // The continuum's later frames from the spheres' first frame (at ζ): the start alone.
        let centres0 = sphere_profiles(&exp, 4, 1.0, true, false);
        let start_zeta = Profiles::new(
            centres0
                .rows
                .iter()
                .filter(|r| r.frame == 0)
                .chain(cont.rows.iter().filter(|r| r.frame > 0))
                .map(|r| rims::table::ProfileRow { nu_small: None, nu_large: None, ..*r })
                .collect(),
        );
        let slab = profiles(&every(&exp.truth(), 4), bx, 1.0);
        // The continuum's later frames from the slab profiles' first frame: what the measured
        // start (each sphere's volume over its height) alone does to the fit.
        let start_slab = Profiles::new(
            slab.rows
                .iter()
                .filter(|r| r.frame == 0)
                .chain(cont.rows.iter().filter(|r| r.frame > 0))
                .map(|r| rims::table::ProfileRow { nu_small: None, nu_large: None, ..*r })
                .collect(),
        );
        let tables = [
            cont,
            sphere_profiles(&exp, 4, 1.0, true, false),
            sphere_profiles(&exp, 4, 1.0, false, false),
            sphere_profiles(&exp, 4, 1.0, true, true),
            slab,
            start_zeta,
            start_slab,
        ];
        slabs.push(tables[4].clone());
        let mut line = format!("seed {seed}:");
        for (i, t) in tables.iter().enumerate() {
            let mut p = FitParams::new(ModelChoice::Quadratic).for_diameters([2.0, 4.0]);
            p.noise = noise();
            p.wall_margin = Some(6.0);
            p.theta_max = 30.0;
            p.fill_height = Some(bx.lz());
            let r = fit_profiles(t, &p.validate().unwrap(), &ProgressBar::hidden()).unwrap();
            let q = &r.fits[0];
            errs[i].push((
                rel(q.sr.value, sr),
                rel(q.dr.value, dr),
                q.sr.sigma / q.sr.value,
                q.dr.sigma / q.dr.value,
            ));
            line += &format!(
                " | {}: S_r {:+.2} % D_r {:+.2} %",
                names[i],
                100.0 * rel(q.sr.value, sr),
                100.0 * rel(q.dr.value, dr)
            );
        }
        eprintln!("{line}");
    }
    let stats = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0).max(1.0)).sqrt();
        (m, sd)
    };
    noise_over_seeds(&slabs);
    for (name, e) in names.iter().zip(&errs) {
        let (ms, ss) = stats(&e.iter().map(|x| x.0).collect::<Vec<_>>());
        let (md, sd) = stats(&e.iter().map(|x| x.1).collect::<Vec<_>>());
        let (mss, _) = stats(&e.iter().map(|x| x.2).collect::<Vec<_>>());
        let (msd, _) = stats(&e.iter().map(|x| x.3).collect::<Vec<_>>());
        eprintln!(
            "{name:>16}: S_r {:+.2} % ± {:.2} % (sd; mean σ {:.2} %), D_r {:+.2} % ± {:.2} % (sd; mean σ {:.2} %)",
            100.0 * ms,
            100.0 * ss,
            100.0 * mss,
            100.0 * md,
            100.0 * sd,
            100.0 * msd
        );
    }
}

/// The noise of the slab profiles over seeds, against the counting model: per (frame, bin) the
/// seeds' variance of φ about their mean, by classes of the mean φ̄, over φ̄(1 − φ̄)·v(φ̄)/ν̄ (2 and
/// 4 mm spheres in 1 mm bins); and the correlation of the deviations at lags in frames and bins.
fn noise_over_seeds(tables: &[Profiles]) {
    let n = tables.len() as f64;
    let rows: Vec<Vec<(f64, f64)>> = tables
        .iter()
        .map(|t| {
            t.rows
                .iter()
                .map(|r| (r.phi.unwrap_or(f64::NAN), r.nu_small.unwrap_or(0.0) + r.nu_large.unwrap_or(0.0)))
                .collect()
        })
        .collect();
    let m = rows[0].len();
    let nb = tables[0].frames().next().unwrap().1.len();
    let mean: Vec<(f64, f64)> = (0..m)
        .map(|i| (rows.iter().map(|r| r[i].0).sum::<f64>() / n, rows.iter().map(|r| r[i].1).sum::<f64>() / n))
        .collect();
    let vl = 0.8 * std::f64::consts::PI * 4.0 / (0.8 * std::f64::consts::PI * 1.0);
    let mut classes = vec![(0.0, 0.0, 0usize); 10];
    for i in nb..m {
        let b = i % nb;
        if b < 6 || b >= nb - 6 {
            continue;
        }
        let (p, nu) = mean[i];
        let var = rows.iter().map(|r| (r[i].0 - p).powi(2)).sum::<f64>() / (n - 1.0);
        let model = (p * (1.0 - p)).max(0.0475) * ((1.0 - p) + p * vl) / nu;
        let c = ((p * 10.0) as usize).min(9);
        classes[c].0 += var;
        classes[c].1 += model;
        classes[c].2 += 1;
    }
    for (c, (v, md, k)) in classes.iter().enumerate() {
        if *k > 0 {
            eprintln!(
                "φ̄ in [{:.1}, {:.1}): {k} cells, sd φ {:.4}, var / model {:.2e}",
                c as f64 / 10.0,
                (c + 1) as f64 / 10.0,
                (v / *k as f64).sqrt(),
                v / md
            );
        }
    }
    // Correlations of the deviations (bulk bins, later frames) at lags in frames and bins.
    let dev = |s: usize, i: usize| rows[s][i].0 - mean[i].0;
    let frames = m / nb;
    for (lf, lb) in
        [(0, 1), (0, 2), (0, 3), (0, 4), (0, 6), (1, 0), (2, 0), (3, 0), (5, 0), (8, 0), (1, 1), (2, 2)]
    {
        let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
        for s in 0..rows.len() {
            for f in 1..frames - lf {
                for b in 6..nb - 6 - lb {
                    let (x, y) = (dev(s, f * nb + b), dev(s, (f + lf) * nb + b + lb));
                    sxy += x * y;
                    sxx += x * x;
                    syy += y * y;
                }
            }
        }
        eprintln!("corr at lag {lf} frames, {lb} bins: {:.2}", sxy / (sxx * syy).sqrt());
    }
}

/// The error bars where the noise is what the fit assumes: one series' continuum (1 mm bins, every
/// 4th of 61 cycles, as the coverage test) plus counting noise at the level the spheres show
/// (Var φ = 10⁻³ φ(1 − φ)v(φ)/ν over `bias_decomposition`'s seeds, the floor's φ(1 − φ) ≥ 0.0475,
/// 2/4 mm spheres, ν = 0.45), correlated over neighbouring bins (0.5 at one bin), `E2E_SEEDS` draws
/// (default 20). Prints the coverage; asserts nothing (the measurement of the estimator alone).
#[test]
#[ignore]
fn error_bars_on_the_continuum_with_counting_noise() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let draws = env("E2E_SEEDS", 20.0) as u64;
    let (sr, dr) = (0.05, 0.005);
    let (exp, bx) = quadratic_series(1, sr, dr);
    let cont = exp.continuum_profiles().unwrap();
    let cells = cont.frames().next().unwrap().1.len();
    let per = cells / bx.lz().round() as usize;
    let frames: Vec<(u32, Vec<f64>)> = cont
        .frames()
        .filter(|(f, _)| f % 4 == 0)
        .map(|(f, rows)| {
            (
                f,
                rows.chunks(per)
                    .map(|c| c.iter().map(|r| r.phi.unwrap()).sum::<f64>() / per as f64)
                    .collect(),
            )
        })
        .collect();
    // v_l/v_s of 2 and 4 mm spheres in 1 mm bins (≈ 0.8 π r² Δz each): 4.
    let vl = 4.0;
    let (mut in_sr, mut in_dr) = (0, 0);
    let (mut e_sr, mut e_dr, mut s_sr, mut s_dr) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for draw in 0..draws {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1000 + draw);
        let mut rows = Vec::new();
        for (f, phi) in &frames {
            let e: Vec<f64> = (0..=phi.len()).map(|_| StandardNormal.sample(&mut rng)).collect();
            for (b, &p) in phi.iter().enumerate() {
                let sd = (1e-3 * (p * (1.0 - p)).max(0.0475) * ((1.0 - p) + p * vl) / 0.45).sqrt();
                let noise = if *f == 0 { 0.0 } else { sd * (e[b] + e[b + 1]) / 2f64.sqrt() };
                rows.push(rims::table::ProfileRow {
                    frame: *f,
                    z: b as f64 + 0.5,
                    phi: Some((p + noise).clamp(0.0, 1.0)),
                    nu_small: Some(0.45 * p),
                    nu_large: Some(0.45 * (1.0 - p)),
                });
            }
        }
        // The residuals' estimator alone: this is its measurement.
        let r = fit_seeded(
            &Profiles::new(rows),
            bx.lz(),
            bx.lx() * bx.ly(),
            6.0,
            ModelChoice::Auto,
            ErrorBars::Sandwich,
            1,
        );
        let q = &r.fits[0];
        let (s_ok, d_ok) =
            ((q.sr.value - sr).abs() < 2.0 * q.sr.sigma, (q.dr.value - dr).abs() < 2.0 * q.dr.sigma);
        in_sr += usize::from(s_ok);
        in_dr += usize::from(d_ok);
        e_sr.push(rel(q.sr.value, sr));
        e_dr.push(rel(q.dr.value, dr));
        s_sr.push(q.sr.sigma / sr);
        s_dr.push(q.dr.sigma / dr);
    }
    let ms = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0)).sqrt())
    };
    let ((a1, b1), (a2, b2)) = (ms(&e_sr), ms(&e_dr));
    eprintln!(
        "{draws} draws: S_r {:+.2} % ± {:.2} % (sd), mean σ {:.2} %, coverage {:.0} %; D_r {:+.2} % ± {:.2} %, mean σ {:.2} %, coverage {:.0} %",
        100.0 * a1,
        100.0 * b1,
        100.0 * ms(&s_sr).0,
        100.0 * in_sr as f64 / draws as f64,
        100.0 * a2,
        100.0 * b2,
        100.0 * ms(&s_dr).0,
        100.0 * in_dr as f64 / draws as f64
    );
}

/// The continuum binned to `bin` mm bins, every `k`-th frame (ν unknown: unweighted fits).
fn continuum_bins(exp: &Experiment, k: u32, bin: f64) -> Profiles {
    let cont = exp.continuum_profiles().unwrap();
    let cells = cont.frames().next().unwrap().1.len();
    let per = (cells as f64 / (exp.box_mm.lz() / bin)).round() as usize;
    Profiles::new(
        cont.frames()
            .filter(|(f, _)| f % k == 0)
            .flat_map(|(f, rows)| {
                rows.chunks(per)
                    .enumerate()
                    .map(move |(b, c)| rims::table::ProfileRow {
                        frame: f,
                        z: (b as f64 + 0.5) * bin,
                        phi: Some(
                            (c.iter().map(|r| r.phi.unwrap()).sum::<f64>() / c.len() as f64).clamp(0.0, 1.0),
                        ),
                        nu_small: None,
                        nu_large: None,
                    })
                    .collect::<Vec<_>>()
            })
            .collect(),
    )
}

/// Where a series departs from the continuum that drove it, cycle by cycle and per species, at
/// truth level: in the bulk (bins `E2E_MARGIN` = 6 mm from the walls) each species' volume profile
/// over the bulk's mean solid fraction, p_s = ν_s/ν̄ and p_l = ν_l/ν̄, against φ and 1 − φ of the
/// continuum — its excess mass and centre-of-mass shift — and the RMS of φ, for the spheres'
/// volumes at their continuum heights ζ and at their centre heights z, and the slab profiles of
/// `fields`; then the quadratic/cubic fit of each. `E2E_SR`, `E2E_RATIO`, `E2E_KAPPA` (> 0: cubic),
/// `E2E_CYCLES`, `E2E_EVERY`, `E2E_BIN`, `E2E_L`, `E2E_H`, `E2E_SEED`, `E2E_PHI`. Asserts nothing.
#[test]
#[ignore]
fn departure_from_the_continuum() {
    let mut sc = scene();
    sc.packing.phi = Some(env("E2E_PHI", 0.5));
    let bx = sc.packing.box_mm;
    let h = bx.lz();
    let a = h * 30f64.to_radians().tan();
    let (sr, ratio, kappa) = (env("E2E_SR", 0.05), env("E2E_RATIO", 10.0), env("E2E_KAPPA", 0.0));
    let dr = sr / ratio;
    let k = env("E2E_EVERY", 4.0) as u32;
    let bin = env("E2E_BIN", 1.0);
    let m = env("E2E_MARGIN", 6.0);
    let series = kinematics(
        kappa,
        sr,
        dr,
        a,
        SeriesSettings::for_diameter(env("E2E_CYCLES", 61.0) as u32, sc.packing.d_small),
    );
    let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
    eprintln!(
        "packing: {:?}\nrelaxation: worst overlap after a cycle {:.4} mm (tolerance {:.4}), {} of {} cycles above it; warnings: {:?}",
        exp.pack,
        exp.relax.iter().map(|r| r.worst_overlap).fold(0.0, f64::max),
        sc.packing.overlap_tol * sc.packing.d_small,
        exp.relax.iter().filter(|r| !r.converged).count(),
        exp.relax.len(),
        exp.warnings
    );
    let cont = continuum_bins(&exp, k, bin);
    let tables = [
        ("centres ζ", sphere_profiles(&exp, k as usize, bin, true, false)),
        ("centres z", sphere_profiles(&exp, k as usize, bin, false, false)),
        ("slab z", profiles(&every(&exp.truth(), k), bx, bin)),
    ];
    let cf: Vec<(u32, Vec<f64>)> =
        cont.frames().map(|(f, r)| (f, r.iter().map(|r| r.phi.unwrap()).collect())).collect();
    eprintln!(
        "{} spheres, S_r {sr}, S_r/D_r {ratio}, κ {kappa}, bulk [{m}, {}] mm; per species: excess mass %, com shift mm",
        exp.cycles[0].len(),
        h - m
    );
    for (name, t) in &tables {
        eprintln!("{name}:  frame | small: mass, com | large: mass, com | rms φ");
        for ((f, rows), (_, q)) in t.frames().zip(&cf) {
            let bulk: Vec<usize> = (0..rows.len())
                .filter(|&b| rows[b].z - 0.5 * bin >= m - 1e-9 && h - rows[b].z - 0.5 * bin >= m - 1e-9)
                .collect();
            let nu: f64 =
                bulk.iter().map(|&b| rows[b].nu_small.unwrap() + rows[b].nu_large.unwrap()).sum::<f64>()
                    / bulk.len() as f64;
            let mut line = format!("{f:>4}");
            for sp in 0..2 {
                let p = |b: usize| if sp == 0 { rows[b].nu_small.unwrap() } else { rows[b].nu_large.unwrap() } / nu;
                let qq = |b: usize| if sp == 0 { q[b] } else { 1.0 - q[b] };
                let (sp_, sq) =
                    (bulk.iter().map(|&b| p(b)).sum::<f64>(), bulk.iter().map(|&b| qq(b)).sum::<f64>());
                let (zp, zq) = (
                    bulk.iter().map(|&b| p(b) * rows[b].z).sum::<f64>() / sp_.max(1e-12),
                    bulk.iter().map(|&b| qq(b) * rows[b].z).sum::<f64>() / sq.max(1e-12),
                );
                line += &format!(" | {:+6.2} {:+6.3}", 100.0 * (sp_ / sq.max(1e-12) - 1.0), zp - zq);
            }
            let rms = (bulk.iter().map(|&b| (rows[b].phi.unwrap() - q[b]).powi(2)).sum::<f64>()
                / bulk.len() as f64)
                .sqrt();
            eprintln!("{line} | {rms:.4}");
        }
    }
    let from = env("E2E_FROM", 0.0) as u32;
    let cut = |t: &Profiles| Profiles::new(t.rows.iter().filter(|r| r.frame >= from).cloned().collect());
    for (name, t) in std::iter::once(&("continuum", cont.clone())).chain(tables.iter()) {
        let t = &cut(t);
        let mut p = FitParams::new(if kappa > 0.0 { ModelChoice::Cubic } else { ModelChoice::Quadratic })
            .for_diameters([sc.packing.d_small, sc.packing.d_large]);
        p.noise = noise();
        p.wall_margin = Some(m);
        p.theta_max = 30.0;
        p.fill_height = Some(h);
        let r = fit_profiles(t, &p.validate().unwrap(), &ProgressBar::hidden()).unwrap();
        let q = &r.fits[0];
        eprintln!(
            "fit {name:>10}: S_r {:+.2} % ± {:.2} %, D_r {:+.1} % ± {:.1} %, κ {:?}",
            100.0 * rel(q.sr.value, sr),
            100.0 * q.sr.sigma / sr,
            100.0 * rel(q.dr.value, dr),
            100.0 * q.dr.sigma / dr,
            q.kappa.map(|k| (k.value, k.sigma))
        );
    }
}

/// The spheres' own vertical diffusivity against the one imposed (D = rms²/6 per axis): per cycle,
/// each sphere's change of continuum height ζ (from 8 mm off the walls) less the mean of its species
/// in its 2 mm band
/// (the drift), squared, over 2D (over 2DL at a lag of `E2E_LAG` = L cycles); seeds `E2E_FIRST_SEED` on (`E2E_SEEDS`, default 4) of the
/// coverage test's series. The overlap relaxation moves spheres too. Since 2026-12-25 the generator
/// narrows the vertical steps to make up for the relaxation's mixing of φ, so this is below 1 by
/// design (0.92–0.98): φ spreads at the continuum's D, each sphere's own walk does not.
/// Asserts nothing.
#[test]
#[ignore]
fn sphere_diffusivity_against_the_imposed() {
    let seeds = env("E2E_SEEDS", 4.0) as u64;
    let first = env("E2E_FIRST_SEED", 1.0) as u64;
    let lag = env("E2E_LAG", 1.0) as usize;
    let (sr, dr) = (env("E2E_SR", 0.05), env("E2E_SR", 0.05) / env("E2E_RATIO", 10.0));
    for seed in first..first + seeds {
        let (exp, bx) = quadratic_series(seed, sr, dr);
        let (h, a) = (bx.lz(), exp.amplitude);
        let d = dr * a * a;
        let band = 2.0;
        let bands = (h / band).ceil() as usize;
        // [species] × (Σ (Δζ − band mean)², count), bulk spheres only.
        let mut acc = [(0.0f64, 0usize); 2];
        for c in 0..exp.cycles.len() - lag {
            let (now, next) = (&exp.cycles[c], &exp.cycles[c + lag]);
            let mut groups: Vec<Vec<f64>> = vec![Vec::new(); 2 * bands];
            for (s0, s1) in now.iter().zip(next) {
                let (z0, z1) = (exp.continuum_height(s0), exp.continuum_height(s1));
                // Selected on the start alone: a cut on the end would drop the widest steps.
                if z0 < 8.0 || z0 > h - 8.0 {
                    continue;
                }
                let g = 2 * ((z0 / band) as usize).min(bands - 1) + s0.species.index();
                groups[g].push(z1 - z0);
            }
            for (g, v) in groups.iter().enumerate() {
                if v.len() < 2 {
                    continue;
                }
                let m = v.iter().sum::<f64>() / v.len() as f64;
                // Unbiased about the band's mean.
                let ss: f64 = v.iter().map(|x| (x - m).powi(2)).sum();
                acc[g % 2].0 += ss * v.len() as f64 / (v.len() - 1) as f64;
                acc[g % 2].1 += v.len();
            }
        }
        eprintln!(
            "seed {seed}: vertical Var Δζ / 2DL over L = {lag} cycles (imposed D = {d:.3} mm²): small {:.3} ({} steps), large {:.3} ({})",
            acc[0].0 / acc[0].1 as f64 / (2.0 * d * lag as f64),
            acc[0].1,
            acc[1].0 / acc[1].1 as f64 / (2.0 * d * lag as f64),
            acc[1].1
        );
    }
}

/// The bootstrap's one-step refits against full fits of the same replicates: the coverage series of
/// seed `E2E_SEED` (default 1), its fit with `E2E_REPLICATES` (default 24) replicates, and the same
/// replicates (same model, seed and streams) each made a profiles table (the measured ν columns, so
/// the same weights) and fitted from scratch. Prints the mean shift and spread of S_r and D_r both
/// ways; asserts nothing.
#[test]
#[ignore]
fn bootstrap_refits_step_like_full_fits() {
    use rims::theory::particles::ParticleModel;
    let seed = env("E2E_SEED", 1.0) as u64;
    let reps = env("E2E_REPLICATES", 24.0) as usize;
    let (sr, dr) = (0.05, 0.005);
    let (exp, bx) = quadratic_series(seed, sr, dr);
    let table = profiles(&every(&exp.truth(), 4), bx, 1.0);
    let fit_one = |t: &Profiles, bars: ErrorBars| {
        let mut p = FitParams::new(ModelChoice::Quadratic)
            .for_diameters([2.0, 4.0])
            .for_cross_section(bx.lx() * bx.ly());
        p.wall_margin = Some(6.0);
        p.fill_height = Some(bx.lz());
        p.error_bars = bars;
        p.bootstrap_replicates = reps;
        fit_profiles(t, &p.validate().unwrap(), &ProgressBar::hidden()).unwrap()
    };
    let r = fit_one(&table, ErrorBars::Bootstrap);
    let q = r.fits[0].clone();
    let b = q.errors.bootstrap.expect("a bootstrap");
    let frames: Vec<(u32, Vec<rims::table::ProfileRow>)> =
        table.frames().map(|(f, rows)| (f, rows.to_vec())).collect();
    let first: Vec<[f64; 2]> =
        frames[0].1.iter().map(|r| [r.nu_small.unwrap(), r.nu_large.unwrap()]).collect();
    let times: Vec<usize> = frames[1..].iter().map(|(f, _)| *f as usize).collect();
    let model = ParticleModel {
        flux: q.flux,
        sr: q.sr.value,
        dr: q.dr.value,
        amplitude: r.amplitude,
        dz: 1.0,
        refine: FitParams::default().refine,
        radii: [1.0, 2.0],
        area: bx.lx() * bx.ly(),
        kernel: rims::fields::Kernel::Slab,
        first: &first,
        times: &times,
    };
    let out = model.replicate(reps, FitParams::default().bootstrap_seed).unwrap();
    let (mut ls, mut ld) = (Vec::new(), Vec::new());
    for run in &out.runs {
        let mut rows = Vec::new();
        for (k, (f, fr)) in frames.iter().enumerate() {
            let phi: &[Option<f64>] = if k == 0 { &out.start } else { &run[k - 1] };
            for (row, p) in fr.iter().zip(phi) {
                rows.push(rims::table::ProfileRow { frame: *f, phi: p.or(row.phi), ..*row });
            }
        }
        let f = fit_one(&Profiles::new(rows), ErrorBars::Sandwich);
        ls.push((f.fits[0].sr.value / q.sr.value).ln());
        ld.push((f.fits[0].dr.value / q.dr.value).ln());
    }
    let ms = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0)).sqrt())
    };
    let ((a, c), (d, e)) = (ms(&ls), ms(&ld));
    eprintln!(
        "seed {seed}, {reps} replicates: one Gauss–Newton step: S_r shift {:+.2} %, spread {:.2} %; D_r {:+.1} %, {:.1} %",
        100.0 * b.sr_rel_shift,
        100.0 * b.sr_rel_sigma_replicates,
        100.0 * b.dr_rel_shift,
        100.0 * b.dr_rel_sigma_replicates
    );
    eprintln!(
        "                         full refits:          S_r shift {:+.2} %, spread {:.2} %; D_r {:+.1} %, {:.1} %",
        100.0 * (a.exp() - 1.0),
        100.0 * c,
        100.0 * (d.exp() - 1.0),
        100.0 * e
    );
}
