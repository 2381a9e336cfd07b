//! Synthetic experiments end to end: render a series, locate every cycle, link, and score the links
//! against the true trajectories; the kinematics' drift signs from the truth; `rims render --cycles`
//! on disk and on bad input. `paper_series_from_disk` (ignored) scores a folder made by
//! `scripts/bench_series.sh`.

use indicatif::ProgressBar;
use rims::geometry::{BoxMm, VoxelSize};
use rims::io::experiment::list_cycles;
use rims::io::tables::read_positions;
use rims::link::{LinkParams, Linked, link};
use rims::locate::{LocateSettings, Locator};
use rims::score::drift::{mean_drift, zone_drift};
use rims::score::links::{LinkScore, ScoreParams, best_possible, score_links};
use rims::synth::series::{Experiment, SeriesSettings, drop_detections, make_series, parse_series_toml};
use rims::synth::{Effects, PackSettings, SceneSettings};
use rims::theory::flux::FluxKind;
use rims::{Particle, Positions};
use std::path::{Path, PathBuf};
use std::process::Command;

fn scene(lz: f64, mixed: bool, seed: u64) -> SceneSettings {
    SceneSettings {
        seed,
        voxel: VoxelSize::isotropic(0.2).unwrap(),
        packing: PackSettings {
            mixed,
            ..PackSettings::new(BoxMm::new(14.0, 14.0, lz).unwrap(), 2.0, 4.0, 0.5)
        },
        effects: Effects::realistic(),
    }
}

/// Locate every cycle with one locator, at defaults.
fn locate_all(exp: &Experiment, scene: &SceneSettings) -> Positions {
    locate_with(exp, scene, LocateSettings { diameters: [2.0, 4.0], ..Default::default() })
}

/// Locate every cycle as the linking tests of the suite do: the stripes along the beam left in
/// (`destreak = off`), which spares each cycle a re-measure of the model and a settle (a quarter of
/// this file's time) and moves the centres by thousandths of a voxel, far below what linking sees;
/// `tests/independent.rs` checks the stripes' removal.
fn locate_fast(exp: &Experiment, scene: &SceneSettings) -> Positions {
    use rims::preprocess::{PreprocessSettings, Toggle};
    let preprocess = PreprocessSettings { destreak: Toggle::Off, ..Default::default() };
    locate_with(exp, scene, LocateSettings { diameters: [2.0, 4.0], preprocess, ..Default::default() })
}

fn locate_with(exp: &Experiment, scene: &SceneSettings, settings: LocateSettings) -> Positions {
    let grid = exp.grid(scene);
    let loc = Locator::new(grid, settings).unwrap();
    let mut rows: Vec<Particle> = Vec::new();
    for frame in 0..exp.cycles.len() {
        let volume = exp.render_cycle(frame, scene, &ProgressBar::hidden()).unwrap();
        let found = loc.locate(volume, &ProgressBar::hidden()).unwrap();
        rows.extend(found.particles.into_iter().map(|mut p| {
            p.frame = frame as u32;
            p
        }));
    }
    Positions::new(rows)
}

fn link_default(det: &Positions) -> Linked {
    link(det, &LinkParams::default().validate().unwrap(), &ProgressBar::hidden()).unwrap()
}

fn score(tracks: &Positions, truth: &Positions) -> LinkScore {
    // A quarter of d_s: far above the location error, far below the spacing.
    score_links(tracks, truth, &ScoreParams { tolerance: 0.5, gate: None }.validate().unwrap()).unwrap()
}

