//! Statistics against truth on a synthetic series with the paper's asymmetric kinematics (cubic
//! flux, κ = 0.89, S_r = 0.030, S_r/D_r = 29.6, A = 87 mm · tan 30°): the recovered ⟨Δz⟩(φ) lies
//! within its standard errors of the generating curves for both sizes, and Σν over height is the
//! solid volume inside the box. Then the statistics figures: valid PNGs of the expected sizes, and
//! figures whose statistic lacks data skipped with a reason instead of failing.

use rims::fields::{Kernel, ProfileSettings, volume_in_box};
use rims::figures::stats::{
    self as fs, COM, DZ_MAP_LARGE, DZ_MAP_SMALL, MEAN_DZ, PHI_MAP, RMSD, StatsFigureOptions, write_figures,
};
use rims::figures::theory::DisplacementModel;
use rims::io::tables::write_positions;
use rims::stats::{StatsParams, StatsReport, StatsSettings, compute};
use rims::synth::tracks::{SegregationDrift, SeriesSpec, evolve, generate};
use rims::theory::{Flux, Normalisation};
use rims::{BoxMm, Particle, Positions, Species};
use std::path::{Path, PathBuf};
use std::process::Command;

const SR: f64 = 0.030;
const KAPPA: f64 = 0.89;

fn amplitude() -> f64 {
    87.0 * 30f64.to_radians().tan()
}

fn flux() -> Flux {
    Flux::cubic(KAPPA, Normalisation::Amplitude).unwrap()
}

/// A bed of `n` spheres lifted 30 mm into a 51 × 37 × 155 mm box, no walls (every step follows the
/// drift law), `frames` cycles; returns the true tracks and the profile settings used.
fn paper_series(n: usize, frames: u32, seed: u64) -> (Positions, ProfileSettings) {
    let profile = ProfileSettings::new(BoxMm::new(51.0, 37.0, 155.0).unwrap(), 4.0, Kernel::Slab).unwrap();
    let base = SeriesSpec { n_particles: n, frames: 1, seed, ..Default::default() };
    let start: Vec<Particle> =
        generate(&base).unwrap().truth.rows.iter().map(|p| Particle { z: p.z + 30.0, ..*p }).collect();
    let spec = SeriesSpec {
        frames,
        rms_step: 0.3,
        cage: 0.5,
        segregation: Some(SegregationDrift {
            flux: flux(),
            sr: SR,
            amplitude: amplitude(),
            diffusion: (2.0 * SR / 29.6).sqrt() * amplitude(),
            profile,
            walls: None,
        }),
        seed,
        ..Default::default()
    };
    (evolve(&start, &spec).unwrap().truth, profile)
}

fn stats_of(tracks: &Positions, profile: ProfileSettings, bootstrap: usize) -> StatsReport {
    let opts = StatsParams { phi_bins: 10, bootstrap, ..StatsParams::default() };
    compute(tracks, &StatsSettings::new(profile, opts).unwrap(), &indicatif::ProgressBar::hidden()).unwrap()
}

/// The generating law in mm per cycle.
fn law(s: Species, phi: f64) -> f64 {
    amplitude()
        * match s {
            Species::Small => flux().dz_small(SR, phi),
            Species::Large => flux().dz_large(SR, phi),
        }
}

#[test]
fn recovered_mean_dz_follows_the_generating_kinematics() {
    let (tracks, profile) = paper_series(1200, 40, 7);
    let r = stats_of(&tracks, profile, 10);
    for s in Species::BOTH {
        // The bins of the stats stage: equal-count groups of the displacements sorted by φ.
        let mut pts: Vec<(f64, f64)> = r
            .displacements
            .iter()
            .filter(|d| d.species == s)
            .filter_map(|d| d.phi.map(|phi| (phi, d.dz)))
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let bins: Vec<_> = r.mean_dz.iter().filter(|m| m.species == s).collect();
        assert_eq!(bins.len(), 10, "{s}");
        let n = pts.len();
        let (mut chi2, mut worst, mut chi2_quadratic) = (0.0, 0.0f64, 0.0);
        for (b, m) in bins.iter().enumerate() {
            let group = &pts[b * n / 10..(b + 1) * n / 10];
            assert_eq!(group.len(), m.n);
            let mean = group.iter().map(|p| p.1).sum::<f64>() / group.len() as f64;
            assert!((mean - m.dz_mean).abs() < 1e-9, "bin {b} is not the stats stage's bin");
            // The generating curve averaged over the bin's φ values.
            let expected = group.iter().map(|p| law(s, p.0)).sum::<f64>() / group.len() as f64;
            let z = (m.dz_mean - expected) / m.dz_sem.expect("many samples per bin");
            eprintln!(
                "{s} φ {:.3}–{:.3} (mean {:.3}, n {}): ⟨Δz⟩ = {:+.4} ± {:.4} mm, law {:+.4} mm, z = {z:+.2}",
                m.phi_lo,
                m.phi_hi,
                m.phi_mean,
                m.n,
                m.dz_mean,
                m.dz_sem.unwrap(),
                expected
            );
            chi2 += z * z;
            worst = worst.max(z.abs());
            // The paper's symmetric alternative (quadratic, S_r = 0.016) must not fit as well.
            let q = Flux::quadratic();
            let quad = group
                .iter()
                .map(|p| {
                    amplitude()
                        * match s {
                            Species::Small => q.dz_small(0.016, p.0),
                            Species::Large => q.dz_large(0.016, p.0),
                        }
                })
                .sum::<f64>()
                / group.len() as f64;
            chi2_quadratic += ((m.dz_mean - quad) / m.dz_sem.unwrap()).powi(2);
        }
        eprintln!(
            "{s}: χ² = {chi2:.2} over 10 bins, worst |z| = {worst:.2}; against the quadratic S_r = 0.016: χ² = {chi2_quadratic:.1}"
        );
        assert!(chi2_quadratic > 29.6, "{s}: the check cannot tell the quadratic apart: {chi2_quadratic}");
        // χ²(10 dof) exceeds 29.6 with probability 0.1 %; every bin within 2.5 standard errors.
        assert!(chi2 < 29.6, "{s}: χ² = {chi2}");
        assert!(worst <= 2.5, "{s}: worst bin {worst} standard errors off");
    }
    // The kinematics are visible, not buried in the noise: the fastest small bin sinks at > 10 s.e.
    let small = r.mean_dz.iter().find(|m| m.species == Species::Small).unwrap();
    assert!(small.dz_mean < -10.0 * small.dz_sem.unwrap(), "{small:?}");
}

