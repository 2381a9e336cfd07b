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
use rims::theory::fit::{FitParams, FitReport, ModelChoice, fit_profiles};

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
    fit_margin(table, h, env("E2E_MARGIN", 0.0))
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

/// Known kinematics: S_r = 0.05, S_r/D_r = 10, θ_max = 30° (A = 23.1 mm), 61 cycles.
fn fit_series(kappa: f64) -> SeriesSettings {
    let (sr, dr) = (0.05, 0.005);
    let a = 40.0 * 30f64.to_radians().tan();
    SeriesSettings {
        flux: if kappa > 0.0 { FluxKind::Cubic } else { FluxKind::Quadratic },
        kappa,
        sr,
        theta_max_deg: 30.0,
        rms_step: (6.0 * dr * a * a).sqrt(),
        ..SeriesSettings::new(61)
    }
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

fn fit_margin(table: &Profiles, h: f64, margin: f64) -> FitReport {
    let mut p = FitParams::new(ModelChoice::Auto);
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
    let measured = fit_margin(&profiles(&located, bx, 1.0), bx.lz(), margin);
    let truth = fit_margin(&profiles(&every(&exp.truth(), 5), bx, 1.0), bx.lz(), margin);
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
/// `E2E_RATIO` (S_r/D_r, default 10). Prints one line per seed and the coverage.
#[test]
#[ignore]
fn error_bars_cover_the_imposed_values() {
    let seeds = env("E2E_SEEDS", 20.0) as u64;
    let (sr, dr) = (env("E2E_SR", 0.05), env("E2E_SR", 0.05) / env("E2E_RATIO", 10.0));
    let (mut in_sr, mut in_dr) = (0, 0);
    for seed in 1..=seeds {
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
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        let table = profiles(&every(&exp.truth(), 4), bx, 1.0);
        let r = fit_margin(&table, bx.lz(), 6.0);
        let q = &r.fits[0];
        let (s_ok, d_ok) =
            ((q.sr.value - sr).abs() < 2.0 * q.sr.sigma, (q.dr.value - dr).abs() < 2.0 * q.dr.sigma);
        in_sr += usize::from(s_ok);
        in_dr += usize::from(d_ok);
        eprintln!(
            "seed {seed}: S_r {:.5} ± {:.5} ({:+.1} %, {}) D_r {:.6} ± {:.6} ({:+.1} %, {})",
            q.sr.value,
            q.sr.sigma,
            100.0 * rel(q.sr.value, sr),
            if s_ok { "in" } else { "out" },
            q.dr.value,
            q.dr.sigma,
            100.0 * rel(q.dr.value, dr),
            if d_ok { "in" } else { "out" }
        );
    }
    let (cs, cd) = (in_sr as f64 / seeds as f64, in_dr as f64 / seeds as f64);
    eprintln!("2σ coverage over {seeds} seeds: S_r {:.0} %, D_r {:.0} %", 100.0 * cs, 100.0 * cd);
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
                let series = SeriesSettings {
                    flux: if kappa > 0.0 { FluxKind::Cubic } else { FluxKind::Quadratic },
                    kappa,
                    sr,
                    theta_max_deg: 30.0,
                    rms_step: (6.0 * dr * a * a).sqrt(),
                    ..SeriesSettings::for_diameter(61, sc.packing.d_small)
                };
                let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
                let followed = exp.followed().map_or(f64::NAN, |f| f.ratio());
                let table = profiles(&every(&exp.truth(), 4), bx, 1.0);
                let r = fit_margin(&table, bx.lz(), 6.0);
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