#[test]
fn small_steps_end_to_end_link_almost_perfectly() {
    // RMS 0.05 d_s per cycle, with the paper's ±10° drift.
    let sc = scene(18.0, false, 5);
    let series = SeriesSettings { rms_step: 0.1, phi_width: 2.0, ..SeriesSettings::new(5) };
    let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
    let truth = exp.truth_in_view();
    let det = locate_fast(&exp, &sc);
    let l = link_default(&det);
    let s = score(&l.tracks, &truth);
    eprintln!("small steps: {s:?}");
    assert!(s.reference_links > 1000, "{s:?}");
    assert!(s.correct_fraction >= 0.999, "correct links {}", s.correct_fraction);
    assert!(s.covered_first_to_last >= 0.99, "covered first to last {}", s.covered_first_to_last);

    // Detection misses (rows dropped from what the linker sees, truth kept): memory bridges them.
    let missed = drop_detections(&det, 0.01, 9).unwrap();
    let s = score(&link_default(&missed).tracks, &truth);
    eprintln!("1 % misses: {s:?}");
    assert!(s.correct_fraction >= 0.995 && s.false_fraction < 0.005, "{s:?}");
}

#[test]
fn large_steps_end_to_end_stay_near_the_best_possible() {
    // RMS 0.2 d_s per cycle with 5 % of the steps three times wider (tails beyond 0.5 d_s, the
    // target), then RMS 0.5 d_s (beyond the spacing: many links are ambiguous for any method). The
    // search radius is d_s; the ceiling is a global optimal assignment of the true positions.
    let sc = scene(18.0, false, 6);
    for (rms, tails, hard) in [(0.4, 0.05, false), (1.0, 0.0, true)] {
        let series =
            SeriesSettings { rms_step: rms, tail_fraction: tails, phi_width: 2.0, ..SeriesSettings::new(4) };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        let truth = exp.truth_in_view();
        let best = best_possible(&truth).unwrap();
        let det = locate_fast(&exp, &sc);
        let params = LinkParams { search_radius: Some(2.0), ..LinkParams::default() };
        let l = link(&det, &params.validate().unwrap(), &ProgressBar::hidden()).unwrap();
        let s = score(&l.tracks, &truth);
        eprintln!("RMS {rms} mm: best possible {best:?}\nend to end {s:?}\nwarnings {:?}", l.warnings);
        assert!(!hard || best.fraction < 0.95, "some links should be ambiguous: {best:?}");
        // Beyond the spacing the located positions' errors tip ambiguous assignments: measured 2.5
        // points below the best possible at RMS 0.5 d_s (1 mm) with the continuum drive, 4.0 points
        // (58.2 % vs 62.3 %) since the series' wall layers hold the continuum's wall strips (in this
        // 18 mm box the two 6 mm layers are two thirds of the height, and their spheres sit closer
        // together, so more of them are ambiguous). At 0.2 d_s the gap is a few links of ~800 (5
        // since the relaxation keeps the drift, 0.6 points).
        let slack = if hard { 0.05 } else { 0.01 };
        assert!(
            s.correct_fraction >= best.fraction - slack,
            "RMS {rms} mm: end to end {} vs best possible {}",
            s.correct_fraction,
            best.fraction
        );
    }
}

/// In a dense packing the expected wrong links are calibrated by a simulation that keeps the
/// packing (the moved pilot cycles' overlaps relaxed): the true positions of a rendered-scale
/// series at RMS 0.4 d_s per cycle (no rendering, so the wrong links are the linker's alone).
/// Before the relaxation the estimate was 30–90× low on such series (located); here it measured
/// 0.90, 0.87, 0.98, 0.75 and 0.76 of the actual on seeds 6–10 (the README's Linking section has
/// the located series).
#[test]
fn expected_wrong_links_in_a_packing_are_calibrated() {
    let sc = scene(18.0, false, 6);
    let series = SeriesSettings { rms_step: 0.8, phi_width: 2.0, ..SeriesSettings::new(6) };
    let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
    let truth = exp.truth_in_view();
    let det = Positions::new(truth.rows.iter().map(|p| Particle { particle: None, ..p.clone() }).collect());
    let l = link_default(&det);
    let s = score(&l.tracks, &truth);
    let learned = l.stats.learned.as_ref().unwrap();
    let (e, wrong) = (l.stats.expected_wrong, s.false_links as f64);
    eprintln!("expected wrong {e:.1}, actual {wrong} of {} links; {learned:?}", s.track_links);
    assert!(learned.hard_spheres, "a rendered packing's spheres do not overlap: {learned:?}");
    assert!(wrong > 100.0 && e > 0.6 * wrong && e < 1.5 * wrong, "expected {e}, actual {wrong}");
}

