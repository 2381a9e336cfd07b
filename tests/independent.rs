//! The locator judged on scans it did not draw: the independent reference renderer
//! (tests/common/refrender.rs) shares no model code with rims. Each scene is small (24 × 20 × 24 mm,
//! 2/4 mm spheres at 0.2 mm voxels) so the suite stays fast; the paper-scale figures in the README come
//! from the same renderer through `scripts/accuracy_independent.sh`.

mod common;

use common::refrender::{self, EdgeFamily, RefScene};
use indicatif::ProgressBar;
use rims::geometry::VoxelSize;
use rims::locate::{LocateError, LocateResult, LocateSettings, Locator};
use rims::preprocess::Polarity;
use rims::score::detect::{match_within, score_detections};
use rims::table::{Particle, Positions, Species};
use rims::volume::Volume;

struct Outcome {
    result: LocateResult,
    truth: Positions,
    found: Positions,
}

fn locate(scene: &RefScene, settings: LocateSettings) -> Result<Outcome, LocateError> {
    let (img, balls) = refrender::render(scene);
    // Quantise as an 8-bit camera would.
    let img = img.mapv(|v| v.round().clamp(0.0, 255.0));
    let voxel = VoxelSize::new(scene.voxel[0], scene.voxel[1], scene.voxel[2]).unwrap();
    let volume = Volume::new(img, voxel);
    let locator = Locator::new(volume.grid(), LocateSettings { diameters: scene.diameters, ..settings })?;
    let result = locator.locate(volume, &ProgressBar::hidden())?;
    let truth = Positions::new(
        balls
            .iter()
            .map(|b| Particle::new(0, b.c, b.d, if b.species == 0 { Species::Small } else { Species::Large }))
            .collect(),
    );
    let found = Positions::new(result.particles.clone());
    Ok(Outcome { result, truth, found })
}

/// Per species: F1, 3D RMSE and worst |bias| per axis, in voxels.
fn score(o: &Outcome, voxel: f64) -> Vec<(f64, f64, f64)> {
    let s = score_detections(&o.truth, &o.found, None, VoxelSize::new(voxel, voxel, voxel).ok()).unwrap();
    s.species
        .iter()
        .map(|sp| {
            let b = sp.bias_voxels.unwrap();
            (sp.f1, sp.rmse_3d_mm / voxel, b.iter().fold(0.0f64, |a, v| a.max(v.abs())))
        })
        .collect()
}

#[test]
fn laser_sheet_and_optics_blur_are_measured_and_do_not_bias() {
    // Sheet σ 0.3 mm (1.5 voxels) along y, optics 0.5 voxel in the plane, noise 4 % of the contrast.
    let scene = RefScene { psf: [0.1, 0.3, 0.1], noise: 0.04, seed: 3, ..RefScene::small() };
    let o = locate(&scene, LocateSettings::default()).unwrap();
    for (f1, rmse, bias) in score(&o, 0.2) {
        assert_eq!(f1, 1.0, "{:?}", o.result.report);
        assert!(rmse < 0.03, "3D RMSE {rmse} voxel");
        assert!(bias < 0.005, "bias {bias} voxel");
    }
    let psf = o.result.report.fitted_psf;
    assert!((psf[1] - 0.3).abs() < 0.03, "sheet σ fitted {} for 0.3 mm", psf[1]);
    assert!((psf[0] - 0.1).abs() < 0.03, "in-plane σ fitted {} for 0.1 mm", psf[0]);
    // Nothing to flatten or destreak on this scan: auto leaves both off, and the lines' light
    // measured against the model shows no stripes.
    assert!(!o.result.report.preprocess.flattened && !o.result.report.preprocess.destreaked);
    let st = o.result.report.stripes.expect("stripes measured");
    assert!(!st.divided && st.spread < 0.005, "{st:?}");
}

