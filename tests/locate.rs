//! Locate against ground truth: the shipped test scenes, the paper-scale scene, and bad input.

use indicatif::ProgressBar;
use rims::geometry::{BoxMm, VoxelSize};
use rims::io::stack::read_volume;
use rims::io::tables::read_positions;
use rims::locate::{LocateError, LocateSettings, Locator};
use rims::score::detect::{DetectionScore, score_detections};
use rims::synth::{Effects, PackSettings, SceneSettings, make_scene, positions};
use rims::table::Positions;
use rims::volume::Volume;
use std::path::Path;
use std::process::Command;

fn locate(volume: Volume, diameters: [f64; 2]) -> (Positions, rims::locate::LocateReport) {
    let loc = Locator::new(volume.grid(), LocateSettings { diameters, ..Default::default() }).unwrap();
    let r = loc.locate(volume, &ProgressBar::hidden()).unwrap();
    (Positions::new(r.particles), r.report)
}

fn score_testdata(name: &str) -> DetectionScore {
    let dir = Path::new("testdata").join(name);
    let volume = read_volume(&dir.join("stack.tif"), None).unwrap();
    let voxel = volume.voxel;
    let (found, _) = locate(volume, [2.0, 4.0]);
    let truth = read_positions(&dir.join("truth.csv")).unwrap();
    score_detections(&truth, &found, None, Some(voxel)).unwrap()
}

fn assert_quality(s: &DetectionScore, min_f1: f64, max_rmse_voxels: f64, max_bias_voxels: f64) {
    assert_eq!(s.species.len(), 2, "both sizes present");
    for sp in &s.species {
        assert!(sp.f1 >= min_f1, "{:?}: F1 {} < {min_f1}", sp.species, sp.f1);
        assert_eq!(sp.interior_ghosts, 0, "{:?}: interior ghosts", sp.species);
        let (r, b) = (sp.rmse_voxels.unwrap(), sp.bias_voxels.unwrap());
        for a in 0..3 {
            assert!(
                r[a] <= max_rmse_voxels,
                "{:?} axis {a}: RMSE {} voxel > {max_rmse_voxels}",
                sp.species,
                r[a]
            );
            assert!(b[a].abs() <= max_bias_voxels, "{:?} axis {a}: bias {} voxel", sp.species, b[a]);
        }
    }
    let l = s.locking.as_ref().unwrap();
    assert!(l.chi2.iter().all(|&c| c < 25.0), "pixel locking: {:?}", l.chi2);
}

#[test]
fn testdata_default_effects_are_found_sub_voxel() {
    for name in ["layered_default", "mixed_default"] {
        assert_quality(&score_testdata(name), 1.0, 0.05, 0.02);
    }
}

#[test]
fn testdata_noise_free_reaches_a_hundredth_of_a_voxel() {
    assert_quality(&score_testdata("layered_clean"), 1.0, 0.01, 0.01);
}

/// `destreak = on` forces both steps, the model's division of the lines included, even on a scan
/// without stripes (where `auto` measures them and leaves them); the centres stay where they were.
#[test]
fn destreak_on_divides_the_stripes_out_whatever_their_score() {
    use rims::preprocess::{PreprocessSettings, Toggle};
    let dir = Path::new("testdata").join("layered_clean");
    let run = |destreak: Toggle| {
        let volume = read_volume(&dir.join("stack.tif"), None).unwrap();
        let preprocess = PreprocessSettings { destreak, ..Default::default() };
        let loc = Locator::new(
            volume.grid(),
            LocateSettings { diameters: [2.0, 4.0], preprocess, ..Default::default() },
        )
        .unwrap();
        let r = loc.locate(volume, &ProgressBar::hidden()).unwrap();
        (
            r.report.stripes.expect("stripes measured"),
            r.report.preprocess.destreaked,
            Positions::new(r.particles),
        )
    };
    let (auto, _, _) = run(Toggle::Auto);
    let (on, pre, found) = run(Toggle::On);
    assert!(!auto.divided && on.divided && pre, "auto {auto:?}, on {on:?}");
    let truth = read_positions(&dir.join("truth.csv")).unwrap();
    let voxel = read_volume(&dir.join("stack.tif"), None).unwrap().voxel;
    assert_quality(&score_detections(&truth, &found, None, Some(voxel)).unwrap(), 1.0, 0.02, 0.02);
}