#[test]
fn shear_offset_and_field_of_view_end_to_end() {
    // A bulk shear offset of up to 0.45 d_s per cycle at the top, spheres leaving and entering a view
    // 2 mm inside the walls: the linker's drift removal takes the offset out (beyond about the search
    // radius, 0.6 d_s, it no longer can: 55 % correct links at 0.9 d_s). Spheres cut by the image
    // edges are located poorly or not at all: they are the misses and the false links left.
    let sc = scene(18.0, false, 8);
    let series = SeriesSettings {
        rms_step: 0.1,
        shear: 0.05,
        fov_margin: Some(2.0),
        phi_width: 2.0,
        ..SeriesSettings::new(4)
    };
    let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
    let truth = exp.truth_in_view();
    assert!(truth.len() < exp.truth().len());
    let det = locate_fast(&exp, &sc);
    let params = LinkParams { drift: Some(true), ..LinkParams::default() };
    let l = link(&det, &params.validate().unwrap(), &ProgressBar::hidden()).unwrap();
    let s = score(&l.tracks, &truth);
    let fixed = LinkParams { learn: false, ..LinkParams::default() };
    let plain =
        score(&link(&det, &fixed.validate().unwrap(), &ProgressBar::hidden()).unwrap().tracks, &truth);
    // At defaults the shear is seen in the pilot links and removed.
    let learned = link_default(&det);
    assert!(learned.stats.drift_removed, "{:?}", learned.stats.learned);
    let ls = score(&learned.tracks, &truth);
    eprintln!("shear + view: {s:?}\nlearned: {ls:?}\nwithout drift removal: {plain:?}");
    assert!(s.correct_fraction >= 0.99 && ls.correct_fraction >= 0.99, "{s:?} {ls:?}");
    assert!((s.missed_truth as f64) < 0.15 * truth.len() as f64, "{s:?}");
    assert!(s.correct_fraction > plain.correct_fraction, "drift removal should help: {plain:?}");
}

#[test]
fn drift_from_truth_has_the_chosen_sign() {
    // Mixed start, strong segregation: small sink and large rise, for both flux functions.
    let mut sc = scene(32.0, true, 2);
    sc.packing.box_mm = BoxMm::new(12.0, 12.0, 32.0).unwrap();
    sc.packing.fraction = 0.5;
    for (flux, kappa) in [(FluxKind::Quadratic, 0.0), (FluxKind::Cubic, 0.89)] {
        let series = SeriesSettings {
            flux,
            kappa,
            sr: 0.05,
            theta_max_deg: 30.0,
            phi_width: 2.0,
            ..SeriesSettings::new(6)
        };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        let [small, large] = mean_drift(&exp.truth());
        assert!(small < 0.0 && large > 0.0, "{flux}: small {small} mm, large {large} mm per cycle");
        // No drift asked, none beyond the noise of the random steps.
        let still = make_series(&sc, &SeriesSettings { sr: 0.0, ..series }, &ProgressBar::hidden()).unwrap();
        let [s0, l0] = mean_drift(&still.truth());
        assert!(s0.abs() < 0.2 * small.abs() && l0.abs() < 0.2 * large, "{flux}: {s0}, {l0}");
    }
}

