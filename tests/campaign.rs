//! `rims run campaign.toml`: several experiments, the cross-experiment stage, resume without
//! recomputing a finished experiment, shards and their merge, and the campaign file's errors.
//!
//! The experiments are tiny demos (12 mm cubes, d = 2/4 mm, 0.3 mm voxels, 5 cycles), so the
//! figures have little to show; the demo campaign (`pipelines/demo_campaign.toml`) is the one whose
//! figures the README describes.

use indicatif::ProgressBar;
use rims::campaign::{self, Campaign, CampaignError, CampaignOptions};
use rims::pipeline::shard::Shard;
use rims::pipeline::{Stage, StageRun};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rims-campaign-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    d
}

const CAMPAIGN: &str = r#"
name = "tiny"
out = "out"

[cross]
ratio = 100.0
bootstrap = 40

[base]
[base.demo]
cycles = 5
seed = 3
rms_step = 0.3
fraction = 0.45
sr = 0.05
[base.geometry]
voxel = [0.3, 0.3, 0.3]
box = [12.0, 12.0, 12.0]
diameters = [2.0, 4.0]
[base.preprocess]
polarity = "dark"
[base.stats]
bootstrap = 20
[base.checks]
min_particles = 1

[[experiment]]
name = "mid"
label = "Φ = 50 %"
demo = { phi = 0.5 }

[[experiment]]
name = "intruder"
demo = { n_small = 1 }
"#;

fn write_campaign(dir: &Path, text: &str) -> PathBuf {
    let f = dir.join("campaign.toml");
    fs::write(&f, text).unwrap();
    f
}

fn opts(c: &Campaign) -> CampaignOptions {
    CampaignOptions { out: c.out.clone(), force: false, shard: None, merge_only: false }
}

fn run(c: &Campaign, o: &CampaignOptions) -> Result<campaign::CampaignSummary, CampaignError> {
    campaign::run(c, o, &|_, _| ProgressBar::hidden(), &|_| {})
}

/// Per experiment, the stages it computed, leaving out the two a finished experiment repeats by
/// design: the report (cheap, always written) and a fit whose σ came out non-finite (fitted again,
/// as in a single pipeline).
fn computed(s: &campaign::CampaignSummary) -> Vec<(String, Vec<String>)> {
    s.runs
        .iter()
        .map(|(n, r)| {
            let stages = r
                .stages
                .iter()
                .filter(|(s, st)| *st == StageRun::Computed && !matches!(s, Stage::Report | Stage::Fit))
                .map(|(s, _)| s.to_string());
            (n.clone(), stages.collect())
        })
        .collect()
}