/// Stripes along the beam (3 % per line, constant along x) are measured against the fitted model
/// once the spheres are placed, divided out, and the spheres settle again: their light is found
/// within a fifth and the centres are closer to the truth than with the stripes left in.
#[test]
fn stripes_along_the_beam_are_measured_against_the_model() {
    let scene = RefScene { psf: [0.1, 0.3, 0.1], streaks: 0.03, noise: 0.04, seed: 13, ..RefScene::small() };
    let o = locate(&scene, LocateSettings::default()).unwrap();
    let st = o.result.report.stripes.expect("stripes measured");
    assert!(st.divided && (st.spread - 0.03).abs() < 0.006, "{st:?}");
    // The preprocessing's line-to-line test stays off here: the gain below is the model's.
    assert!(!o.result.report.preprocess.destreaked);
    let off = locate(
        &scene,
        LocateSettings {
            preprocess: rims::preprocess::PreprocessSettings {
                destreak: rims::preprocess::Toggle::Off,
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .unwrap();
    assert!(off.result.report.stripes.is_none());
    for ((f1, rmse, _), (_, rmse_off, _)) in score(&o, 0.2).into_iter().zip(score(&off, 0.2)) {
        eprintln!("{st:?}: 3D RMSE {rmse:.4} voxel divided out, {rmse_off:.4} left in");
        assert_eq!(f1, 1.0);
        assert!(rmse < rmse_off, "3D RMSE {rmse} voxel with the stripes divided out, {rmse_off} without");
    }
}

#[test]
fn polydisperse_spheres_get_their_own_diameters() {
    let scene = RefScene { psf: [0.1, 0.25, 0.1], noise: 0.04, spread: 0.03, seed: 5, ..RefScene::small() };
    let o = locate(&scene, LocateSettings::default()).unwrap();
    let truth: Vec<&Particle> = o.truth.rows.iter().collect();
    let found: Vec<&Particle> = o.found.rows.iter().collect();
    let pairs = match_within(&truth, &found, 1.0);
    assert_eq!(pairs.len(), truth.len());
    let err2: f64 = pairs.iter().map(|&(t, f)| (truth[t].diameter - found[f].diameter).powi(2)).sum();
    let rmse = (err2 / pairs.len() as f64).sqrt();
    // The spread itself is 0.06 mm for the small spheres: the fit resolves each sphere's size.
    assert!(rmse < 0.02, "per-particle diameter RMSE {rmse} mm");
    for (f1, rmse, _) in score(&o, 0.2) {
        assert_eq!(f1, 1.0);
        assert!(rmse < 0.05, "3D RMSE {rmse} voxel");
    }
    // Fixing radii keeps the species mean in the diameter column.
    let fixed = locate(&scene, LocateSettings { fixed_radii: true, ..Default::default() }).unwrap();
    let d: Vec<f64> =
        fixed.found.rows.iter().filter(|p| p.species == Species::Small).map(|p| p.diameter).collect();
    assert!(d.iter().all(|v| (v - d[0]).abs() < 1e-12));
}

#[test]
fn light_falling_across_the_beam_is_fitted_with_a_linear_ramp_edge() {
    let scene = RefScene {
        psf: [0.08, 0.2, 0.08],
        edge: EdgeFamily::Ramp { width: 0.2 },
        falloff: 0.35,
        noise: 0.03,
        seed: 7,
        ..RefScene::small()
    };
    let o = locate(&scene, LocateSettings::default()).unwrap();
    for (f1, rmse, bias) in score(&o, 0.2) {
        assert_eq!(f1, 1.0);
        assert!(rmse < 0.03, "3D RMSE {rmse} voxel");
        assert!(bias < 0.005, "bias {bias} voxel");
    }
    let ratio = o.result.report.light_ratio;
    // Light falls to 0.65 of its start across the box (measured at the voxel centres).
    assert!((ratio - 0.65).abs() < 0.03, "light ratio {ratio}");
}

#[test]
fn polarity_is_found_from_the_scan() {
    let dark = RefScene { psf: [0.1, 0.2, 0.1], noise: 0.04, seed: 11, ..RefScene::small() };
    let bright = RefScene { liquid: dark.particle, particle: dark.liquid, ..dark.clone() };
    for (scene, want) in [(&dark, Polarity::Dark), (&bright, Polarity::Bright)] {
        let o = locate(scene, LocateSettings::default()).unwrap();
        assert_eq!(o.result.report.preprocess.polarity, want);
        let [d, b] = o.result.report.preprocess.polarity_fit;
        assert!(d.is_finite() && b.is_finite());
        for (f1, rmse, _) in score(&o, 0.2) {
            assert_eq!(f1, 1.0);
            assert!(rmse < 0.03);
        }
    }
}

#[test]
fn a_scan_without_such_spheres_is_refused() {
    // The scene's spheres are 2 and 4 mm; templates of 8 and 9 mm explain neither polarity.
    let scene = RefScene { psf: [0.1, 0.2, 0.1], noise: 0.04, seed: 13, ..RefScene::small() };
    let (img, _) = refrender::render(&scene);
    let volume = Volume::new(img, VoxelSize::isotropic(0.2).unwrap());
    let locator =
        Locator::new(volume.grid(), LocateSettings { diameters: [8.0, 9.0], ..Default::default() }).unwrap();
    match locator.locate(volume, &ProgressBar::hidden()) {
        Err(LocateError::NoSpheres { .. }) => {}
        other => panic!("expected a refusal, got {:?}", other.map(|r| r.report.count)),
    }
}