#[test]
fn profiles_hold_the_solid_volume_inside_the_box() {
    let (tracks, profile) = paper_series(1200, 40, 7);
    let r = stats_of(&tracks, profile, 0);
    let b = profile.box_mm();
    let edges = profile.edges();
    let area = b.lx() * b.ly();
    let mut worst = 0.0f64;
    let mut outside = 0usize;
    for (frame, rows) in r.profiles.frames() {
        let held: f64 = rows
            .iter()
            .zip(edges.windows(2))
            .map(|(row, w)| (row.nu_small.unwrap() + row.nu_large.unwrap()) * area * (w[1] - w[0]))
            .sum();
        let parts = tracks.frame(frame);
        let inside: f64 = parts.iter().map(|p| volume_in_box(p, b)).sum();
        outside += parts
            .iter()
            .filter(|p| volume_in_box(p, b) < std::f64::consts::PI / 6.0 * p.diameter.powi(3) * (1.0 - 1e-12))
            .count();
        worst = worst.max((held - inside).abs() / inside);
    }
    eprintln!(
        "mass balance: worst relative error {worst:.2e} over 40 frames ({outside} sphere-frames cut by the box)"
    );
    assert!(worst < 1e-3, "{worst}");
    // The check means something: spheres do cross the box walls (sides and, by diffusion, floor).
    assert!(outside > 0);
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-figures-stats-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}: not a PNG", path.display());
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png).unwrap();
    (img.width(), img.height())
}

fn small_report() -> (Positions, StatsReport) {
    let (tracks, profile) = paper_series(400, 12, 3);
    let r = stats_of(&tracks, profile, 10);
    (tracks, r)
}

