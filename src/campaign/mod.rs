//! Campaigns: several experiments in one run (`rims run campaign.toml`), then the results that
//! compare them (the paper's t_s(Φ), σ(τ) across mixtures, w_s(Φ) and w_l(Φ)).
//!
//! Each experiment is an ordinary pipeline run into `OUT/experiments/NAME/`, with its own caches: an
//! interrupted campaign resumes with every finished experiment and cycle kept. A shard run
//! (`--shard I/N`) runs the experiments whose index is I modulo N, whole; `--merge` then runs only
//! the cross-experiment stage, refusing (and naming them) while any experiment is unfinished.
//!
//! ```text
//! OUT/experiments/NAME/        each experiment's pipeline output (report.md, tracks.csv, …)
//! OUT/segregation_times.csv    t_s per experiment with its error and the imposed prediction
//! OUT/velocities.csv           w_s, w_l per experiment (σ(τ) fits), beside the true trajectories'
//! OUT/rmsd.csv                 σ(τ) of every experiment and species
//! OUT/campaign.json            everything above plus the fits of t_s(Φ)
//! OUT/figures/*.png, OUT/report.md
//! ```

pub mod config;
pub mod cross;
mod report;

pub use config::{Campaign, CrossParams, Experiment};

use crate::io::atomic::{write_atomic, write_atomic_bytes};
use crate::io::csvfmt::write_table;
use crate::pipeline::shard::Shard;
use crate::pipeline::{PipelineError, RunOptions, RunSummary};
use crate::stats::RmsdRow;
use cross::{ExperimentData, LinearFit, TimeRow, TimesFit, VelocityRow};
use indicatif::ProgressBar;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    #[error("experiment {name}: {source}")]
    Experiment { name: String, source: PipelineError },
    #[error("experiment {name}: {source}")]
    Read { name: String, source: cross::ReadError },
    #[error(
        "{} experiment(s) not finished: {}; run their shards (or the campaign without --merge) first",
        names.len(),
        names.join(", ")
    )]
    Unfinished { names: Vec<String> },
    #[error("{}: cannot write", path.display())]
    Write { path: PathBuf, source: std::io::Error },
}

/// How to run a campaign.
#[derive(Debug, Clone)]
pub struct CampaignOptions {
    pub out: PathBuf,
    pub force: bool,
    /// Run only the experiments whose index is I modulo N (no cross-experiment stage).
    pub shard: Option<Shard>,
    /// Run only the cross-experiment stage on experiments already finished.
    pub merge_only: bool,
}

/// σ(τ) of one species of one experiment at one lag: a row of `OUT/rmsd.csv`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct CampaignRmsdRow {
    pub experiment: String,
    #[serde(serialize_with = "crate::io::csvfmt::display")]
    pub phi: f64,
    pub species: crate::table::Species,
    pub tau: u32,
    pub n: usize,
    /// mm, with the 95 % bootstrap interval.
    #[serde(serialize_with = "crate::io::csvfmt::display")]
    pub sigma: f64,
    #[serde(serialize_with = "crate::io::csvfmt::display")]
    pub sigma_lo: f64,
    #[serde(serialize_with = "crate::io::csvfmt::display")]
    pub sigma_hi: f64,
}

impl CampaignRmsdRow {
    fn new(experiment: &str, phi: f64, r: &RmsdRow) -> Self {
        Self {
            experiment: experiment.into(),
            phi,
            species: r.species,
            tau: r.tau,
            n: r.n,
            sigma: r.sigma,
            sigma_lo: r.sigma_lo,
            sigma_hi: r.sigma_hi,
        }
    }
}

/// What the cross-experiment stage found: `OUT/campaign.json`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct CrossReport {
    pub times: Vec<TimeRow>,
    pub linear: Option<LinearFit>,
    pub times_fit: TimesFit,
    /// t_s(Φ) of the imposed kinematics, when every experiment is synthetic with the same ones.
    pub imposed_curve: Option<Vec<(f64, f64)>>,
    pub velocities: Vec<VelocityRow>,
    /// Figures written (file name, caption) and not drawn (file name, why).
    pub figures: Vec<(String, String)>,
    pub skipped_figures: Vec<(String, String)>,
    pub notes: Vec<String>,
}

/// The outcome of a campaign run.
#[derive(Debug, Clone)]
pub struct CampaignSummary {
    pub out: PathBuf,
    /// Each experiment run here (for a merge: checked and brought up to date), with its summary.
    pub runs: Vec<(String, RunSummary)>,
    /// The cross-experiment results (None for a shard run).
    pub cross: Option<CrossReport>,
    pub total_seconds: f64,
}

/// The output folder of experiment `name`.
pub fn experiment_dir(out: &Path, name: &str) -> PathBuf {
    out.join("experiments").join(name)
}

