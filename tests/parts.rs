//! A scan located in parts (as one too big for memory is) against the same scan located whole, on
//! a scan drawn by the independent reference renderer (tests/common/refrender.rs).

mod common;

use common::refrender::{self, EdgeFamily, RefScene};
use indicatif::ProgressBar;
use rims::geometry::VoxelSize;
use rims::io::stack::{BitDepth, ReadOptions, StackShape, read_stack_slices, stack_shape, write_tiff};
use rims::locate::parts::{self, Plan};
use rims::locate::{LocateResult, LocateSettings, Locator, ScanModel};
use rims::preprocess::{PreprocessSettings, Toggle};
use rims::score::detect::score_detections;
use rims::table::{Particle, Positions, Species};
use rims::volume::Volume;
use std::collections::HashMap;
use std::path::Path;

/// A scan long along y (the page order), with the sheet, light falloff and streaks.
fn scene(seed: u64) -> RefScene {
    RefScene {
        box_mm: [16.0, 36.0, 16.0],
        voxel: [0.4, 0.4, 0.4],
        psf: [0.1, 0.3, 0.1],
        falloff: 0.3,
        streaks: 0.02,
        noise: 0.04,
        edge: EdgeFamily::PartialVolume { sub: 3 },
        seed,
        ..RefScene::small()
    }
}

fn write_scene(dir: &Path, seed: u64) -> (std::path::PathBuf, Positions, VoxelSize) {
    let s = scene(seed);
    let (img, balls) = refrender::render(&s);
    let voxel = VoxelSize::new(s.voxel[0], s.voxel[1], s.voxel[2]).unwrap();
    let path = dir.join("scan.tif");
    write_tiff(&path, &Volume::new(img, voxel), BitDepth::Eight).unwrap();
    let truth = Positions::new(
        balls
            .iter()
            .map(|b| Particle::new(0, b.c, b.d, if b.species == 0 { Species::Small } else { Species::Large }))
            .collect(),
    );
    (path, truth, voxel)
}