#[test]
fn shards_then_merge_then_resume_without_recomputing_a_finished_experiment() {
    let dir = tmp("run");
    let c = Campaign::load(&write_campaign(&dir, CAMPAIGN)).unwrap();
    assert_eq!(c.experiments.len(), 2);
    let o = opts(&c);
    // Shard 0 of 2 runs experiment 0 whole and no cross-experiment stage.
    let shard = |i| CampaignOptions { shard: Some(Shard::new(i, 2).unwrap()), ..opts(&c) };
    let s0 = run(&c, &shard(0)).unwrap();
    assert!(s0.cross.is_none());
    assert_eq!(s0.runs.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), ["mid"]);
    // The merge waits for every experiment, naming the missing ones, and writes nothing.
    let merge = CampaignOptions { merge_only: true, ..opts(&c) };
    match run(&c, &merge) {
        Err(CampaignError::Unfinished { names }) => assert_eq!(names, ["intruder"]),
        other => panic!("expected the unfinished experiment named, got {:?}", other.map(|s| s.runs.len())),
    }
    assert!(!c.out.join("campaign.json").exists(), "nothing written before every experiment is done");
    run(&c, &shard(1)).unwrap();
    let m = run(&c, &merge).unwrap();
    assert!(
        m.runs.iter().all(|(_, r)| r.located.is_empty() && r.reused.len() == r.cycles),
        "a merge locates nothing"
    );
    let cross = m.cross.expect("cross-experiment stage");
    assert_eq!(cross.times.len(), 2);
    // The single small sphere is the intruder: its own height defines t_s. It is found in every
    // cycle (a species this small keeps its given radius, which its ghosts in the large spheres'
    // gaps would drag down) and linked into one track (a species too sparse to learn a step model
    // links within half its spacing).
    assert_eq!(cross.times[1].species, "small");
    let tracks = rims::io::tables::read_tracks(&c.out.join("experiments/intruder/tracks.csv")).unwrap();
    let lone: Vec<_> = tracks.rows.iter().filter(|p| p.species == rims::Species::Small).collect();
    assert_eq!(lone.len(), tracks.n_frames(), "the intruder in every cycle");
    assert!(lone.iter().all(|p| p.particle == lone[0].particle), "one track");
    assert!(cross.times[0].phi > 0.4 && cross.times[0].phi < 0.6, "Φ measured {}", cross.times[0].phi);
    for f in ["segregation_times.csv", "velocities.csv", "rmsd.csv", "campaign.json", "report.md"] {
        assert!(c.out.join(f).is_file(), "{f}");
    }
    for (f, _) in &cross.figures {
        let bytes = fs::read(c.out.join("figures").join(f)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{f}");
    }
    assert!(cross.figures.iter().any(|(f, _)| f == "phi_maps.png"), "{:?}", cross.skipped_figures);
    let report = fs::read_to_string(c.out.join("report.md")).unwrap();
    assert!(report.contains("Φ = 50 %") && report.contains("experiments/intruder/report.md"));
    let velocities = fs::read(c.out.join("velocities.csv")).unwrap();

    // The whole campaign again: nothing recomputed, the same results to the byte.
    let again = run(&c, &o).unwrap();
    assert!(computed(&again).iter().all(|(_, n)| n.is_empty()), "{:?}", computed(&again));
    assert!(again.runs.iter().all(|(_, r)| r.located.is_empty()));
    assert_eq!(fs::read(c.out.join("velocities.csv")).unwrap(), velocities);

    // An experiment lost (an interrupted campaign): only it is computed again.
    fs::remove_dir_all(c.out.join("experiments").join("mid")).unwrap();
    let resumed = run(&c, &o).unwrap();
    let work = computed(&resumed);
    assert_eq!(
        work.iter().filter(|(_, n)| !n.is_empty()).map(|(name, _)| name.as_str()).collect::<Vec<_>>(),
        ["mid"]
    );
    assert_eq!(fs::read(c.out.join("velocities.csv")).unwrap(), velocities);
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn campaign_file_errors_name_the_experiment_and_key() {
    let dir = tmp("errors");
    let cases = [
        (CAMPAIGN.replace("demo = { phi = 0.5 }", "demo = { phi = 1.5 }"), "experiment.mid.demo.phi"),
        (CAMPAIGN.replace("demo = { phi = 0.5 }", "demo = { phj = 0.5 }"), "experiment.mid"),
        (CAMPAIGN.replace("name = \"mid\"", "name = \"intruder\""), "experiment.intruder.name"),
        (CAMPAIGN.replace("bootstrap = 40", "bootstrap = 2"), "cross.bootstrap"),
        (CAMPAIGN.replace("name = \"intruder\"", "name = \"in truder\""), "experiment[1].name"),
    ];
    for (text, key) in cases {
        let f = write_campaign(&dir, &text);
        let out =
            Command::new(env!("CARGO_BIN_EXE_rims")).arg("run").arg(&f).arg("--quiet").output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(err.contains("campaign.toml") && err.contains(key), "{key}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    }
    assert!(!dir.join("out").exists(), "nothing written for a bad campaign file");
    // A mistyped scan folder of the last experiment stops the campaign before the first one runs.
    let text = r#"
name = "t"
out = "out"
[base.geometry]
voxel = [0.3, 0.3, 0.3]
box = [12.0, 12.0, 12.0]
diameters = [2.0, 4.0]
[[experiment]]
name = "a"
demo = { cycles = 3 }
[[experiment]]
name = "b"
input = { folder = "no_such_scans" }
"#;
    let f = write_campaign(&dir, text);
    let out = Command::new(env!("CARGO_BIN_EXE_rims")).arg("run").arg(&f).arg("--quiet").output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("experiment b") && err.contains("no_such_scans"), "{err}");
    assert!(!dir.join("out").join("experiments").join("a").exists(), "experiment a must not have run");
    let _ = fs::remove_dir_all(&dir);
}

/// The demo campaign's kinematics at truth level, for the ignored tests below: the box, voxels,
/// fit and cross-experiment settings, and the experiment their cases vary.
fn campaign_kinematics() -> (
    rims::geometry::BoxMm,
    rims::geometry::VoxelSize,
    rims::theory::fit::FitParams,
    rims::campaign::CrossParams,
    rims::synth::demo::DemoParams,
) {
    use rims::synth::demo::DemoParams;
    let base = DemoParams {
        rms_step: 0.5,
        fraction: Some(0.45),
        sr: 0.06,
        flux: rims::theory::FluxKind::Cubic,
        kappa: 0.6,
        ..DemoParams::default()
    };
    (
        rims::geometry::BoxMm::new(20.0, 20.0, 24.0).unwrap(),
        rims::geometry::VoxelSize::isotropic(0.3).unwrap(),
        rims::theory::fit::FitParams { theta_max: 30.0, ..rims::theory::fit::FitParams::default() },
        rims::campaign::CrossParams::default(),
        base,
    )
}

/// The flux and t_s fit settings with which the imposed kinematics of demo experiment `d` predict
/// its t_s (as the campaign's table gives it).
fn imposed_kinematics(
    d: &rims::synth::demo::DemoParams,
    fit: &rims::theory::fit::FitParams,
    bx: rims::geometry::BoxMm,
    cross: &rims::campaign::CrossParams,
) -> (rims::theory::Flux, rims::theory::fit::TimesFitParams) {
    let series = d.series(fit, [2.0, 4.0]);
    let a = series.amplitude(bx);
    let dr = rims::synth::series::continuum_diffusivity(&series) / (a * a);
    let flux = rims::theory::Flux::cubic(0.6, fit.normalisation).unwrap();
    let mut tp =
        rims::theory::fit::TimesFitParams::new(rims::theory::FluxKind::Cubic, d.sr / dr, bx.lz() / a);
    tp.tol = cross.tolerance;
    (flux, tp)
}

/// The reported t_s errors against the spread of t_s over seeds, at truth level (the true
/// trajectories of the demo campaign's kinematics, no rendering): a bootstrap over tracks for a
/// mixture, the first-passage scatter for a single intruder. Ignored (about 3 min):
/// `cargo test --release --test campaign -- --ignored --nocapture`.
#[test]
#[ignore]
fn segregation_time_errors_match_the_spread_over_seeds() {
    use rims::campaign::cross::measure_time;
    use rims::synth::demo::DemoParams;
    use rims::synth::series::make_series;
    let seeds: u64 = std::env::var("SEEDS").ok().and_then(|s| s.parse().ok()).unwrap_or(12);
    let (bx, voxel, fit, cross, base) = campaign_kinematics();
    let cases = [
        ("Φ = 25 %", DemoParams { phi: 0.25, cycles: 48, ..base.clone() }),
        ("Φ = 50 %", DemoParams { phi: 0.5, cycles: 56, ..base.clone() }),
        ("Φ = 0⁺", DemoParams { n_small: Some(1), cycles: 28, ..base.clone() }),
    ];
    let mut failures = Vec::new();
    for (name, d) in cases {
        let mut ts = Vec::new();
        let mut sig = Vec::new();
        let (flux, tp) = imposed_kinematics(&d, &fit, bx, &cross);
        let mut predicted = None;
        for seed in 1..=seeds {
            let d = DemoParams { seed, ..d.clone() };
            let scene = d.scene(bx, [2.0, 4.0], voxel);
            let exp = make_series(&scene, &d.series(&fit, [2.0, 4.0]), &ProgressBar::hidden()).unwrap();
            let truth = exp.truth();
            let row = measure_time(&truth, &cross);
            if predicted.is_none() {
                let first: Vec<_> = truth.frames().next().map(|(_, r)| r.to_vec()).unwrap_or_default();
                let vol = |small: bool| -> f64 {
                    first
                        .iter()
                        .filter(|p| (p.species == rims::Species::Small) == small)
                        .map(|p| p.diameter.powi(3))
                        .sum()
                };
                let phi = vol(true) / (vol(true) + vol(false));
                predicted = rims::theory::fit::segregation_times(
                    &[phi],
                    &flux,
                    d.sr,
                    &tp.clone().validate().unwrap(),
                )
                .ok()
                .map(|v| v[0]);
            }
            if let (Some(t), Some(s)) = (row.t_s, row.sigma) {
                ts.push(t);
                sig.push(s);
            }
        }
        let n = ts.len() as f64;
        let mean = ts.iter().sum::<f64>() / n;
        let sd = (ts.iter().map(|t| (t - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let rms_sigma = (sig.iter().map(|s| s * s).sum::<f64>() / n).sqrt();
        let covered = ts.iter().zip(&sig).filter(|(t, s)| (*t - mean).abs() <= 2.0 * *s).count();
        println!(
            "{name}: {} of {seeds} seeds settled; t_s mean {mean:.2} cycles (the imposed kinematics predict {:.2}), \
             sd over seeds {sd:.2}, RMS reported σ {rms_sigma:.2} (ratio {:.2}); 2σ covers the seeds' mean in \
             {covered} of {}",
            ts.len(),
            predicted.unwrap_or(f64::NAN),
            rms_sigma / sd,
            ts.len()
        );
        let ratio = rms_sigma / sd;
        if !(0.6..=1.6).contains(&ratio) {
            failures.push(format!("{name}: reported σ / seed spread = {ratio:.2}"));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}

/// A single small sphere among large ones (the Φ = 0⁺ experiment) is found in every cycle. Its
/// species has one sphere, so the locator keeps the given small radius: fitted from the spheres, the
/// mean was dragged to 0.75 of the truth by the small-template ghosts in the large spheres' gaps,
/// and the intruder itself was then dropped as too far from its species' size (cycles 0, 3 and 6
/// of this scene, among others).
#[test]
fn a_lone_small_sphere_is_located_in_every_cycle() {
    use rims::geometry::{BoxMm, VoxelSize};
    use rims::locate::{LocateSettings, Locator};
    use rims::synth::demo::DemoParams;
    use rims::synth::series::make_series;
    use rims::theory::FluxKind;
    use rims::theory::fit::FitParams;
    let bx = BoxMm::new(24.0, 24.0, 24.0).unwrap();
    let voxel = VoxelSize::isotropic(0.3).unwrap();
    let fit = FitParams { theta_max: 30.0, ..FitParams::default() };
    let d = DemoParams {
        seed: 11,
        cycles: 7,
        rms_step: 0.5,
        fraction: Some(0.45),
        sr: 0.06,
        flux: FluxKind::Cubic,
        kappa: 0.6,
        n_small: Some(1),
        ..DemoParams::default()
    };
    let scene = d.scene(bx, [2.0, 4.0], voxel);
    let exp = make_series(&scene, &d.series(&fit, [2.0, 4.0]), &ProgressBar::hidden()).unwrap();
    let truth = exp.truth();
    for frame in [0usize, 3, 6] {
        let volume = exp.render_cycle(frame, &scene, &ProgressBar::hidden()).unwrap();
        let locator =
            Locator::new(volume.grid(), LocateSettings { diameters: [2.0, 4.0], ..Default::default() })
                .unwrap();
        let found = locator.locate(volume, &ProgressBar::hidden()).unwrap().particles;
        let small: Vec<_> = found.iter().filter(|p| p.species == rims::Species::Small).collect();
        let want = truth.frame(frame as u32).iter().find(|p| p.species == rims::Species::Small).unwrap();
        assert_eq!(small.len(), 1, "cycle {frame}: {} small spheres found", small.len());
        let err: f64 = (0..3).map(|c| (small[0].xyz()[c] - want.xyz()[c]).powi(2)).sum::<f64>().sqrt();
        assert!(err < 0.05, "cycle {frame}: intruder {err} mm from the truth");
    }
}

/// Where the demo campaign's t_s departs from the imposed kinematics' prediction, at truth level:
/// the same series' t_s from the spheres' centre heights z (what the campaign measures) and from
/// their continuum heights ζ (the generator's wall map undone; the prediction's own heights), for
/// `SEEDS` seeds (default 4) at Φ = 25 % and 50 % of the demo campaign. Prints; asserts nothing.
#[test]
#[ignore]
fn segregation_time_at_centre_and_continuum_heights() {
    use rims::campaign::cross::measure_time;
    use rims::synth::demo::DemoParams;
    use rims::synth::series::make_series;
    use rims::table::Positions;
    let seeds: u64 = std::env::var("SEEDS").ok().and_then(|s| s.parse().ok()).unwrap_or(4);
    let (bx, voxel, fit, cross, base) = campaign_kinematics();
    for (name, d) in [
        ("Φ = 25 %", DemoParams { phi: 0.25, cycles: 48, ..base.clone() }),
        ("Φ = 50 %", DemoParams { phi: 0.5, cycles: 56, ..base.clone() }),
    ] {
        let (flux, tp) = imposed_kinematics(&d, &fit, bx, &cross);
        let predicted =
            rims::theory::fit::segregation_times(&[d.phi], &flux, d.sr, &tp.clone().validate().unwrap())
                .unwrap()[0];
        for cells in [200, 400, 800] {
            let fine = rims::theory::fit::TimesFitParams { cells, ..tp.clone() };
            let t = rims::theory::fit::segregation_times(&[d.phi], &flux, d.sr, &fine.validate().unwrap())
                .unwrap()[0];
            println!("{name}: predicted {t:.2} cycles with {cells} cells ({predicted:.2} with {})", tp.cells);
        }
        for seed in 1..=seeds {
            let d = DemoParams { seed, ..d.clone() };
            let scene = d.scene(bx, [2.0, 4.0], voxel);
            let exp = make_series(&scene, &d.series(&fit, [2.0, 4.0]), &ProgressBar::hidden()).unwrap();
            let truth = exp.truth();
            let at_z = measure_time(&truth, &cross).t_s;
            let zeta = Positions::new(
                truth
                    .rows
                    .iter()
                    .map(|p| {
                        let s = &exp.cycles[p.frame as usize][p.particle.unwrap() as usize];
                        let mut q = p.clone();
                        q.z = exp.continuum_height(s);
                        q
                    })
                    .collect(),
            );
            let at_zeta = measure_time(&zeta, &cross).t_s;
            println!(
                "{name} seed {seed}: t_s at z {:.2}, at ζ {:.2}, predicted {predicted:.2} cycles",
                at_z.unwrap_or(f64::NAN),
                at_zeta.unwrap_or(f64::NAN)
            );
        }
    }
}