fn rims(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_rims")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-series-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn cli_writes_an_experiment_folder() {
    let dir = temp("cli");
    let d = dir.to_str().unwrap();
    let (ok, err) = rims(&[
        "--quiet",
        "render",
        d,
        "--box",
        "10,10,12",
        "--voxel",
        "0.25,0.25,0.25",
        "--diameters",
        "2,4",
        "--phi",
        "0.5",
        "--clean",
        "--cycles",
        "3",
        "--rms-step",
        "0.1",
        "--shear",
        "0.01",
        "--fov-margin",
        "1",
    ]);
    assert!(ok, "{err}");
    let cycles = list_cycles(&dir).unwrap();
    assert_eq!(cycles.iter().map(|c| c.cycle).collect::<Vec<_>>(), vec![0, 1, 2]);
    let truth = read_positions(&dir.join("truth.csv")).unwrap();
    assert_eq!(truth.n_frames(), 3);
    assert!(truth.rows.iter().all(|p| p.particle.is_some() && p.x >= 0.0 && p.x <= 8.0));
    let toml: toml::Table = std::fs::read_to_string(dir.join("series.toml")).unwrap().parse().unwrap();
    assert_eq!(toml["series"]["cycles"].as_integer(), Some(3));
    assert_eq!(toml["series"]["flux"].as_str(), Some("quadratic"));
    assert_eq!(toml["series"]["fov_margin"].as_float(), Some(1.0));
    assert!(toml["derived"]["amplitude_mm"].as_float().unwrap() > 2.0);
    let _ = std::fs::remove_dir_all(&dir);

    // Bad input: the message names the parameter; nothing is written.
    let bad = temp("bad");
    let b = bad.to_str().unwrap();
    let base =
        ["render", b, "--box", "10,10,12", "--voxel", "0.25,0.25,0.25", "--diameters", "2,4", "--phi", "0.5"];
    for (extra, word) in [
        (&["--cycles", "0"][..], "cycles"),
        (&["--cycles", "2", "--sr", "-1"][..], "S_r"),
        (&["--cycles", "2", "--flux", "cubic", "--kappa", "1.2"][..], "kappa"),
        (&["--cycles", "2", "--fov-margin", "4.5"][..], "fov_margin"),
        (&["--cycles", "2", "--flux", "linear"][..], "flux"),
        (&["--cycles", "2", "--drive", "gravity"][..], "drive"),
        (&["--sr", "0.1"][..], "required arguments"),
    ] {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        let (ok, err) = rims(&args);
        assert!(!ok && err.contains(word), "{extra:?}: {err}");
        assert!(!Path::new(b).join("truth.csv").exists());
    }
}

/// Scores a folder written by `scripts/bench_series.sh` (`RIMS_SERIES_DIR`, with `tracks.csv` and
/// `truth.csv`): prints the link scores and the best possible.
#[test]
#[ignore]
fn paper_series_from_disk() {
    let dir = PathBuf::from(std::env::var("RIMS_SERIES_DIR").expect("set RIMS_SERIES_DIR"));
    let truth = read_positions(&dir.join("truth.csv")).unwrap();
    let tracks = read_positions(&dir.join("tracks.csv")).unwrap();
    let s = score_links(&tracks, &truth, &ScoreParams { tolerance: 1.0, gate: None }.validate().unwrap())
        .unwrap();
    let best = best_possible(&truth).unwrap();
    let [small, large] = mean_drift(&truth);
    let text = std::fs::read_to_string(dir.join("series.toml")).unwrap();
    let series = parse_series_toml(&text).unwrap();
    let toml: toml::Table = text.parse().unwrap();
    let ext: Vec<f64> =
        toml["derived"]["view_extent_mm"].as_array().unwrap().iter().map(|v| v.as_float().unwrap()).collect();
    let view = BoxMm::new(ext[0], ext[1], ext[2]).unwrap();
    let zone = zone_drift(&truth, view, &series, (0.1, 0.9)).unwrap();
    println!(
        "links: {} true, {} found; correct {:.4} %, false {:.4} %; completeness {:.4} %; covered first to last \
         {:.4} % of {} trajectories",
        s.reference_links,
        s.track_links,
        100.0 * s.correct_fraction,
        100.0 * s.false_fraction,
        100.0 * s.completeness,
        100.0 * s.covered_first_to_last,
        s.true_trajectories
    );
    println!(
        "ISBI α {:.4}, β {:.4}, JSC {:.4}, JSC_θ {:.4}; unmatched detections {}, missed truth points {}",
        s.alpha, s.beta, s.jaccard_detections, s.jaccard_tracks, s.unmatched_points, s.missed_truth
    );
    println!("best possible (true positions): {:.4} % of {} links", 100.0 * best.fraction, best.true_links);
    println!("mean vertical drift from truth: small {small:+.4} mm, large {large:+.4} mm per cycle");
    println!(
        "in the mixed zone (0.1 ≤ local φ ≤ 0.9): small {:+.4} mm ({} steps; kinematics {:+.4} mm), large {:+.4} mm \
         ({} steps; kinematics {:+.4} mm) per cycle",
        zone.measured[0], zone.steps[0], zone.imposed[0], zone.measured[1], zone.steps[1], zone.imposed[1]
    );
}

