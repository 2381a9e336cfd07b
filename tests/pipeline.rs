//! `rims run`: configuration errors, resume, stage keys, shards, output-folder safety, bad cycles.
//!
//! The experiment is hand-made: a few dark tanh-edged spheres of two sizes on a bright background
//! (64 × 48 × 64 voxels of 0.25 mm), the small ones sinking 0.2 mm per cycle, written with
//! `write_tiff`, so each cycle locates in a fraction of a second.

use rand::{RngExt, SeedableRng};
use rims::geometry::{Grid, VoxelSize};
use rims::io::stack::{BitDepth, write_tiff};
use rims::volume::Volume;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const CYCLES: u64 = 4;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rims-pipeline-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    d
}

/// Sphere centres (mm) and diameters of cycle `c`.
fn spheres(c: u64) -> Vec<([f64; 3], f64)> {
    let mut s = Vec::new();
    for x in [4.0, 12.0] {
        for y in [3.5, 8.5] {
            s.push(([x, y, 3.0], 4.0));
        }
    }
    for (n, x) in [3.0, 6.5, 10.0, 13.5].into_iter().enumerate() {
        for y in [3.0, 6.5, 9.5] {
            for z in [9.0, 12.5] {
                let wobble = 0.05 * ((n as f64) - 1.5);
                s.push(([x + wobble, y, z - 0.2 * c as f64], 2.5));
            }
        }
    }
    s
}

fn write_cycle(path: &Path, c: u64) {
    let voxel = VoxelSize::new(0.25, 0.25, 0.25).unwrap();
    let grid = Grid::new(voxel, 64, 48, 64);
    let mut v = Volume::zeros(grid);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(c);
    let sp = spheres(c);
    for ((j, k, i), val) in v.data.indexed_iter_mut() {
        let p = grid.to_mm([j as f64, k as f64, i as f64]);
        let mut dark: f64 = 0.0;
        for (q, d) in &sp {
            let r = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
            dark = dark.max(0.5 * (1.0 - ((r - 0.5 * d) / 0.25).tanh()));
        }
        *val = (200.0 - 150.0 * dark + 6.0 * (rng.random::<f64>() - 0.5)) as f32;
    }
    write_tiff(path, &v, BitDepth::Eight).unwrap();
}

/// An experiment folder of CYCLES stacks and a pipeline file next to it; returns the file.
fn experiment(dir: &Path, name: &str, extra: &str) -> PathBuf {
    let scans = dir.join("scans");
    fs::create_dir_all(&scans).unwrap();
    for c in 0..CYCLES {
        let p = scans.join(format!("cycle_{c:03}.tif"));
        if !p.exists() {
            write_cycle(&p, c);
        }
    }
    pipeline_file(dir, name, extra)
}

fn pipeline_file(dir: &Path, name: &str, extra: &str) -> PathBuf {
    let text = format!(
        r#"name = "{name}"
out = "out"
{extra}
[input]
folder = "scans"

[geometry]
box = [16.0, 12.0, 16.0]
diameters = [2.5, 4.0]

[stats]
bootstrap = 20
"#
    );
    let file = dir.join(format!("{name}.toml"));
    fs::write(&file, text).unwrap();
    file
}

fn rims(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rims")).args(args).output().unwrap()
}