/// The largest distance (mm) from a sphere of `a` to the nearest of `b`, and whether every sphere
/// of each has a partner within a tenth of a diameter in the other.
fn largest_difference(a: &[Particle], b: &[Particle]) -> (f64, bool) {
    let nearest = |p: &Particle, set: &[Particle]| {
        set.iter()
            .map(|q| ((p.x - q.x).powi(2) + (p.y - q.y).powi(2) + (p.z - q.z).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min)
    };
    let worst = a.iter().map(|p| nearest(p, b)).fold(0.0f64, f64::max);
    let back = b.iter().map(|p| nearest(p, a)).fold(0.0f64, f64::max);
    (worst.max(back), a.len() == b.len() && worst.max(back) < 0.1 * 2.0)
}

/// Settings that split a scan of this scene into parts of `slices` slices, each read with
/// `overlap` large diameters more on both sides.
fn split_settings(slices: usize, overlap: f64, destreak: Toggle) -> LocateSettings {
    LocateSettings {
        diameters: [2.0, 4.0],
        part_slices: Some(slices),
        part_overlap: overlap,
        preprocess: PreprocessSettings { destreak, ..Default::default() },
        ..LocateSettings::default()
    }
}

/// The imaging model measured on a whole scan and the scan located whole with it, per stripe
/// setting (the split does not change either).
type Held = HashMap<u8, (ScanModel, LocateResult)>;

/// The scan at `path` located whole with the model measured on it (kept in `held`) and located in
/// `plan`'s parts with that model held: (whole, parts).
fn whole_and_parts(
    path: &Path,
    shape: &StackShape,
    voxel: VoxelSize,
    settings: &LocateSettings,
    plan: &Plan,
    held: &mut Held,
) -> (Vec<Particle>, Vec<Particle>) {
    let read = ReadOptions::default();
    let hidden = ProgressBar::hidden();
    let (scan, one) = &*held.entry(settings.preprocess.destreak as u8).or_insert_with(|| {
        let whole = || Volume::new(read_stack_slices(path, &read, 0..shape.slices).unwrap().data, voxel);
        let loc = Locator::new(whole().grid(), *settings).unwrap();
        let (_, scan) = loc.measure(whole(), &hidden).unwrap();
        let one = loc.locate_with(whole(), &scan, &hidden).unwrap();
        (scan, one)
    });
    let mut locators = HashMap::new();
    let (split, _) =
        parts::locate_parts_with(path, voxel, plan, settings, &read, scan, &mut locators, &hidden).unwrap();
    (one.particles.clone(), split)
}

#[test]
fn a_scan_in_parts_equals_the_whole_scan_with_the_same_model() {
    let dir = std::env::temp_dir().join(format!("rims-parts-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (path, truth, voxel) = write_scene(&dir, 4);
    let read = ReadOptions::default();
    let shape = stack_shape(&path, &read).unwrap();
    assert_eq!(shape.slices, 90);
    // 4 parts of 23 slices (9.2 mm) and 9 of 10 (4 mm), each read with 50 slices (20 mm, the
    // default of 5 large diameters) more on both sides: the whole scan and the parts located with
    // one held model. What the cut faces do fades with the distance from them, ~7× per 2 mm,
    // through the chains of touching neighbours whose coupled steps are solved jointly; at 4 large
    // diameters a refinement decision taken on a threshold (a step at the convergence tolerance or
    // the wake limit) now and then went the other way on that difference, ending a sphere elsewhere
    // within the tolerance (up to 4.7·10⁻⁵ mm over seeds 4–7 of this scene; 5.4·10⁻⁴ mm with the
    // stripes left in, seed 4), and at 5 the largest difference over those seeds, both splits,
    // stripes in and out, was 9.4·10⁻⁷ mm (2026-12-25). (χ² maps on tiles fixed to the scan, the
    // parts' maps then the whole scan's bit for bit, changed no difference by more than 1 %: the
    // differences are the refinement's, not the maps'.)
    // The bound is ~10 % above the worst of those 16 cases: a flip stays possible on another
    // machine whose FFT kernels round differently (rustfft picks them at run time), and would show
    // here as ~10⁻⁵ mm. With 50 slices of overlap on 90, 2 of the 4 parts and 3 of the 9 read
    // every slice, so fewer cut faces are tried than before.
    // Both splits measure the model on all 90 slices (a part with its overlaps spans them), so the
    // model and the whole scan located with it serve both.
    // The scene has stripes along the beam (2 % per line), divided out against the model
    // (`locate::streaks`) in the 9 parts and left in the 4: a part's lines near its cut faces miss
    // the spheres beyond them, and that too fades over the overlap.
    let mut held = Held::new();
    for (slices, parts, destreak) in [(23, 4, Toggle::Off), (10, 9, Toggle::Auto)] {
        let settings = split_settings(slices, LocateSettings::default().part_overlap, destreak);
        let plan: Plan =
            parts::plan(&path, &shape, voxel, &settings, &read).unwrap().expect("parts asked for");
        assert_eq!(plan.cores.len(), parts);
        assert_eq!(plan.measure_range(), 0..90);
        let (one, split) = whole_and_parts(&path, &shape, voxel, &settings, &plan, &mut held);
        let (diff, paired) = largest_difference(&one, &split);
        eprintln!(
            "{parts} parts, destreak {destreak}: {} whole, {} in parts; largest difference {diff:.3e} mm",
            one.len(),
            split.len()
        );
        assert!(paired, "{} whole against {} in parts", one.len(), split.len());
        assert!(diff < 1e-6, "{parts} parts: largest difference {diff} mm");
        // And both are right: every sphere found, none twice.
        let found = Positions::new(split);
        let s = score_detections(&truth, &found, None, Some(voxel)).unwrap();
        for sp in &s.species {
            assert!(sp.f1 > 0.999, "{sp:?}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

fn rims(args: &[&str]) -> (bool, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rims")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn a_scan_over_the_memory_budget_is_located_in_parts() {
    let dir = std::env::temp_dir().join(format!("rims-parts-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (path, truth, voxel) = write_scene(&dir, 4);
    let scan = path.to_str().unwrap();
    let whole = dir.join("whole.csv");
    let split = dir.join("split.csv");
    let (ok, err) = rims(&["locate", scan, "--diameters", "2,4", "--out", whole.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(!err.contains("located in"), "{err}");
    // 40 × 40 voxels a slice at 10 B/voxel: 1.07 MB holds 67 slices of the 90.
    let budget = "0.001";
    let (ok, err) = rims(&[
        "locate",
        scan,
        "--diameters",
        "2,4",
        "--memory-gb",
        budget,
        "--out",
        split.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("raise --memory-gb") && err.contains("scan.tif"), "{err}");
    assert!(!split.exists());
    let (ok, err) = rims(&[
        "locate",
        scan,
        "--diameters",
        "2,4",
        "--memory-gb",
        budget,
        "--part-overlap",
        "1.5",
        "--out",
        split.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    // 15 slices of overlap (1.5 × 4 mm) on both sides leave 37 of the 67 for each of 3 parts.
    assert!(err.contains("located in 3 parts of 30 slices"), "{err}");
    for table in [&whole, &split] {
        let found = rims::io::tables::read_positions(table).unwrap();
        let s = score_detections(&truth, &found, None, Some(voxel)).unwrap();
        for sp in &s.species {
            assert!(sp.f1 > 0.999 && sp.rmse_3d_mm < 0.1 * voxel.dx(), "{}: {sp:?}", table.display());
        }
    }
    let meta = std::fs::read_to_string(dir.join("split.csv.json")).unwrap();
    assert!(meta.contains("\"parts\": 3"), "{meta}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn slices_beyond_the_stack_are_an_error() {
    let dir = std::env::temp_dir().join(format!("rims-parts-range-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let voxel = VoxelSize::isotropic(0.5).unwrap();
    let path = dir.join("small.tif");
    write_tiff(&path, &Volume::new(ndarray::Array3::from_elem((5, 4, 3), 10.0), voxel), BitDepth::Eight)
        .unwrap();
    let read = ReadOptions::default();
    assert_eq!(stack_shape(&path, &read).unwrap().slices, 5);
    assert_eq!(read_stack_slices(&path, &read, 1..4).unwrap().data.dim(), (3, 4, 3));
    let e = read_stack_slices(&path, &read, 3..7).unwrap_err().to_string();
    assert!(e.contains("small.tif") && e.contains("slices 3 to 7") && e.contains("has 5"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
#[ignore = "the table of parts against the whole scan over seeds and overlaps, ~1 min: RIMS_PARTS_SEEDS=4,5,6,7 RIMS_PARTS_OVERLAPS=4,5 cargo test --release --test parts over_seeds -- --ignored --nocapture"]
fn parts_against_the_whole_over_seeds_and_overlaps() {
    // The largest difference (mm) between the scan located whole and in parts, both with one held
    // model, for the two splits of the test above with the stripes left in and divided out.
    let list = |name: &str, default: &str| -> Vec<f64> {
        std::env::var(name)
            .unwrap_or_else(|_| default.into())
            .split(',')
            .map(|v| v.trim().parse().unwrap_or_else(|_| panic!("{name}: {v} is not a number")))
            .collect()
    };
    let (seeds, overlaps) = (list("RIMS_PARTS_SEEDS", "4,5,6,7"), list("RIMS_PARTS_OVERLAPS", "4,5"));
    let read = ReadOptions::default();
    eprintln!(
        "| seed | overlap | 4 parts, stripes in | 4 parts, divided out | 9 parts, in | 9 parts, divided out |"
    );
    eprintln!("|---|---|---|---|---|---|");
    for &seed in &seeds {
        let dir = std::env::temp_dir().join(format!("rims-parts-seeds-{}-{seed}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (path, _, voxel) = write_scene(&dir, seed as u64);
        let shape = stack_shape(&path, &read).unwrap();
        let mut held = Held::new();
        for &overlap in &overlaps {
            let mut cells = Vec::new();
            for (slices, destreak) in
                [(23, Toggle::Off), (23, Toggle::Auto), (10, Toggle::Off), (10, Toggle::Auto)]
            {
                let settings = split_settings(slices, overlap, destreak);
                let plan = parts::plan(&path, &shape, voxel, &settings, &read).unwrap().unwrap();
                // Only where the model is measured on the whole scan is it the whole locate's.
                if plan.measure_range() != (0..shape.slices) {
                    cells.push("–".to_string());
                    continue;
                }
                let (one, split) = whole_and_parts(&path, &shape, voxel, &settings, &plan, &mut held);
                let (diff, paired) = largest_difference(&one, &split);
                cells.push(if paired { format!("{diff:.1e}") } else { format!("unpaired ({diff:.1e})") });
            }
            eprintln!("| {seed} | {overlap} | {} |", cells.join(" | "));
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
