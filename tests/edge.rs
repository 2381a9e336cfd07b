//! Behaviour at the edge: on scenes beyond the breaking points the stability sweeps found
//! (docs/sweep_*.png), `rims locate` must refuse or warn, never return confident nonsense; and
//! just inside the working range the same warning must stay silent. Small rendered scenes, CLI.

use std::path::PathBuf;
use std::process::Command;

fn rims(args: &[&str]) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_rims")).args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rims-edge-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Render a scene (16 mm box unless `box_mm` says otherwise) and locate it; returns the locate
/// run's success and stderr.
fn render_and_locate(
    name: &str,
    box_mm: &str,
    voxel: &str,
    diameters: &str,
    effects: &[&str],
) -> (bool, String) {
    let d = dir(name);
    let scene = d.to_str().unwrap();
    let mut args =
        vec!["render", scene, "--quiet", "--box", box_mm, "--voxel", voxel, "--diameters", diameters];
    args.extend(["--phi", "0.5", "--seed", "1"]);
    args.extend(effects);
    let (ok, err) = rims(&args);
    assert!(ok, "render failed: {err}");
    let stack = d.join("stack.tif");
    let out = d.join("positions.csv");
    rims(&["locate", stack.to_str().unwrap(), "--diameters", diameters, "--out", out.to_str().unwrap()])
}

#[test]
fn contrast_to_noise_one_is_refused_with_the_measured_levels() {
    let (ok, err) = render_and_locate("cnr1", "12,12,12", "0.25,0.25,0.25", "2,4", &["--cnr", "1"]);
    assert!(!ok, "CNR 1 was located without complaint: {err}");
    assert!(err.contains("no usable contrast") && err.contains("noise"), "{err}");
}

#[test]
fn size_ratio_1_1_warns_that_species_are_not_separable() {
    // At d_l/d_s = 1.1 a third of the large spheres come out small (size-ratio sweep).
    let (ok, err) = render_and_locate("ratio11", "16,16,16", "0.25,0.25,0.25", "2,2.2", &[]);
    assert!(ok, "{err}");
    assert!(err.contains("warning") && err.contains("species barely separable"), "no warning: {err}");
    // From 1.2 up the split is exact, and the warning must stay silent.
    let (ok, err) = render_and_locate("ratio12", "16,16,16", "0.25,0.25,0.25", "2,2.4", &[]);
    assert!(ok, "{err}");
    assert!(!err.contains("species barely separable"), "false alarm at ratio 1.2: {err}");
}

#[test]
fn one_size_packing_is_not_warned_about_species() {
    let (ok, err) = render_and_locate("mono", "12,12,12", "0.25,0.25,0.25", "3,3", &[]);
    assert!(ok, "{err}");
    assert!(!err.contains("species barely separable"), "{err}");
}

#[test]
fn diameter_below_three_voxels_is_refused() {
    // d_s = 2 mm at 0.8 mm voxels: 2.5 voxels across.
    let (ok, err) = render_and_locate("d25", "16,16,16", "0.8,0.8,0.8", "2,3", &[]);
    assert!(!ok, "2.5-voxel spheres were located without complaint: {err}");
    assert!(err.contains("2 mm") && err.contains("voxels"), "{err}");
}

#[test]
fn strong_anisotropy_is_refused_along_the_coarse_axis() {
    // dy = 4 dx = 1 mm: the small spheres span two slices.
    let (ok, err) = render_and_locate("aniso4", "12,12,12", "0.25,1,0.25", "2,4", &[]);
    assert!(!ok, "{err}");
    assert!(err.contains("spans only 2.0 voxels"), "{err}");
}

