//! The job array on a real one-node Slurm (scripts/slurm_local.sh, scripts/slurm_e2e.sh): ignored
//! by default, since it installs and starts daemons (root, Debian's slurm-wlm).
//! `cargo test --release --test slurm -- --ignored --nocapture`.

use std::process::Command;

#[test]
#[ignore = "installs and starts a one-node Slurm; run by scripts/slurm_e2e.sh's users on purpose"]
fn job_array_merge_cancel_and_resume_on_real_slurm() {
    let root = env!("CARGO_MANIFEST_DIR");
    let out =
        Command::new("bash").arg(format!("{root}/scripts/slurm_e2e.sh")).current_dir(root).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && text.contains("all checks passed"), "slurm_e2e.sh failed");
}