/// Issue 12's sweep end to end (scripts/link_learned_sweep.sh runs it too): rendered and located
/// 2/4 mm series (6 cycles, 18 mm tall), RMS 3D step from 0.1 to 0.6 d_s: rims at its learned
/// defaults, at the fixed old defaults and tuned (R = 3 × the RMS step, ≥ 1.2 mm, memory 0), against
/// the optimal assignment of the true positions in view. Prints a CSV table.
#[test]
#[ignore]
fn learned_linking_end_to_end() {
    // One series per step size is ~1,300 links: a few links are tenths of a point. More packings
    // (`RIMS_E2E_SEEDS=6,7,8`) tell a change from that noise.
    let seeds: Vec<u64> = std::env::var("RIMS_E2E_SEEDS")
        .map(|s| s.split(',').map(|x| x.trim().parse().unwrap()).collect())
        .unwrap_or_else(|_| vec![6]);
    eprintln!(
        "seed,rms_step_ds,best_possible,rims_learned,rims_fixed_defaults,rims_tuned,learned_radius_small_mm,memory,drift,\
         learned_links,learned_wrong_links,learned_expected_wrong"
    );
    for (seed, ratio) in seeds.iter().flat_map(|&s| [0.1, 0.2, 0.3, 0.35, 0.4, 0.5, 0.6].map(|r| (s, r))) {
        let sc = scene(18.0, false, seed);
        let rms = ratio * 2.0;
        let series = SeriesSettings { rms_step: rms, phi_width: 2.0, ..SeriesSettings::new(6) };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        let truth = exp.truth_in_view();
        let best = best_possible(&truth).unwrap().fraction;
        let det = locate_all(&exp, &sc);
        if let Ok(dir) = std::env::var("RIMS_E2E_DIR") {
            let d = PathBuf::from(dir).join(if seed == 6 {
                format!("step_{ratio}")
            } else {
                format!("seed{seed}_step_{ratio}")
            });
            std::fs::create_dir_all(&d).unwrap();
            rims::io::tables::write_positions(&d.join("truth.csv"), &truth).unwrap();
            rims::io::tables::write_positions(&d.join("detections.csv"), &det).unwrap();
        }
        let run = |p: LinkParams| link(&det, &p.validate().unwrap(), &ProgressBar::hidden()).unwrap();
        let learned = run(LinkParams::default());
        let fixed = run(LinkParams { learn: false, ..LinkParams::default() });
        let tuned = run(LinkParams {
            learn: false,
            search_radius: Some((3.0 * rms).max(1.2)),
            memory: Some(0),
            ..LinkParams::default()
        });
        let c = |l: &Linked| score(&l.tracks, &truth).correct_fraction;
        let sl = score(&learned.tracks, &truth);
        eprintln!(
            "{seed},{ratio},{best:.5},{:.5},{:.5},{:.5},{:.3},{},{},{},{},{:.1}",
            c(&learned),
            c(&fixed),
            c(&tuned),
            learned.stats.radius[0],
            learned.stats.memory,
            learned.stats.drift_removed,
            sl.track_links,
            sl.false_links,
            learned.stats.expected_wrong
        );
    }
}