#[test]
fn every_figure_is_a_png_of_the_expected_size() {
    let (_, r) = small_report();
    let dir = scratch("all");
    let opts = StatsFigureOptions {
        bed_height: None,
        amplitude: Some(amplitude()),
        models: vec![DisplacementModel { flux: flux(), sr: SR, dashed: false }],
    };
    let out = write_figures(&dir, &r, &opts).unwrap();
    assert!(out.skipped.is_empty(), "{:?}", out.skipped);
    let expect = [
        (PHI_MAP, (1000, 560)),
        (COM, (900, 560)),
        (DZ_MAP_SMALL, (1000, 600)),
        (DZ_MAP_LARGE, (1000, 600)),
        (MEAN_DZ, (1500, 600)),
        (RMSD, (900, 620)),
    ];
    assert_eq!(out.written.len(), expect.len());
    for (name, size) in expect {
        assert!(out.written.contains(&dir.join(name)), "{name}");
        assert_eq!(png_size(&dir.join(name)), size, "{name}");
    }
    // The builders give the same figures one by one; the φ map carries z/h beside z.
    let h = fs::phi_heatmap(&r, None).unwrap();
    let (f, label) = h.y_secondary.clone().unwrap();
    let bed = fs::bed_height(&r.profiles).unwrap();
    assert!((f - 1.0 / bed).abs() < 1e-12 && label.contains("z/h"));
    // 400 spheres lifted 30 mm fill to roughly 30 + 31 mm.
    assert!(bed > 45.0 && bed < 80.0, "{bed}");
    let map = fs::dz_map(&r, Species::Small, &opts).unwrap();
    assert_eq!(map.x_edges.as_ref().unwrap().len(), map.x.len() + 1);
    assert_eq!(map.overlay.len(), 2);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn figures_without_data_are_skipped_with_a_reason() {
    let (tracks, _) = small_report();
    let profile = ProfileSettings::new(BoxMm::new(51.0, 37.0, 155.0).unwrap(), 4.0, Kernel::Slab).unwrap();
    // Positions without track ids: no displacements, σ(τ) or P(Δz|φ).
    let untracked = Positions::new(tracks.rows.iter().map(|p| Particle { particle: None, ..*p }).collect());
    let u = stats_of(&untracked, profile, 10);
    let dir = scratch("untracked");
    let out = write_figures(&dir, &u, &StatsFigureOptions::default()).unwrap();
    let skipped: Vec<&str> = out.skipped.iter().map(|s| s.figure).collect();
    assert_eq!(skipped, [DZ_MAP_SMALL, DZ_MAP_LARGE, MEAN_DZ, RMSD]);
    assert!(out.skipped.iter().all(|s| !s.reason.is_empty()));
    assert!(out.skipped[3].reason.contains("sigma(tau)"), "{:?}", out.skipped[3]);
    assert_eq!(out.written, [dir.join(PHI_MAP), dir.join(COM)]);
    assert!(!dir.join(RMSD).exists());
    // A single frame: no displacements, no σ(τ); the φ map is one column wide.
    let one = Positions::new(tracks.frame(0).to_vec());
    let o = stats_of(&one, profile, 10);
    let out = write_figures(&dir, &o, &StatsFigureOptions::default()).unwrap();
    assert_eq!(out.written.len(), 2, "{:?}", out);
    assert_eq!(png_size(&dir.join(PHI_MAP)), (1000, 560));
    // Two frames: σ(τ) at one lag only and no fit; still drawn.
    let two = Positions::new(tracks.rows.iter().filter(|p| p.frame < 2).copied().collect());
    let t = stats_of(&two, profile, 10);
    assert!(t.rmsd_fit.is_empty());
    let out = write_figures(&dir, &t, &StatsFigureOptions::default()).unwrap();
    assert!(out.skipped.is_empty(), "{:?}", out.skipped);
    assert_eq!(png_size(&dir.join(RMSD)), (900, 620));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn cli_writes_figures_beside_the_tables() {
    let (tracks, _) = small_report();
    let dir = scratch("cli");
    let input = dir.join("tracks.csv");
    write_positions(&input, &tracks).unwrap();
    let stats = |out: &str, extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_rims"))
            .args(["stats", input.to_str().unwrap(), "--box", "51,37,155", "--bootstrap", "10", "--out"])
            .arg(dir.join(out))
            .args(extra)
            .output()
            .unwrap()
    };
    let run = stats(
        "with",
        &["--amplitude", "50.23", "--theory", "cubic:0.03:0.89", "--theory", "quadratic:0.016"],
    );
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert!(stderr.contains("6 figures"), "{stderr}");
    for f in [PHI_MAP, COM, DZ_MAP_SMALL, DZ_MAP_LARGE, MEAN_DZ, RMSD, "rmsd.csv"] {
        assert!(dir.join("with").join(f).exists(), "{f}");
    }
    let run = stats("without", &["--no-figures"]);
    assert!(run.status.success());
    assert!(dir.join("without/rmsd.csv").exists() && !dir.join("without").join(RMSD).exists());
    let run = stats("bad", &["--theory", "cubic:0.03:0.89"]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success() && stderr.contains("--theory needs --amplitude"), "{stderr}");
    let run = stats("bad", &["--amplitude", "50", "--theory", "cubic:0.03"]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success() && stderr.contains("cubic:SR:KAPPA"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn segregation_walls_keep_spheres_inside_and_are_checked() {
    let profile = ProfileSettings::new(BoxMm::new(51.0, 37.0, 60.0).unwrap(), 4.0, Kernel::Slab).unwrap();
    let drift = SegregationDrift {
        flux: flux(),
        sr: SR,
        amplitude: amplitude(),
        diffusion: 2.26,
        profile,
        walls: Some([0.0, 60.0]),
    };
    let spec = SeriesSpec { n_particles: 400, frames: 20, segregation: Some(drift), ..Default::default() };
    let truth = generate(&spec).unwrap().truth;
    for p in truth.rows.iter().filter(|p| p.frame > 0) {
        assert!(p.z >= p.radius() - 1e-9 && p.z <= 60.0 - p.radius() + 1e-9, "{p:?}");
    }
    // Small spheres sink on average: the drift acts under the walls too.
    let mean_z = |f: u32| {
        let s: Vec<f64> =
            truth.frame(f).iter().filter(|p| p.species == Species::Small).map(|p| p.z).collect();
        s.iter().sum::<f64>() / s.len() as f64
    };
    assert!(mean_z(19) < mean_z(0) - 1.0, "{} → {}", mean_z(0), mean_z(19));
    let bad = SeriesSpec {
        segregation: Some(SegregationDrift { walls: Some([0.0, 5.0]), ..drift }),
        ..spec.clone()
    };
    assert!(generate(&bad).unwrap_err().to_string().contains("segregation walls"));
    let bad = SeriesSpec { segregation: Some(SegregationDrift { amplitude: 0.0, ..drift }), ..spec };
    assert!(generate(&bad).unwrap_err().to_string().contains("segregation amplitude"));
}