/// Run campaign `c`. `bar(stage, len)` makes each stage's progress bar, `say` reports each
/// experiment as it starts.
pub fn run(
    c: &Campaign,
    opts: &CampaignOptions,
    bar: &dyn Fn(&str, u64) -> ProgressBar,
    say: &dyn Fn(String),
) -> Result<CampaignSummary, CampaignError> {
    let t0 = Instant::now();
    let mut runs = Vec::new();
    if opts.merge_only {
        // An experiment no shard started is named with every other one missing, before any work.
        let unfinished: Vec<String> = c
            .experiments
            .iter()
            .filter(|e| !experiment_dir(&opts.out, &e.name).join("run.json").is_file())
            .map(|e| e.name.clone())
            .collect();
        if !unfinished.is_empty() {
            return Err(CampaignError::Unfinished { names: unfinished });
        }
    }
    // Every experiment's scans are found before the first experiment runs: a mistyped folder of the
    // last one is reported now, not after the others have run for an hour.
    for (i, e) in c.experiments.iter().enumerate() {
        if opts.shard.is_some_and(|s| !s.owns(i as u64)) {
            continue;
        }
        if let crate::pipeline::config::Source::Folder { folder, .. } = &e.pipeline.source {
            match crate::io::experiment::scan_cycles(folder) {
                Ok(scan) if !scan.cycles.is_empty() => {}
                Ok(_) => {
                    let source = PipelineError::NoCycles { dir: folder.clone(), range: false };
                    return Err(CampaignError::Experiment { name: e.name.clone(), source });
                }
                Err(err) => {
                    let source = PipelineError::from(err);
                    return Err(CampaignError::Experiment { name: e.name.clone(), source });
                }
            }
        }
    }
    let n = c.experiments.len();
    for (i, e) in c.experiments.iter().enumerate() {
        if opts.shard.is_some_and(|s| !s.owns(i as u64)) {
            continue;
        }
        if !opts.merge_only {
            say(format!("experiment {}/{n}: {}", i + 1, e.name));
        }
        // A merge runs each experiment as a pipeline merge: nothing is located (a cycle no shard
        // located is an error naming it), and every later stage whose inputs or settings changed
        // since the shard ran is computed again — the results read next are the campaign file's.
        let ro = RunOptions {
            out: experiment_dir(&opts.out, &e.name),
            force: opts.force,
            shard: None,
            merge: Vec::new(),
            merge_only: opts.merge_only,
        };
        let s = crate::pipeline::run(&e.pipeline, &ro, bar)
            .map_err(|source| CampaignError::Experiment { name: e.name.clone(), source })?;
        runs.push((e.name.clone(), s));
    }
    let cross = if opts.shard.is_some() { None } else { Some(cross_stage(c, &opts.out)?) };
    Ok(CampaignSummary { out: opts.out.clone(), runs, cross, total_seconds: t0.elapsed().as_secs_f64() })
}

fn write_csv<R: Serialize + Default>(path: &Path, rows: &[R]) -> Result<(), CampaignError> {
    let columns = R::default();
    write_atomic(path, |w| write_table(w, &columns, rows.iter()))
        .map_err(|source| CampaignError::Write { path: path.to_path_buf(), source })
}

/// Read every experiment back and compare them; writes the tables, figures, JSON and report.
pub fn cross_stage(c: &Campaign, out: &Path) -> Result<CrossReport, CampaignError> {
    let mut data: Vec<ExperimentData> = Vec::new();
    for e in &c.experiments {
        let d = cross::read_experiment(e, &experiment_dir(out, &e.name))
            .map_err(|source| CampaignError::Read { name: e.name.clone(), source })?;
        data.push(d);
    }
    let p = &c.cross;
    let times: Vec<TimeRow> = data.iter().map(|d| cross::time_row(d, p)).collect();
    let velocities: Vec<VelocityRow> =
        data.iter().zip(&c.experiments).flat_map(|(d, e)| cross::velocity_rows(d, e)).collect();
    let mut notes = Vec::new();
    for t in &times {
        if t.t_s.is_none() {
            notes.push(format!(
                "{}: the centres of mass have not settled within the last {} cycles: no t_s (run more cycles)",
                t.experiment, p.final_window
            ));
        }
    }
    let report = CrossReport {
        linear: cross::linear_fit(&times),
        times_fit: cross::times_fit(&data, &times, p),
        imposed_curve: cross::imposed_curve(&data, p),
        times,
        velocities,
        notes,
        ..CrossReport::default()
    };
    let rmsd: Vec<CampaignRmsdRow> =
        data.iter().flat_map(|d| d.rmsd.iter().map(|r| CampaignRmsdRow::new(&d.name, d.phi, r))).collect();
    write_csv(&out.join("segregation_times.csv"), &report.times)?;
    write_csv(&out.join("velocities.csv"), &report.velocities)?;
    write_csv(&out.join("rmsd.csv"), &rmsd)?;
    let mut report = report;
    let figs = out.join("figures");
    std::fs::create_dir_all(&figs).map_err(|source| CampaignError::Write { path: figs.clone(), source })?;
    let (written, skipped) = crate::figures::campaign::write_figures(&figs, &data, &report);
    report.figures = written;
    report.skipped_figures = skipped;
    let json = out.join("campaign.json");
    write_atomic_bytes(&json, &serde_json::to_vec_pretty(&report).unwrap_or_default())
        .map_err(|source| CampaignError::Write { path: json.clone(), source })?;
    let md = out.join("report.md");
    write_atomic_bytes(&md, report::markdown(c, &data, &report).as_bytes())
        .map_err(|source| CampaignError::Write { path: md.clone(), source })?;
    Ok(report)
}
