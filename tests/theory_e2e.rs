//! End to end from synthetic experiments to the segregation theory: a series moved by known
//! S_r, D_r, κ (the continuum drive of `synth::series`), rendered, located, coarse-grained into
//! φ(z, t) and fitted; the fit must recover the parameters and choose the right model.

use indicatif::ProgressBar;
use rims::fields::{Kernel, ProfileSettings, frame_profiles};
use rims::geometry::{BoxMm, VoxelSize};
use rims::synth::series::{Drive, Experiment, SeriesSettings, continuum_diffusivity, make_series};
use rims::synth::{Effects, PackSettings, SceneSettings};
use rims::locate::{LocateSettings, Locator};
use rims::table::{Particle, Positions, Profiles};
use rims::theory::fit::{FitParams, FitReport, ModelChoice, Scale, fit_profiles};
use rims::theory::FluxKind;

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
            ..PackSettings::new(BoxMm::new(l, l, h).unwrap(), env("E2E_DS", 2.0), 2.0 * env("E2E_DS", 2.0), 0.5)
        },
        effects: Effects::default(),
    }
}

fn profiles(positions: &Positions, bx: BoxMm, bin: f64) -> Profiles {
    let w = env("E2E_GAUSS", 0.0);
    let kernel = if w > 0.0 { Kernel::Gaussian { width: w } } else { Kernel::Slab };
    let ps = ProfileSettings::new(bx, bin, kernel).unwrap();
    let frames = frame_profiles(positions, &ps, &ProgressBar::hidden()).unwrap();
    Profiles::new(frames.iter().flat_map(|f| f.rows()).collect())
}

fn fit(table: &Profiles, h: f64) -> FitReport {
    let mut p = FitParams::new(ModelChoice::Auto);
    p.wall_margin = env("E2E_MARGIN", 0.0);
    p.scale = Scale::ThetaMaxDeg(30.0);
    p.height = Some(h);
    fit_profiles(table, &p.validate().unwrap(), &ProgressBar::hidden()).unwrap()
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
                f.kind, f.sr.value, f.sr.sigma, f.dr.value, f.dr.sigma, f.kappa.map(|k| k.value), f.rss, f.n, f.bic
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
        + &format!("\nchosen {:?}", r.best().kind)
}

#[test]
#[ignore]
fn explore_truth_level() {
    let sc = scene();
    let bx = sc.packing.box_mm;
    let kappa = env("E2E_KAPPA", 0.89);
    let sr = env("E2E_SR", 0.05);
    let ratio = env("E2E_RATIO", 10.0);
    let cycles = env("E2E_CYCLES", 61.0) as u32;
    let a = bx.lz() * 30f64.to_radians().tan();
    let dr = sr / ratio;
    let rms = (6.0 * dr * a * a).sqrt();
    let series = SeriesSettings {
        flux: if kappa > 0.0 { FluxKind::Cubic } else { FluxKind::Quadratic },
        kappa,
        sr,
        theta_max_deg: 30.0,
        rms_step: rms,
        drive: if env("E2E_LOCAL", 0.0) > 0.0 { Drive::Local } else { Drive::Continuum },
        relax_sweeps: env("E2E_SWEEPS", 2000.0) as usize,
        ..SeriesSettings::new(cycles)
    };
    let t0 = std::time::Instant::now();
    let exp: Experiment = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
    eprintln!(
        "series {} spheres × {} cycles in {:.1} s, rms {rms:.2} mm, D {:.3} mm²/cycle, worst relaxed {:.4} mm, unconverged {}",
        exp.cycles[0].len(),
        cycles,
        t0.elapsed().as_secs_f64(),
        continuum_diffusivity(&series),
        exp.relax.iter().map(|r| r.worst_overlap).fold(0.0, f64::max),
        exp.relax.iter().filter(|r| !r.converged).count()
    );
    let k = env("E2E_EVERY", 4.0) as u32;
    let table = profiles(&every(&exp.truth(), k), bx, env("E2E_BIN", 1.0));
    let margin = -1.0;
    let table = Profiles::new(
        table
            .rows
            .into_iter()
            .map(|mut r| {
                if r.frame > 0 && (r.z < margin || r.z > bx.lz() - margin) {
                    r.phi = None;
                }
                r
            })
            .collect(),
    );
    let t1 = std::time::Instant::now();
    let r = fit(&table, bx.lz());
    eprintln!("fit in {:.1} s; truth S_r {sr}, D_r {dr:.5}, κ {kappa}\n{}", t1.elapsed().as_secs_f64(), report(&r));
}