fn run_ok(args: &[&str]) -> Output {
    let out = rims(args);
    assert!(out.status.success(), "rims {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn run_json(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&fs::read(out.join("run.json")).unwrap()).unwrap()
}

fn located(out: &Path) -> Vec<u64> {
    run_json(out)["located"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect()
}

fn stage_state(out: &Path, stage: &str) -> String {
    let v = run_json(out);
    let st = v["stages"].as_array().unwrap().iter().find(|s| s[0] == stage).unwrap()[1].clone();
    match st {
        serde_json::Value::String(s) => s,
        other => other.to_string(),
    }
}

/// Every result file of an output folder (not run.json or caches), with its bytes.
fn results(out: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    let mut stack = vec![out.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(out).unwrap().to_string_lossy().into_owned();
            // The lock file notes which process last held the folder.
            if rel.starts_with("cache") || rel.starts_with("run") || rel == ".lock" {
                continue;
            }
            if p.is_dir() {
                stack.push(p);
            } else {
                files.push((rel, fs::read(&p).unwrap()));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn config_errors_name_the_key() {
    let dir = tmp("config");
    let file = pipeline_file(&dir, "bad", "");
    let text = fs::read_to_string(&file).unwrap() + "[locate]\nmax_chi2 = 0.0\n";
    fs::write(&file, text).unwrap();
    let out = rims(&["run", s(&file)]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml: locate.max_chi2: must be > 0"), "{err}");

    let text = fs::read_to_string(&file).unwrap().replace("max_chi2 = 0.0", "max_chi = 0.4");
    fs::write(&file, text).unwrap();
    let err = String::from_utf8_lossy(&rims(&["run", s(&file)]).stderr).into_owned();
    assert!(err.contains("line 14, column 1: [locate]: unknown field `max_chi`"), "{err}");

    let text = fs::read_to_string(&file)
        .unwrap()
        .replace("max_chi = 0.4", "")
        .replace("bootstrap = 20", "tolerance = 1.5");
    fs::write(&file, text).unwrap();
    let err = String::from_utf8_lossy(&rims(&["run", s(&file)]).stderr).into_owned();
    assert!(err.contains("stats.tolerance: must be in (0, 1)"), "{err}");
    // The fit's profile kernel is the pipeline's own profiles' ([profiles]); another is refused.
    let text = fs::read_to_string(&file).unwrap().replace("tolerance = 1.5", "")
        + "\n[fit]\nprofile_kernel = \"gaussian\"\nprofile_width = 1.0\n";
    fs::write(&file, text).unwrap();
    let err = String::from_utf8_lossy(&rims(&["run", s(&file)]).stderr).into_owned();
    assert!(err.contains("fit.profile_kernel: the pipeline's profiles are made with [profiles]"), "{err}");
    // Nothing was made before the check failed.
    assert!(!dir.join("out").exists());
}

#[test]
fn resume_recomputes_only_the_missing_cycle_and_gives_identical_outputs() {
    let dir = tmp("resume");
    let file = experiment(&dir, "resume", "");
    let out = dir.join("out");
    run_ok(&["run", s(&file), "--quiet"]);
    assert_eq!(located(&out), (0..CYCLES).collect::<Vec<_>>());
    let first = results(&out);
    let positions =
        String::from_utf8(first.iter().find(|f| f.0 == "positions.csv").unwrap().1.clone()).unwrap();
    // 4 large + 24 small spheres in every cycle.
    for c in 0..CYCLES {
        let n = positions.lines().filter(|l| l.starts_with(&format!("{c},"))).count();
        assert_eq!(n, 28, "cycle {c}: {n} spheres");
    }
    // The report: per-cycle counts, the fit (or why not), and links to figures that exist.
    let report = String::from_utf8(first.iter().find(|f| f.0 == "report.md").unwrap().1.clone()).unwrap();
    assert!(report.contains("| 2 | 2 | cycle_002.tif | 24 | 4 |"), "{report}");
    assert!(report.contains("## Fitted model"));
    for fig in [
        "figures/phi_map.png",
        "figures/com.png",
        "figures/mean_dz_phi.png",
        "figures/rmsd.png",
        "figures/link_steps.png",
    ] {
        assert!(report.contains(&format!("]({fig})")), "{fig} not in the report");
        assert!(fs::read(out.join(fig)).unwrap().starts_with(b"\x89PNG"));
    }
    let tracks = fs::read_to_string(out.join("tracks.csv")).unwrap();
    assert!(tracks.starts_with("frame,particle,"));
    // Every sphere moves 0.2 mm per cycle at most: one track each, over all cycles.
    let ids: std::collections::BTreeSet<&str> =
        tracks.lines().skip(1).map(|l| l.split(',').nth(1).unwrap()).collect();
    assert_eq!(ids.len(), 28);
    // A killed run: one cycle's cache record gone (and a stale temp file left behind).
    fs::remove_file(out.join("cache/locate/cycle_000002.json")).unwrap();
    fs::write(out.join("cache/locate/.cycle_000002.json.tmp-1"), b"half").unwrap();
    run_ok(&["run", s(&file), "--quiet"]);
    assert_eq!(located(&out), vec![2]);
    assert_eq!(results(&out), first);
    assert!(!out.join("cache/locate/.cycle_000002.json.tmp-1").exists());
    // Nothing missing: nothing located.
    run_ok(&["run", s(&file), "--quiet"]);
    assert!(located(&out).is_empty());
    assert_eq!(stage_state(&out, "profiles"), "cached");
    assert_eq!(results(&out), first);
}

#[test]
fn changing_a_later_stage_parameter_does_not_relocate() {
    let dir = tmp("keys");
    let file = experiment(&dir, "keys", "");
    let out = dir.join("out");
    run_ok(&["run", s(&file), "--quiet"]);
    let text = fs::read_to_string(&file).unwrap();
    let text = text + "\n[link]\nmemory = 1\n";
    fs::write(&file, &text).unwrap();
    run_ok(&["run", s(&file), "--quiet"]);
    assert!(located(&out).is_empty());
    assert_eq!(stage_state(&out, "positions"), "cached");
    assert_eq!(stage_state(&out, "link"), "computed");
    assert_eq!(stage_state(&out, "profiles"), "cached");
    assert_eq!(stage_state(&out, "stats"), "computed");
    fs::write(&file, text.clone() + "\n[profiles]\nbin = 1.0\n").unwrap();
    run_ok(&["run", s(&file), "--quiet"]);
    assert!(located(&out).is_empty());
    assert_eq!(stage_state(&out, "link"), "cached");
    assert_eq!(stage_state(&out, "profiles"), "computed");
    assert_eq!(stage_state(&out, "stats"), "computed");
    assert_eq!(stage_state(&out, "fit"), "computed");
    let profiles = fs::read_to_string(out.join("profiles.csv")).unwrap();
    assert_eq!(profiles.lines().count(), 1 + CYCLES as usize * 16);
    // A locate parameter re-locates every cycle.
    fs::write(&file, text + "\n[locate]\niterations = 5\n").unwrap();
    run_ok(&["run", s(&file), "--quiet"]);
    assert_eq!(located(&out), (0..CYCLES).collect::<Vec<_>>());
}

#[test]
fn shards_merged_equal_a_single_run() {
    let dir = tmp("shards");
    let file = experiment(&dir, "shards", "");
    let single = dir.join("single");
    run_ok(&["run", s(&file), "--out", s(&single), "--quiet"]);
    let shard_dirs: Vec<PathBuf> = (0..3).map(|i| dir.join(format!("shard{i}"))).collect();
    let children: Vec<_> = shard_dirs
        .iter()
        .enumerate()
        .map(|(i, d)| {
            Command::new(env!("CARGO_BIN_EXE_rims"))
                .args(["run", s(&file), "--out", s(d), "--shard", &format!("{i}/3"), "--quiet"])
                .spawn()
                .unwrap()
        })
        .collect();
    for mut c in children {
        assert!(c.wait().unwrap().success());
    }
    // Shard i located exactly the cycles c with c mod 3 = i, and nothing else.
    for (i, d) in shard_dirs.iter().enumerate() {
        let v: serde_json::Value =
            serde_json::from_slice(&fs::read(d.join(format!("run-shard-{i}-of-3.json"))).unwrap()).unwrap();
        let got: Vec<u64> = v["located"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
        assert_eq!(got, (0..CYCLES).filter(|c| c % 3 == i as u64).collect::<Vec<_>>());
        assert!(!d.join("positions.csv").exists());
    }
    let merged = dir.join("merged");
    let mut args = vec!["run", s(&file), "--out", s(&merged), "--quiet", "--merge"];
    args.extend(shard_dirs.iter().map(|d| s(d)));
    run_ok(&args);
    assert!(located(&merged).is_empty(), "the merge located {:?}", located(&merged));
    assert_eq!(results(&merged), results(&single));
}

#[test]
fn a_merge_without_a_shard_names_the_missing_cycles_and_writes_no_result() {
    // Shards 0 and 2 of 3 wrote into one folder; shard 1 failed (never ran). The merge job must not
    // locate shard 1's cycles itself nor publish results without them.
    let dir = tmp("merge_missing");
    let file = experiment(&dir, "mm", "");
    let out = dir.join("out");
    for i in [0, 2] {
        run_ok(&["run", s(&file), "--out", s(&out), "--shard", &format!("{i}/3"), "--quiet"]);
    }
    let res = rims(&["run", s(&file), "--out", s(&out), "--merge", "--quiet"]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    let want: Vec<String> = (0..CYCLES).filter(|c| c % 3 == 1).map(|c| c.to_string()).collect();
    assert!(err.contains(&format!("were located by no shard ({})", want.join(", "))), "{err}");
    assert!(!out.join("positions.csv").exists() && !out.join("report.md").exists());
    // Once the shard has run, the same merge completes and locates nothing.
    run_ok(&["run", s(&file), "--out", s(&out), "--shard", "1/3", "--quiet"]);
    run_ok(&["run", s(&file), "--out", s(&out), "--merge", "--quiet"]);
    assert!(out.join("report.md").exists());
}

#[test]
fn foreign_or_unknown_output_folders_are_refused_unless_forced() {
    let dir = tmp("foreign");
    let a = experiment(&dir, "alpha", "");
    let b = pipeline_file(&dir, "beta", "");
    let out = dir.join("out");
    run_ok(&["run", s(&a), "--quiet"]);
    let res = rims(&["run", s(&b), "--quiet"]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("output folder of another pipeline") && err.contains("\"alpha\""), "{err}");
    run_ok(&["run", s(&b), "--quiet", "--force"]);
    let m = fs::read_to_string(out.join("manifest.json")).unwrap();
    assert!(m.contains("\"beta\""));

    let other = dir.join("notes");
    fs::create_dir_all(&other).unwrap();
    fs::write(other.join("thesis.tex"), "precious").unwrap();
    let err = String::from_utf8_lossy(&rims(&["run", s(&a), "--out", s(&other)]).stderr).into_owned();
    assert!(err.contains("holds no rims manifest.json"), "{err}");
    assert_eq!(fs::read_dir(&other).unwrap().count(), 1);

    // An output folder that cannot be made: the error names it; nothing left behind.
    let blocker = dir.join("file");
    fs::write(&blocker, "x").unwrap();
    let target = blocker.join("out");
    let err = String::from_utf8_lossy(&rims(&["run", s(&a), "--out", s(&target)]).stderr).into_owned();
    assert!(err.starts_with("rims: error: ") && err.contains(s(&target)), "{err}");
    assert_eq!(fs::read(&blocker).unwrap(), b"x");
}

#[test]
fn a_corrupt_cycle_is_skipped_or_fatal_as_the_pipeline_says() {
    let dir = tmp("corrupt");
    let file = experiment(&dir, "corrupt", "");
    fs::write(dir.join("scans/cycle_001.tif"), b"II*\0 this is not a stack").unwrap();
    let res = run_ok(&["run", s(&file), "--quiet"]);
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("cycle_001.tif") && err.contains("skipped"), "{err}");
    // A deliberate skip is not an error line, but the run says its results are partial.
    assert!(
        !err.contains("rims: error:") && err.contains("results are partial: 1 of 4 cycles skipped"),
        "{err}"
    );
    let out = dir.join("out");
    assert_eq!(located(&out), vec![0, 2, 3]);
    let report = fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("cycle 1 (") && report.contains("cycle_001.tif): skipped"), "{report}");
    let cycles = fs::read_to_string(out.join("cycles.csv")).unwrap();
    assert!(cycles.contains("1,1,cycle_001.tif,bad"), "{cycles}");
    let positions = fs::read_to_string(out.join("positions.csv")).unwrap();
    assert!(!positions.lines().any(|l| l.starts_with("1,")));

    let fail = pipeline_file(&dir, "corrupt", "on_bad_cycle = \"fail\"");
    let res = rims(&["run", s(&fail), "--quiet"]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("cycle_001.tif") && err.contains("on_bad_cycle = \"fail\""), "{err}");
    // The library's error keeps the stack's error as its source.
    let p = rims::pipeline::config::Pipeline::load(&fail).unwrap();
    let opts = rims::pipeline::RunOptions {
        out: p.out.clone(),
        force: true,
        shard: None,
        merge: Vec::new(),
        merge_only: false,
    };
    let e = rims::pipeline::run(&p, &opts, &|_, _| indicatif::ProgressBar::hidden()).unwrap_err();
    let source = std::error::Error::source(&e).expect("a source");
    assert!(source.is::<rims::pipeline::CycleError>() && e.to_string().ends_with(&source.to_string()), "{e}");
    assert!(std::error::Error::source(source).is_some_and(|s| s.is::<rims::io::stack::StackError>()));
}

#[test]
fn shipped_pipeline_files_are_valid() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let demo = rims::pipeline::config::Pipeline::load(&root.join("pipelines/demo.toml")).unwrap();
    assert!(matches!(demo.source, rims::pipeline::config::Source::Demo(_)));
    let shearbox = rims::pipeline::config::Pipeline::load(&root.join("pipelines/shearbox.toml")).unwrap();
    assert_eq!(shearbox.box_mm.xyz(), [51.0, 37.0, 90.0]);
    assert_eq!(shearbox.locate.diameters, [4.0, 8.0]);
}

#[test]
fn a_killed_run_started_again_gives_the_results_of_an_uninterrupted_one() {
    let dir = tmp("killed");
    let file = experiment(&dir, "killed", "");
    let clean = dir.join("clean");
    run_ok(&["run", s(&file), "--out", s(&clean), "--quiet"]);
    let out = dir.join("out");
    // Kill it somewhere in the middle (where exactly does not matter: any point must resume).
    let mut child = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["run", s(&file), "--out", s(&out), "--quiet"])
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(300));
    let _ = child.kill();
    let _ = child.wait();
    run_ok(&["run", s(&file), "--out", s(&out), "--quiet"]);
    assert_eq!(results(&out), results(&clean));
}

#[test]
fn a_demo_pipeline_renders_and_locates_its_own_experiment() {
    let dir = tmp("demo");
    let file = dir.join("demo.toml");
    fs::write(
        &file,
        r#"name = "tiny demo"
out = "out"
[demo]
cycles = 3
seed = 2
phi = 0.5
[geometry]
voxel = [0.4, 0.4, 0.4]
box = [12.0, 12.0, 16.0]
diameters = [2.4, 4.0]
[stats]
bootstrap = 10
"#,
    )
    .unwrap();
    let out = dir.join("out");
    run_ok(&["run", s(&file), "--quiet"]);
    assert_eq!(stage_state(&out, "render"), "computed");
    assert_eq!(located(&out), vec![0, 1, 2]);
    // Every rendered sphere is found once: the counts per cycle and species match the truth.
    let count = |path: &Path, col: usize| {
        let text = fs::read_to_string(path).unwrap();
        let mut n = std::collections::BTreeMap::new();
        for l in text.lines().skip(1) {
            let f: Vec<&str> = l.split(',').collect();
            *n.entry((f[0].to_string(), f[col].to_string())).or_insert(0) += 1;
        }
        n
    };
    let truth = count(&out.join("demo/truth.csv"), 6);
    assert_eq!(truth.len(), 6, "{truth:?}");
    assert_eq!(count(&out.join("positions.csv"), 5), truth);
    run_ok(&["run", s(&file), "--quiet"]);
    assert_eq!(stage_state(&out, "render"), "cached");
    assert!(located(&out).is_empty());
}

#[test]
fn a_second_run_on_a_busy_output_folder_refuses_at_once() {
    let dir = tmp("busy");
    let a = experiment(&dir, "alpha", "");
    let out = dir.join("out");
    run_ok(&["run", s(&a), "--quiet"]);
    let before = results(&out);
    // Another run holds the folder (here: this test, through the same lock file).
    let lock = fs::OpenOptions::new().read(true).write(true).open(out.join(".lock")).unwrap();
    lock.try_lock().unwrap();
    fs::write(out.join(".lock"), "rims run, process 4242").unwrap();
    let res = rims(&["run", s(&a), "--quiet"]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("in use by another rims run") && err.contains("process 4242"), "{err}");
    // Also when forced, and a shard too: nothing of the first run is touched.
    assert!(!rims(&["run", s(&a), "--quiet", "--force"]).status.success());
    assert!(!rims(&["run", s(&a), "--quiet", "--shard", "1/2"]).status.success());
    assert_eq!(results(&out), before);
    drop(lock);
    run_ok(&["run", s(&a), "--quiet"]);
}

#[test]
fn a_mistyped_input_folder_writes_nothing() {
    let dir = tmp("typo");
    experiment(&dir, "alpha", "");
    let text = fs::read_to_string(dir.join("alpha.toml"))
        .unwrap()
        .replace("folder = \"scans\"", "folder = \"scnas\"");
    let typo = dir.join("typo.toml");
    fs::write(&typo, text).unwrap();
    let res = rims(&["run", s(&typo), "--quiet"]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("scnas"), "{err}");
    assert!(!dir.join("out").join("manifest.json").exists());
    // The corrected pipeline runs there without --force.
    run_ok(&["run", s(&dir.join("alpha.toml")), "--quiet"]);
}

#[test]
fn a_warning_is_shown_once_with_the_cycles_it_concerns() {
    let dir = tmp("grouped");
    // Every cycle below the threshold: one warning line naming all of them, not one per cycle; no
    // cycle-level line for the routine counts (ghosts, duplicates), which go to cycles.csv.
    let file = experiment(&dir, "strict", "[checks]\nmin_particles = 1000\nmin_cnr = 1000.0\n");
    let out = run_ok(&["run", s(&file), "--out", s(&dir.join("strict"))]);
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> =
        err.lines().filter(|l| l.contains("warning") && l.contains("spheres located")).collect();
    let cycles: Vec<String> = (0..CYCLES).map(|c| c.to_string()).collect();
    let want = format!("{CYCLES} cycles ({}): only", cycles.join(", "));
    assert_eq!(lines.len(), 1, "{err}");
    assert!(lines[0].contains(&want) && lines[0].contains("checks.min_particles = 1000"), "{err}");
    assert!(!err.contains("ghosts") && !err.contains("duplicate"), "{err}");
    // A second kind (low contrast) is its own single line.
    let low: Vec<&str> =
        err.lines().filter(|l| l.contains("warning") && l.contains("low contrast")).collect();
    assert_eq!(low.len(), 1, "{err}");
    assert!(
        low[0].contains(&format!("{CYCLES} cycles (")) && low[0].contains("checks.min_cnr = 1000"),
        "{err}"
    );
    let csv = fs::read_to_string(dir.join("strict/cycles.csv")).unwrap();
    assert!(csv.starts_with(
        "cycle,frame,file,status,n_small,n_large,cnr,rms_residual,low_confidence,ghosts,duplicates,warnings,\
         stripe_spread,stripes_divided\n"
    ));
    // Each located cycle says what it measured of the stripes along the beam.
    let row = csv.lines().nth(1).unwrap();
    let cells: Vec<&str> = row.split(',').collect();
    assert_eq!(cells.len(), 14, "{row}");
    assert!(
        cells[3] != "ok" || (cells[12].parse::<f64>().is_ok() && ["true", "false"].contains(&cells[13])),
        "{row}"
    );
    let report = fs::read_to_string(dir.join("strict/report.md")).unwrap();
    assert_eq!(report.matches("checks.min_particles = 1000").count(), 1, "{report}");
}

#[test]
fn a_moved_project_is_the_same_experiment_and_another_experiment_of_the_same_name_is_not() {
    let dir = tmp("moved");
    let a = experiment(&dir, "alpha", "");
    let out = dir.join("out");
    run_ok(&["run", s(&a), "--quiet"]);
    let before = results(&out);
    // Move the project (scans and pipeline file); the output folder stays where it was.
    let moved = tmp("moved-elsewhere");
    fs::rename(dir.join("scans"), moved.join("scans")).unwrap();
    fs::rename(&a, moved.join("alpha.toml")).unwrap();
    run_ok(&["run", s(&moved.join("alpha.toml")), "--out", s(&out), "--quiet"]);
    assert!(located(&out).is_empty(), "the moved scans were located again: {:?}", located(&out));
    // Every result but those that name where the input is (the report, the pipeline's copy, the
    // manifest's description) is byte-identical.
    let names_the_place = |f: &str| matches!(f, "report.md" | "pipeline.toml" | "manifest.json");
    let keep = |r: Vec<(String, Vec<u8>)>| -> Vec<(String, Vec<u8>)> {
        r.into_iter().filter(|(f, _)| !names_the_place(f)).collect()
    };
    let (after, before) = (keep(results(&out)), keep(before));
    let differ: Vec<&String> = after.iter().zip(&before).filter(|(a, b)| a != b).map(|(a, _)| &a.0).collect();
    assert!(after.len() == before.len() && differ.is_empty(), "results changed: {differ:?}");
    // A different experiment under the same name (other scans) is refused.
    let other = tmp("moved-other");
    fs::create_dir_all(other.join("scans")).unwrap();
    for c in 1..CYCLES {
        let name = format!("scans/cycle_{c:03}.tif");
        fs::copy(moved.join(&name), other.join(&name)).unwrap();
    }
    write_cycle(&other.join("scans/cycle_000.tif"), 7);
    let b = pipeline_file(&other, "alpha", "");
    let res = rims(&["run", s(&b), "--out", s(&out), "--quiet"]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("output folder of another pipeline"), "{err}");
    // A narrower cycle range of the same experiment is still the same experiment.
    let text =
        fs::read_to_string(moved.join("alpha.toml")).unwrap().replace("[input]\n", "[input]\nfirst = 1\n");
    fs::write(moved.join("alpha.toml"), text).unwrap();
    run_ok(&["run", s(&moved.join("alpha.toml")), "--out", s(&out), "--quiet"]);
}

#[test]
fn a_run_budgets_for_locating_each_cycle_not_just_reading_it() {
    let dir = tmp("budget");
    let a = experiment(&dir, "alpha", "on_bad_cycle = \"fail\"");
    // 64 × 48 × 64 voxels: 0.75 MiB of grey levels fit 1.2 MiB, locate's 10 B/voxel (1.9 MiB) do not.
    let budget = format!("{}", 1.2 / 1024.0);
    let res = rims(&["run", s(&a), "--quiet", "--memory-gb", &budget]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("to read and locate") && err.contains("--memory-gb"), "{err}");
    // The pipeline file's budget splits the cycles; here a part and its overlaps do not fit either.
    let b = experiment(&dir, "alpha", &format!("on_bad_cycle = \"fail\"\nmemory_gb = {budget}"));
    let res = rims(&["run", s(&b), "--quiet"]);
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success() && err.contains("a part needs at least"), "{err}");
    assert!(err.lines().count() == 1 && !dir.join("out/positions.csv").exists(), "{err}");
}

/// Per cycle, the located spheres of an output folder's positions.csv: (x, y, z, diameter) in mm.
fn positions_by_cycle(out: &Path) -> Vec<Vec<[f64; 4]>> {
    let text = fs::read_to_string(out.join("positions.csv")).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
    let (f, x, y, z, d) = (col("frame"), col("x"), col("y"), col("z"), col("diameter"));
    let mut cycles = vec![Vec::new(); CYCLES as usize];
    for l in lines {
        let v: Vec<&str> = l.split(',').collect();
        let num = |i: usize| v[i].parse::<f64>().unwrap();
        cycles[v[f].parse::<usize>().unwrap()].push([num(x), num(y), num(z), num(d)]);
    }
    cycles
}

#[test]
fn a_run_locates_cycles_in_parts_as_it_locates_them_whole() {
    let dir = tmp("parts-whole");
    let whole = experiment(&dir, "whole", "");
    run_ok(&["run", s(&whole), "--quiet"]);
    let parts_dir = tmp("parts-split");
    // 48 slices in parts of 16, each read with 16 more on both sides (one large diameter).
    let split = experiment(&parts_dir, "split", "[locate]\npart_slices = 16\npart_overlap = 1.0\n");
    let res = run_ok(&["run", s(&split)]);
    let said = String::from_utf8_lossy(&res.stderr);
    assert!(said.contains("each cycle located in 3 parts of 16 slices, read with 16 more"), "{said}");
    let info = &run_json(&parts_dir.join("out"))["parts"];
    assert_eq!((info["parts"].as_u64(), info["slices"].as_u64()), (Some(3), Some(16)), "{info}");
    let (a, b) = (positions_by_cycle(&dir.join("out")), positions_by_cycle(&parts_dir.join("out")));
    let mut largest = 0.0f64;
    for (c, (a, b)) in a.iter().zip(&b).enumerate() {
        assert_eq!((a.len(), b.len()), (28, 28), "cycle {c}");
        // The same spheres: the model is measured on slices that hold the whole scan here, and each
        // part is fitted with it held.
        for p in a {
            let d = b
                .iter()
                .map(|q| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!(d < 0.01, "cycle {c}: the sphere at {p:?} is {d} mm from its copy located in parts");
            largest = largest.max(d);
        }
    }
    eprintln!("largest difference, in parts against whole: {largest:.3e} mm");
    // Shards split as the single run does (the split is the whole experiment's), so their merge
    // gives its bytes.
    let shards: Vec<PathBuf> = (0..2).map(|i| parts_dir.join(format!("shard{i}"))).collect();
    for (i, d) in shards.iter().enumerate() {
        run_ok(&["run", s(&split), "--out", s(d), "--shard", &format!("{i}/2"), "--quiet"]);
    }
    let merged = parts_dir.join("merged");
    let mut args = vec!["run", s(&split), "--out", s(&merged), "--quiet", "--merge"];
    args.extend(shards.iter().map(|d| s(d)));
    run_ok(&args);
    assert!(located(&merged).is_empty(), "the merge located {:?}", located(&merged));
    assert_eq!(results(&merged), results(&parts_dir.join("out")));
    assert_eq!(run_json(&merged)["parts"]["parts"].as_u64(), Some(3));
    // Resumed: nothing located again; another split is another key.
    run_ok(&["run", s(&split), "--quiet"]);
    assert!(located(&parts_dir.join("out")).is_empty());
    experiment(&parts_dir, "split", "[locate]\npart_slices = 24\npart_overlap = 1.0\n");
    run_ok(&["run", s(&split), "--quiet"]);
    assert_eq!(located(&parts_dir.join("out")), (0..CYCLES).collect::<Vec<_>>());
}