#[test]
fn testdata_anisotropic_voxels() {
    // dy = 2·dx: a small sphere spans only five slices.
    assert_quality(&score_testdata("anisotropic_dy2dx"), 1.0, 0.05, 0.03);
}

#[test]
fn paper_scale_scene_meets_the_targets() {
    let settings = SceneSettings {
        seed: 1,
        voxel: VoxelSize::isotropic(0.2).unwrap(),
        packing: PackSettings::new(BoxMm::new(51.0, 37.0, 87.0).unwrap(), 4.0, 8.0, 0.5),
        effects: Effects::realistic(),
    };
    let scene = make_scene(&settings, &ProgressBar::hidden()).unwrap();
    let truth = positions(&scene.packing.spheres, 0);
    let (found, report) = locate(scene.volume, [4.0, 8.0]);
    let s = score_detections(&truth, &found, None, Some(settings.voxel)).unwrap();
    assert_quality(&s, 0.999, 0.05, 0.01);
    assert!(report.warnings.iter().all(|w| !w.contains("poor fit")), "{:?}", report.warnings);
    // Every particle carries a finite residual and uncertainty.
    assert!(found.rows.iter().all(|p| p.residual.unwrap().is_finite() && p.uncertainty.unwrap() > 0.0));
}

#[test]
fn bad_parameters_and_stacks_give_clear_errors() {
    let volume = read_volume(Path::new("testdata/layered_default/stack.tif"), None).unwrap();
    let grid = volume.grid();
    let err = |d: [f64; 2]| {
        Locator::new(grid, LocateSettings { diameters: d, ..Default::default() }).err().unwrap()
    };
    assert!(matches!(err([2.0, 40.0]), LocateError::DiameterTooLarge { .. }));
    assert_eq!(err([-2.0, 4.0]).to_string(), "diameters[0]: must be > 0 (got -2)");
    assert!(err([4.0, 2.0]).to_string().contains("large diameter 2 mm is below the small 4 mm"));
    // A featureless stack is refused, not answered with confident nonsense.
    let mut flat = volume.clone();
    flat.data.fill(120.0);
    let loc = Locator::new(grid, LocateSettings { diameters: [2.0, 4.0], ..Default::default() }).unwrap();
    let e = loc.locate(flat, &ProgressBar::hidden()).unwrap_err();
    assert!(e.to_string().contains("no usable contrast"), "{e}");
}

fn rims(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_rims")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn cli_locates_scores_and_refuses_nonsense() {
    let dir = std::env::temp_dir().join(format!("rims-locate-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("positions.csv");
    let out_s = out.to_str().unwrap();
    let stack = "testdata/mixed_default/stack.tif";
    let (ok, err) = rims(&["locate", stack, "--diameters", "2,4", "--out", out_s, "--quiet"]);
    assert!(ok, "{err}");
    let (ok, err) =
        rims(&["score", "testdata/mixed_default/truth.csv", out_s, "--voxel", "0.2,0.2,0.2", "--json"]);
    assert!(ok, "{err}");
    // The imaging model measured from the stack sits beside the table.
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("positions.csv.json")).unwrap()).unwrap();
    let frame = &meta["frames"][0];
    assert_eq!(frame["polarity"], "dark");
    let psf: Vec<f64> =
        frame["psf_sigma_xyz_mm"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!(psf.len() == 3 && psf.iter().all(|s| s.is_finite() && *s >= 0.0 && *s < 0.5), "{psf:?}");
    let before = std::fs::read(&out).unwrap();
    for (args, needle) in [
        (vec!["--voxel", "-0.2,0.2,0.2", "--diameters", "2,4"], "dx"),
        (vec!["--diameters", "2,40"], "does not fit"),
        (vec!["--diameters", "2"], "diameters"),
    ] {
        let mut a = vec!["locate", stack, "--out", out_s];
        a.extend(args);
        let (ok, err) = rims(&a);
        assert!(!ok && err.contains(needle), "{a:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    }
    let (ok, err) = rims(&["locate", "testdata/nope.tif", "--diameters", "2,4", "--out", out_s]);
    assert!(!ok && err.contains("nope.tif"), "{err}");
    // Failed runs left the earlier result alone.
    assert_eq!(std::fs::read(&out).unwrap(), before);
    std::fs::remove_dir_all(&dir).unwrap();
}