/// Pooled F1 of the last located scene against its truth, via `rims score --json`.
fn pooled_f1(name: &str) -> f64 {
    let d = dir(name);
    let o = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args([
            "score",
            d.join("truth.csv").to_str().unwrap(),
            d.join("positions.csv").to_str().unwrap(),
            "--json",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (mut t, mut f, mut m) = (0.0, 0.0, 0.0);
    for s in v["species"].as_array().unwrap() {
        t += s["truth"].as_f64().unwrap();
        f += s["found"].as_f64().unwrap();
        m += s["matched"].as_f64().unwrap();
    }
    2.0 * m / (t + f)
}

#[test]
fn light_lost_across_the_box_is_a_poor_fit_warning() {
    // Attenuation length 7 mm over a 16 mm box: the far side gets 10 % of the light, a third of the
    // spheres are missed, and the fit residual sits well above the noise.
    // Either refused outright (the candidates explain too little of the scan) or located with the
    // poor-fit warning: never silently wrong.
    let (ok, err) = render_and_locate("att7", "16,16,16", "0.25,0.25,0.25", "2,4", &["--attenuation", "7"]);
    if !ok {
        assert!(err.contains("unexplained") && err.lines().count() == 1, "{err}");
        return;
    }
    let f1 = pooled_f1("att7");
    assert!(f1 < 0.9, "scene no longer beyond the breaking point: F1 {f1}");
    assert!(err.contains("poor fit") && err.contains("noise level"), "F1 {f1} without a warning: {err}");
}

#[test]
fn noise_limited_fit_is_not_called_poor() {
    // CNR 4: the residual (≈ 0.28) is noise, the positions are right; no poor-fit alarm.
    let (ok, err) = render_and_locate("cnr4", "16,16,16", "0.25,0.25,0.25", "2,4", &["--cnr", "4"]);
    assert!(ok, "{err}");
    let f1 = pooled_f1("cnr4");
    assert!(f1 > 0.99, "F1 {f1}");
    assert!(!err.contains("poor fit"), "false alarm: {err}");
}

#[test]
fn a_closed_stderr_costs_messages_not_results() {
    use std::process::{Command, Stdio};
    let dir = std::env::temp_dir().join(format!("rims-closed-stderr-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("positions.csv");
    let stack = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/layered_default/stack.tif");
    // Two frames: the second frame's summary is written after the reader has gone.
    let mut child = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["locate", stack, stack, "--diameters", "2,4", "--out"])
        .arg(&out)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    drop(child.stderr.take());
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
    let table = rims::io::tables::read_positions(&out).unwrap();
    assert_eq!(table.n_frames(), 2);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_output_that_cannot_be_written_is_refused_before_the_work() {
    let dir = std::env::temp_dir().join(format!("rims-unwritable-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let blocker = dir.join("a_file");
    std::fs::write(&blocker, "x").unwrap();
    let stack = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/layered_default/stack.tif");
    for (out, says) in [(blocker.join("p.csv"), "is not a folder"), (dir.clone(), "is a folder")] {
        let res = Command::new(env!("CARGO_BIN_EXE_rims"))
            .args(["locate", stack, "--diameters", "2,4", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(!res.status.success());
        let err = String::from_utf8_lossy(&res.stderr);
        // Refused before locating: no frame summary was printed.
        assert!(
            err.starts_with("rims: error: ") && err.contains("cannot write") && err.contains(says),
            "{err}"
        );
        assert!(!err.contains("frame 0"), "{err}");
    }
    assert_eq!(std::fs::read(&blocker).unwrap(), b"x");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_negative_value_in_a_comma_list_is_named_not_taken_for_a_flag() {
    let dir = std::env::temp_dir().join(format!("rims-negative-{}", std::process::id()));
    let res = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["render"])
        .arg(&dir)
        .args(["--box", "10,10,10", "--voxel", "-0.25,0.25,0.25", "--diameters", "2,4"])
        .output()
        .unwrap();
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("--voxel") && err.contains("must be a finite number > 0, got -0.25"), "{err}");
    assert!(!dir.exists());
}

#[test]
fn a_box_that_misses_the_positions_is_warned_about() {
    let truth = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/layered_default/truth.csv");
    let out = std::env::temp_dir().join(format!("rims-box-{}.csv", std::process::id()));
    let run = |b: &str| {
        let res = Command::new(env!("CARGO_BIN_EXE_rims"))
            .args(["profile", truth, "--box", b, "--bin", "1", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(res.status.success());
        String::from_utf8_lossy(&res.stderr).into_owned()
    };
    let err = run("5,5,5");
    assert!(err.contains("rims: warning:") && err.contains("lie outside --box 5,5,5 mm"), "{err}");
    let err = run("16,16,20");
    assert!(!err.contains("warning"), "{err}");
    let _ = std::fs::remove_file(&out);
}

#[test]
fn an_os_error_is_printed_once() {
    // The library's errors carry their source in their own message; the one-line error must not
    // repeat it ("…: No such file or directory (os error 2): No such file or directory (os error 2)").
    let missing = dir("missing").join("none.csv");
    let (ok, err) =
        rims(&["profile", missing.to_str().unwrap(), "--box", "1,1,1", "--out", "/dev/null", "--quiet"]);
    assert!(!ok);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
    assert!(err.contains("none.csv"), "{err}");
}

#[cfg(unix)]
#[test]
fn an_output_through_a_link_keeps_the_link_and_a_fifo_is_refused_before_the_work() {
    let d = dir("links");
    let truth = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/layered_default/truth.csv");
    std::fs::create_dir_all(d.join("results")).unwrap();
    let link = d.join("profile.csv");
    let _ = std::fs::remove_file(&link);
    std::os::unix::fs::symlink("results/profile.csv", &link).unwrap();
    let (ok, err) =
        rims(&["profile", truth, "--box", "16,16,20", "--out", link.to_str().unwrap(), "--quiet"]);
    assert!(ok, "{err}");
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink(), "the link was replaced");
    assert!(std::fs::read_to_string(d.join("results/profile.csv")).unwrap().starts_with("frame,z,phi"));

    let fifo = d.join("fifo.csv");
    let _ = std::fs::remove_file(&fifo);
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let stack = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/layered_default/stack.tif");
    let (ok, err) = rims(&["locate", stack, "--diameters", "2,4", "--out", fifo.to_str().unwrap()]);
    assert!(!ok);
    assert!(
        err.starts_with("rims: error: ") && err.contains("fifo.csv") && err.contains("not a regular file"),
        "{err}"
    );
    assert!(!err.contains("frame 0"), "refused only after the work: {err}");
    assert!(!std::fs::symlink_metadata(&fifo).unwrap().is_file(), "the FIFO was replaced");
    std::fs::remove_dir_all(&d).unwrap();
}

#[cfg(unix)]
#[test]
fn an_interrupt_leaves_no_temporaries_and_says_so() {
    let d = dir("interrupt");
    let scene = d.join("scene");
    // Big enough to still be rendering half a second in.
    let child = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["render"])
        .arg(&scene)
        .args([
            "--box",
            "40,40,40",
            "--voxel",
            "0.2,0.2,0.2",
            "--diameters",
            "3,6",
            "--phi",
            "0.5",
            "--quiet",
        ])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(700));
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    if out.status.success() {
        eprintln!("the render finished before the interrupt; nothing to check");
        return;
    }
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("rims: interrupted"), "{err}");
    let leftovers: Vec<_> = walk(&d).into_iter().filter(|p| p.to_string_lossy().contains(".tmp-")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    std::fs::remove_dir_all(&d).unwrap();
}

fn walk(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        }
        out.push(p);
    }
    out
}

#[test]
fn the_memory_budget_and_the_channel_are_flags() {
    let stack = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata/layered_default/stack.tif");
    let (ok, err) = rims(&["inspect", stack, "--memory-gb", "0.0001"]);
    assert!(!ok);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("stack.tif") && err.contains("memory budget of 0.10 MiB") && err.contains("--memory-gb"),
        "{err}"
    );
    let (ok, err) = rims(&["inspect", stack, "--memory-gb", "-1"]);
    assert!(!ok && err.contains("--memory-gb: must be > 0"), "{err}");
    let (ok, err) = rims(&["inspect", stack, "--channel", "2"]);
    assert!(!ok && err.contains("--channel 2 asked for, but the stack has 1 channel(s)"), "{err}");
    let (ok, err) = rims(&["inspect", stack, "--channel", "1", "--quiet"]);
    assert!(ok, "{err}");
    // 640,000 voxels: 2.4 MiB of grey levels fit 4 MiB, locate's 10 B/voxel (6.1 MiB; the estimate
    // from the file size, headers included, says 6.26) do not.
    let budget = format!("{}", 4.0 / 1024.0);
    let (ok, err) = rims(&["inspect", stack, "--memory-gb", &budget, "--quiet"]);
    assert!(ok, "{err}");
    let out = dir("budget").join("p.csv");
    let (ok, err) = rims(&[
        "locate",
        stack,
        "--diameters",
        "2,4",
        "--memory-gb",
        &budget,
        "--out",
        out.to_str().unwrap(),
    ]);
    // Over the budget, locate splits the scan into parts; this one's slices with their overlaps
    // do not fit either.
    assert!(
        !ok && err.lines().count() == 1
            && err.contains("a part needs at least")
            && err.contains("memory budget of 4.00 MiB")
            && err.contains("raise --memory-gb"),
        "{err}"
    );
    assert!(!out.exists());
}