#[test]
#[ignore]
fn explore_against_continuum() {
    let sc = scene();
    let bx = sc.packing.box_mm;
    let kappa = env("E2E_KAPPA", 0.0);
    let sr = env("E2E_SR", 0.05);
    let ratio = env("E2E_RATIO", 10.0);
    let cycles = env("E2E_CYCLES", 61.0) as u32;
    let a = bx.lz() * 30f64.to_radians().tan();
    let dr = sr / ratio;
    let series = SeriesSettings {
        flux: if kappa > 0.0 { FluxKind::Cubic } else { FluxKind::Quadratic },
        kappa,
        sr,
        theta_max_deg: 30.0,
        rms_step: (6.0 * dr * a * a).sqrt(),
        relax_sweeps: env("E2E_SWEEPS", 2000.0) as usize,
        ..SeriesSettings::new(cycles)
    };
    let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
    let sol = exp.continuum.clone().unwrap();
    let bin = env("E2E_BIN", 1.0);
    let nb = (bx.lz() / bin).round() as usize;
    let per = sol[0].len() / nb;
    let k = env("E2E_EVERY", 4.0) as u32;
    let table = profiles(&every(&exp.truth(), k), bx, bin);
    let mut rows = Vec::new();
    for (f, r) in table.frames() {
        let s: Vec<f64> = sol[f as usize].chunks(per).map(|c| c.iter().sum::<f64>() / c.len() as f64).collect();
        let d: Vec<f64> = r.iter().zip(&s).map(|(m, c)| m.phi.unwrap_or(f64::NAN) - c).collect();
        let rms = (d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64).sqrt();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let m: Vec<f64> = r.iter().map(|m| m.phi.unwrap_or(f64::NAN)).collect();
        let cross = |v: &[f64], level: f64| -> f64 {
            // Last crossing from above level (bottom small-rich) to below, linear interpolation.
            for j in (0..v.len() - 1).rev() {
                if v[j] >= level && v[j + 1] < level {
                    return (j as f64 + 0.5 + (v[j] - level) / (v[j] - v[j + 1])) * bin;
                }
            }
            f64::NAN
        };
        let smooth = |v: &[f64]| -> Vec<f64> {
            (0..v.len()).map(|j| { let lo = j.saturating_sub(2); let hi = (j + 3).min(v.len()); v[lo..hi].iter().sum::<f64>() / (hi - lo) as f64 }).collect()
        };
        let (ms, cs) = (smooth(&m), smooth(&s));
        eprintln!(
            "frame {f}: rms {rms:.4} mean {mean:+.4}  z(0.5) {:.2} vs {:.2}  width(0.8-0.2) {:.2} vs {:.2}",
            cross(&ms, 0.5), cross(&cs, 0.5), cross(&ms, 0.2) - cross(&ms, 0.8), cross(&cs, 0.2) - cross(&cs, 0.8)
        );
        if f == k * 3 || f == k * 10 {
            for (j, (m, c)) in r.iter().zip(&s).enumerate().step_by(2) {
                eprintln!("  z {:.1}: measured {:.3} continuum {:.3}", (j as f64 + 0.5) * bin, m.phi.unwrap_or(f64::NAN), c);
            }
        }
        for (j, c) in s.iter().enumerate() {
            rows.push(rims::table::ProfileRow { frame: f, z: (j as f64 + 0.5) * bin, phi: Some(*c), nu_small: None, nu_large: None });
        }
    }
    let r = fit(&Profiles::new(rows), bx.lz());
    eprintln!("fit of the continuum itself:\n{}", report(&r));
}

/// The scene of the end-to-end fits: 80 × 80 × 40 mm, d 2 / 4 mm, Φ 0.5 layered (large below),
/// solid fraction 0.45, 0.3 mm voxels (d_s = 6.7 voxels), the default imaging effects.
fn fit_scene(seed: u64) -> SceneSettings {
    SceneSettings {
        seed,
        voxel: VoxelSize::isotropic(0.3).unwrap(),
        packing: PackSettings { fraction: 0.45, ..PackSettings::new(BoxMm::new(80.0, 80.0, 40.0).unwrap(), 2.0, 4.0, 0.5) },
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
    let loc = Locator::new(exp.grid(sc), LocateSettings { diameters: [2.0, 4.0], ..Default::default() }).unwrap();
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
    p.wall_margin = margin;
    p.scale = Scale::ThetaMaxDeg(30.0);
    p.height = Some(h);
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
fn cubic_series_recovers_its_parameters_and_the_cubic_is_chosen() {
    let (measured, _) = end_to_end(0.89);
    let best = measured.best();
    assert_eq!(best.kind, FluxKind::Cubic, "{}", report(&measured));
    let k = best.kappa.unwrap().value;
    for (name, err) in [("S_r", rel(best.sr.value, 0.05)), ("D_r", rel(best.dr.value, 0.005)), ("κ", rel(k, 0.89))] {
        assert!(err.abs() < 0.10, "{name} off by {:+.1} %\n{}", 100.0 * err, report(&measured));
    }
}

#[test]
fn quadratic_series_recovers_its_parameters_and_the_quadratic_is_chosen() {
    let (measured, _) = end_to_end(0.0);
    let best = measured.best();
    assert_eq!(best.kind, FluxKind::Quadratic, "{}", report(&measured));
    for (name, err) in [("S_r", rel(best.sr.value, 0.05)), ("D_r", rel(best.dr.value, 0.005))] {
        assert!(err.abs() < 0.10, "{name} off by {:+.1} %\n{}", 100.0 * err, report(&measured));
    }
}
