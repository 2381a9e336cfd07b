//! The pipeline: one call runs an experiment described by a `pipelines/*.toml` file through every
//! stage into one output folder, resumably.
//!
//! Stages, each a function below: render (demo only) → locate (per cycle, cached, parallel with
//! bounded memory) → positions (all cycles) → link → profiles → statistics → fit → figures → report.
//! A stage whose module is not in this build is reported as not run, never imitated.
//!
//! Output folder layout (fixed):
//! ```text
//! OUT/manifest.json          pipeline identity (name + input); another pipeline's folder is refused
//! OUT/pipeline.toml          the pipeline file of the last run
//! OUT/report.md              what was run, per-cycle counts, warnings, fit, figures
//! OUT/cycles.csv             per-cycle summary (counts, contrast, residual, status)
//! OUT/positions.csv          every located sphere (frame = cycle − first cycle)
//! OUT/tracks.csv             linked positions (link stage)
//! OUT/profiles.csv           φ(z, t) profiles
//! OUT/stats/*.csv            statistics (one CSV each)
//! OUT/fit.json               fitted segregation model (fit stage)
//! OUT/figures/*.png          statistics figures, phi_fitted (figures stage)
//! OUT/run.json               what the last run computed and reused, with timings (not a result)
//! OUT/run-shard-I-of-N.json  the same for a shard run
//! OUT/demo/scans/…           rendered stacks (demo only)
//! OUT/cache/locate/…         per-cycle positions and records (see `cache`)
//! OUT/cache/stages/…         keys of the whole-experiment stages
//! ```
//! Keys chain: the positions key hashes the cycle keys, each later stage's key hashes its inputs'
//! keys and its own settings, so changing a parameter recomputes exactly the stages downstream of it.

pub mod cache;
pub mod config;
pub mod report;
pub mod shard;

mod orient;
mod output;
mod scheduler;
pub mod stages;

pub use orient::{Crop, orient_and_crop};
pub use output::{Manifest, manifest};
use output::{claim_output, sweep_temporaries};
pub use scheduler::cycles_in_flight;
use scheduler::{Job, cycle_key, locate_stage, split_of};

use crate::fields::{FieldError, profiles as compute_profiles};
use crate::io::atomic::write_atomic_bytes;
use crate::io::experiment::{CyclePath, scan_cycles};
use crate::io::stack::{StackError, read_volume_with};
use crate::io::tables::{TableError, read_profiles, read_tracks, write_positions, write_profiles};
use crate::locate::{LocateError, Locator};
use crate::stats::{StatsError, compute as compute_stats, write_report as write_stats};
use crate::table::{Particle, Positions};
use crate::volume::Volume;
use cache::{CacheError, CycleRecord, json, key_of};
use config::{Axis, ConfigError, OnBadCycle, Pipeline, Source};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use shard::{Shard, locate_cache};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::Instant;

/// The linker's revision, in the link stage's key: a cache linked before it changed is linked again
/// (its expected wrong links were not calibrated, calibrated for the learned radius instead of the one
/// the pipeline gives, or calibrated with independent steps in a packing).
const LINKER: &str = "linker with expected wrong links calibrated in a relaxed packing (2026-12-20c)";

/// The crate version, part of every key (a new version may locate differently).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// Bytes of working memory per voxel while one cycle is located (the f32 volume, its preprocessed
/// copy, the χ² maps and the refinement's images). Measured as the peak resident size of
/// `rims locate` on rendered 3/6 mm scenes at 0.3 mm voxels: 61.4 MB at 0.58 M voxels, 164.7 MB at
/// 1.94 M voxels, i.e. 76 B/voxel on top of ~18 MB fixed; rounded up.
pub const BYTES_PER_VOXEL: f64 = 90.0;

/// Errors of a pipeline run; each names the file, folder or key at fault.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(
        "{}: output folder of another pipeline ({found}), not of {expected}; use another --out or --force",
        dir.display()
    )]
    Foreign { dir: PathBuf, found: String, expected: String },
    #[error(
        "{}: folder is not empty and holds no rims manifest.json; use an empty or new folder, or --force",
        dir.display()
    )]
    NotOutputFolder { dir: PathBuf },
    #[error("{}: cannot write", path.display())]
    Write { path: PathBuf, source: std::io::Error },
    #[error(
        "{}: output folder is in use by another rims run ({holder}); wait for it to finish or use another --out",
        dir.display()
    )]
    Busy { dir: PathBuf, holder: String },
    #[error("{}: cannot read", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("experiment folder")]
    Experiment(#[from] StackError),
    #[error("render")]
    Render(#[source] StackError),
    #[error("{}: no cycle in the experiment{}", dir.display(), if *range { " within input.first..input.last" } else { "" })]
    NoCycles { dir: PathBuf, range: bool },
    #[error("{}: bad cycle {cycle} (on_bad_cycle = \"fail\"): {source}", path.display())]
    BadCycle { path: PathBuf, cycle: u64, source: CycleError },
    #[error("no cycle could be located: {count} bad cycles, the first {}: {reason}", path.display())]
    AllBad { count: usize, path: PathBuf, reason: String },
    #[error(
        "{}: {count} cycle(s) were located by no shard ({cycles}): resubmit the shard(s) that failed (cycle c \
         belongs to shard c mod N), then merge again, or run without --merge to locate them here",
        out.display()
    )]
    NotMerged { out: PathBuf, count: usize, cycles: String },
    #[error("{}: locate settings do not suit the stacks", path.display())]
    Locate { path: PathBuf, source: LocateError },
    /// A scan located in parts: a budget that cannot hold one part, or settings that do not suit it.
    #[error(transparent)]
    Parts(crate::locate::parts::PartsError),
    #[error("{stage}: {detail}")]
    Stage { stage: &'static str, detail: String },
    #[error(transparent)]
    Cache(#[from] CacheError),
    #[error(transparent)]
    Table(#[from] TableError),
    #[error("profiles")]
    Fields(#[from] FieldError),
    #[error("stats")]
    Stats(#[from] StatsError),
    #[error("link")]
    Link(#[from] crate::link::LinkError),
    #[error("demo rendering")]
    Synth(#[from] crate::synth::SynthError),
    #[error("demo series")]
    Series(#[from] crate::synth::tracks::SeriesError),
    #[error(transparent)]
    Figure(#[from] crate::figures::FigureError),
}

/// Why one cycle cannot be used; its text is the cycle's `reason` in the run's records. Not
/// `transparent`: the stack's error stays in the chain, where the Python bindings look for an I/O
/// cause.
#[derive(Debug, thiserror::Error)]
pub enum CycleError {
    #[error("no stack for cycle {0} (a gap in the numbering)")]
    Gap(u64),
    #[error("{0}")]
    Read(#[from] StackError),
    /// The crop (`geometry.origin`, `geometry.box`) does not fit the stack.
    #[error("{0}")]
    Crop(String),
    #[error("{0}")]
    Locate(#[from] LocateError),
    /// A cycle located in parts: its slices could not be read or located.
    #[error("{0}")]
    Parts(crate::locate::parts::PartsError),
}

pub(crate) fn write_err(path: &Path) -> impl FnOnce(std::io::Error) -> PipelineError + '_ {
    move |source| PipelineError::Write { path: path.to_path_buf(), source }
}

/// How to run: output folder, and what to do.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub out: PathBuf,
    /// Take over an output folder of another pipeline (or a non-empty folder without manifest).
    pub force: bool,
    /// Locate only this share of the cycles.
    pub shard: Option<Shard>,
    /// Output folders of shard runs whose locate caches are merged in first.
    pub merge: Vec<PathBuf>,
    /// Merging shards (`--merge`): locate nothing; a cycle no shard located is an error naming it,
    /// not a cycle this run would locate (a merge job after a failed shard would otherwise quietly
    /// redo the shard's work, or publish without it).
    pub merge_only: bool,
}

/// The stages of a run, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Render,
    Locate,
    Positions,
    Link,
    Profiles,
    Stats,
    Fit,
    Figures,
    Report,
}

impl Stage {
    /// Every stage after locate, in order.
    pub const AFTER_LOCATE: [Stage; 7] = [
        Stage::Positions,
        Stage::Link,
        Stage::Profiles,
        Stage::Stats,
        Stage::Fit,
        Stage::Figures,
        Stage::Report,
    ];

    /// Its name in reports, `run.json` and the stage cache's file names.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Render => "render",
            Stage::Locate => "locate",
            Stage::Positions => "positions",
            Stage::Link => "link",
            Stage::Profiles => "profiles",
            Stage::Stats => "stats",
            Stage::Fit => "fit",
            Stage::Figures => "figures",
            Stage::Report => "report",
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.name())
    }
}

/// What a stage did in this run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageRun {
    Computed,
    /// Its inputs and settings are unchanged: the outputs on disk were kept.
    Cached,
    /// Not run, and why (e.g. the stage is not in this build, or a shard run locates only).
    NotRun(String),
}

/// A cycle that could not be used, with its file and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BadCycle {
    pub cycle: u64,
    pub path: PathBuf,
    pub reason: String,
}

/// The outcome of a run, for the command line to summarise.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub out: PathBuf,
    pub shard: Option<String>,
    /// Cycles of the experiment (this shard's share for a shard run).
    pub cycles: usize,
    /// Cycles located in this run and reused from the cache.
    pub located: Vec<u64>,
    pub reused: Vec<u64>,
    pub merged: Vec<u64>,
    pub bad: Vec<BadCycle>,
    /// Cycles located at the same time, and the memory estimate per cycle (bytes).
    pub in_flight: usize,
    pub bytes_per_cycle: f64,
    /// Voxels of one cycle, for the locate rate (0 when nothing was located).
    pub voxels_per_cycle: usize,
    /// How each cycle was split when located in parts (`bytes_per_cycle` is then a part's).
    pub parts: Option<crate::locate::parts::PartsInfo>,
    pub particles: usize,
    pub stages: Vec<(Stage, StageRun)>,
    pub warnings: Vec<String>,
    pub seconds: Vec<(Stage, f64)>,
    /// Wall time of the whole run.
    pub total_seconds: f64,
}

/// The experiment's cycles in order, with the gaps in the numbering as bad cycles.
fn list_input(p: &Pipeline, folder: &Path) -> Result<(Vec<CyclePath>, Vec<BadCycle>), PipelineError> {
    let (first, last) = match &p.source {
        Source::Folder { first, last, .. } => (*first, *last),
        Source::Demo(_) => (None, None),
    };
    let scan = scan_cycles(folder)?;
    let keep = |c: u64| first.is_none_or(|f| c >= f) && last.is_none_or(|l| c <= l);
    let cycles: Vec<CyclePath> = scan.cycles.into_iter().filter(|c| keep(c.cycle)).collect();
    if cycles.is_empty() {
        return Err(PipelineError::NoCycles {
            dir: folder.to_path_buf(),
            range: first.is_some() || last.is_some(),
        });
    }
    let gaps = scan
        .missing
        .into_iter()
        .filter(|&c| keep(c))
        .map(|cycle| BadCycle {
            cycle,
            path: folder.to_path_buf(),
            reason: CycleError::Gap(cycle).to_string(),
        })
        .collect();
    Ok((cycles, gaps))
}

/// A whole-experiment stage: skip if done under `key`, else forget the old state, compute, mark.
pub(crate) fn stage<T: Serialize + for<'de> Deserialize<'de>>(
    dir: &Path,
    stage: Stage,
    key: &str,
    compute: impl FnOnce() -> Result<(Vec<PathBuf>, T), PipelineError>,
) -> Result<(StageRun, T), PipelineError> {
    let name = stage.name();
    if cache::stage_done(dir, name, key)
        && let Some(summary) = read_summary(dir, name)
    {
        return Ok((StageRun::Cached, summary));
    }
    cache::clear_stage(dir, name);
    let (outputs, summary) = compute()?;
    let path = dir.join(format!("{name}.summary.json"));
    write_atomic_bytes(&path, &serde_json::to_vec_pretty(&summary).unwrap_or_default())
        .map_err(write_err(&path))?;
    cache::mark_stage(dir, name, key, outputs)?;
    Ok((StageRun::Computed, summary))
}

fn read_summary<T: for<'de> Deserialize<'de>>(dir: &Path, name: &str) -> Option<T> {
    serde_json::from_slice(&std::fs::read(dir.join(format!("{name}.summary.json"))).ok()?).ok()
}

/// What the statistics stage found, kept for the report: the library's one record.
pub use crate::stats::StatsSummary;

/// Run the pipeline `p`. `bar(stage, len)` makes each stage's progress bar.
pub fn run(
    p: &Pipeline,
    opts: &RunOptions,
    bar: &dyn Fn(&str, u64) -> ProgressBar,
) -> Result<RunSummary, PipelineError> {
    let t0 = Instant::now();
    let out = opts.out.as_path();
    // A mistyped input folder is reported before anything is written: the output folder is not
    // claimed for a run that cannot start. (A demo's folder exists only once it is rendered.)
    let listed = match &p.source {
        Source::Folder { folder, .. } => Some(list_input(p, folder)?),
        Source::Demo(_) => None,
    };
    // The experiment is identified by all its cycles, whatever range this run takes of them.
    let all_cycles = match &p.source {
        Source::Folder { folder, .. } => Some(scan_cycles(folder)?.cycles),
        Source::Demo(_) => None,
    };
    let m = manifest(p, all_cycles.as_deref())?;
    let _lock = claim_output(out, &m, all_cycles.as_deref(), opts.force, opts.shard.is_some())?;
    if opts.shard.is_none() {
        sweep_temporaries(out);
    }
    let stages_dir = out.join("cache").join("stages");
    let loc_dir = locate_cache(out);
    std::fs::create_dir_all(&loc_dir).map_err(write_err(&loc_dir))?;
    let mut seconds = Vec::new();

    // Render (demo only).
    let mut stage_runs = Vec::new();
    let mut generator = Vec::new();
    let (cycles, gaps) = match listed {
        Some(listed) => listed,
        None => {
            let t = Instant::now();
            let b = bar("render", 0);
            let (run, folder, said) = stages::render_demo(p, out, &stages_dir, &b)?;
            generator = said;
            b.finish_and_clear();
            stage_runs.push((Stage::Render, run));
            seconds.push((Stage::Render, t.elapsed().as_secs_f64()));
            list_input(p, &folder)?
        }
    };
    let first_cycle = cycles[0].cycle.min(gaps.first().map_or(u64::MAX, |g| g.cycle));
    // Scans too big for the budget (or `locate.part_slices`) are located in parts; how they are
    // split is in every key, so a cycle located whole is not taken for one located in parts. It is
    // decided on the whole experiment's cycles, before a shard takes its share, so that every shard
    // and the merge split alike.
    let split = split_of(p, &cycles)?;
    let mut jobs = Vec::new();
    for c in cycles.into_iter().filter(|c| opts.shard.is_none_or(|s| s.owns(c.cycle))) {
        jobs.push(Job { key: cycle_key(p, &c)?, cycle: c });
    }
    if let Some(sp) = &split {
        for j in &mut jobs {
            j.key = key_of(&[&j.key, "in parts", &sp.plan.core.to_string(), &sp.plan.overlap.to_string()]);
        }
    }
    let mut gaps: Vec<BadCycle> =
        gaps.into_iter().filter(|g| opts.shard.is_none_or(|s| s.owns(g.cycle))).collect();
    if p.raw.on_bad_cycle == OnBadCycle::Fail
        && let Some(g) = gaps.first()
    {
        return Err(PipelineError::BadCycle {
            path: g.path.clone(),
            cycle: g.cycle,
            source: CycleError::Gap(g.cycle),
        });
    }

    // Merge shard caches.
    let mut merged = Vec::new();
    let wanted: Vec<(u64, String)> = jobs.iter().map(|j| (j.cycle.cycle, j.key.clone())).collect();
    for dir in &opts.merge {
        let theirs: Option<Manifest> =
            std::fs::read(dir.join("manifest.json")).ok().and_then(|b| serde_json::from_slice(&b).ok());
        match theirs {
            Some(t) if output::same_experiment(&t, &m, all_cycles.as_deref()) => {}
            t => {
                return Err(PipelineError::Foreign {
                    dir: dir.clone(),
                    found: t.map_or("no manifest".into(), |t| format!("{:?} on {}", t.name, t.input)),
                    expected: format!("{:?} on {}", m.name, m.input),
                });
            }
        }
        let copied = shard::merge_cycles(&locate_cache(dir), &loc_dir, &wanted)
            .map_err(|source| PipelineError::Write { path: loc_dir.clone(), source })?;
        merged.extend(copied);
    }
    merged.sort_unstable();

    // A merge locates nothing: a cycle a shard found bad (and did not cache) is reported as the
    // shard found it; any other cycle without a cache entry is an error naming it (`locate_stage`).
    let mut shard_bad = Vec::new();
    if opts.merge_only {
        let found_bad = shard::bad_cycles(out, &opts.merge);
        let (keep, bad_now): (Vec<Job>, Vec<Job>) = jobs.into_iter().partition(|j| {
            !found_bad.contains_key(&j.cycle.cycle)
                || cache::load_record(&loc_dir, j.cycle.cycle, &j.key).is_some()
        });
        jobs = keep;
        shard_bad = bad_now.iter().filter_map(|j| found_bad.get(&j.cycle.cycle).cloned()).collect();
    }

    // Locate.
    let t = Instant::now();
    let b = bar("locate", jobs.len() as u64);
    let located = locate_stage(p, &jobs, &loc_dir, opts.merge_only.then_some(out), split.as_ref(), &b)?;
    b.finish_and_clear();
    seconds.push((Stage::Locate, t.elapsed().as_secs_f64()));
    stage_runs.push((
        Stage::Locate,
        if located.located.is_empty() { StageRun::Cached } else { StageRun::Computed },
    ));
    let mut bad = located.bad.clone();
    bad.append(&mut shard_bad);
    bad.append(&mut gaps);
    bad.sort_by_key(|b| b.cycle);
    let mut summary = RunSummary {
        out: out.to_path_buf(),
        shard: opts.shard.map(|s| s.to_string()),
        cycles: jobs.len() + bad.iter().filter(|b| !jobs.iter().any(|j| j.cycle.cycle == b.cycle)).count(),
        located: located.located.clone(),
        reused: located.reused.clone(),
        merged,
        bad: bad.clone(),
        in_flight: located.in_flight,
        bytes_per_cycle: located.bytes_per_cycle,
        voxels_per_cycle: located.voxels_per_cycle,
        parts: located.parts,
        particles: 0,
        stages: stage_runs,
        warnings: Vec::new(),
        seconds,
        total_seconds: 0.0,
    };
    if let Some(s) = opts.shard {
        let why = format!("shard {s} locates only; merge with `rims run --merge`");
        for name in Stage::AFTER_LOCATE {
            summary.stages.push((name, StageRun::NotRun(why.clone())));
        }
        summary.total_seconds = t0.elapsed().as_secs_f64();
        let path = out.join(format!("run-shard-{}-of-{}.json", s.index, s.count));
        write_atomic_bytes(&path, &serde_json::to_vec_pretty(&summary).unwrap_or_default())
            .map_err(write_err(&path))?;
        return Ok(summary);
    }
    if located.records.is_empty() {
        let b = &bad[0];
        return Err(PipelineError::AllBad {
            count: bad.len(),
            path: b.path.clone(),
            reason: b.reason.clone(),
        });
    }

    // Positions of every good cycle, read back from the cache (a fresh run and a resumed one
    // therefore see the same bytes).
    let frame_of = |cycle: u64| (cycle - first_cycle).min(u32::MAX as u64) as u32;
    let mut rows: Vec<Particle> = Vec::new();
    for r in &located.records {
        let table = cache::load_particles(&loc_dir, r.cycle)?;
        rows.extend(table.rows.into_iter().map(|q| Particle { frame: frame_of(r.cycle), ..q }));
    }
    let positions = Positions::new(rows);
    summary.particles = positions.len();
    let cycle_keys: Vec<String> = located.records.iter().map(|r| format!("{}:{}", r.cycle, r.key)).collect();
    let pos_key = key_of(&["positions", &first_cycle.to_string(), &cycle_keys.join(",")]);
    let pos_path = out.join("positions.csv");
    let (run, ()) = stage(&stages_dir, Stage::Positions, &pos_key, || {
        write_positions(&pos_path, &positions)?;
        Ok((vec![pos_path.clone()], ()))
    })?;
    summary.stages.push((Stage::Positions, run));

    // Link. Later stages read the tracks back from disk, so a resumed run sees the same bytes.
    let link_key = key_of(&["link", LINKER, &pos_key, &json(&p.link)]);
    let tracks_path = out.join("tracks.csv");
    let t = Instant::now();
    let (run, link) =
        stage(&stages_dir, Stage::Link, &link_key, || stages::link(p, &positions, &tracks_path, bar))?;
    summary.stages.push((Stage::Link, run));
    summary.seconds.push((Stage::Link, t.elapsed().as_secs_f64()));
    let tracks = read_tracks(&tracks_path)?;
    let (tracks, tracks_key) = (&tracks, link_key.clone());

    // Profiles.
    let prof_key = key_of(&["profiles", &pos_key, &json(&p.profiles)]);
    let prof_path = out.join("profiles.csv");
    let t = Instant::now();
    let (run, ()) = stage(&stages_dir, Stage::Profiles, &prof_key, || {
        let b = bar("profiles", positions.n_frames() as u64);
        let table = compute_profiles(&positions, &p.profiles, &b)?;
        b.finish_and_clear();
        write_profiles(&prof_path, &table)?;
        Ok((vec![prof_path.clone()], ()))
    })?;
    summary.stages.push((Stage::Profiles, run));
    summary.seconds.push((Stage::Profiles, t.elapsed().as_secs_f64()));

    // Statistics.
    let stats_key = key_of(&["stats", &tracks_key, &json(&p.stats)]);
    let stats_dir = out.join("stats");
    let t = Instant::now();
    let (run, stats) = stage(&stages_dir, Stage::Stats, &stats_key, || {
        let b = bar("stats", tracks.n_frames() as u64);
        let r = compute_stats(tracks, &p.stats, &b)?;
        b.finish_and_clear();
        let files = write_stats(&stats_dir, &r)?;
        let summary = r.summary(&files);
        Ok((files, summary))
    })?;
    summary.stages.push((Stage::Stats, run));
    summary.seconds.push((Stage::Stats, t.elapsed().as_secs_f64()));

    // Fit.
    let fit_key = key_of(&["fit", &prof_key, &stats_key, &json(&p.fit)]);
    let t = Instant::now();
    let (run, fit) = stage(&stages_dir, Stage::Fit, &fit_key, || {
        let table = read_profiles(&prof_path)?;
        // The displacement statistics give S_r a second way (absent when stats wrote no table).
        let mean_dz_path = stats_dir.join("mean_dz_phi.csv");
        let mean_dz =
            if mean_dz_path.exists() { Some(crate::io::tables::read_mean_dz(&mean_dz_path)?) } else { None };
        stages::fit(p, &table, mean_dz.as_deref(), &out.join("fit.json"), bar)
    })?;
    summary.stages.push((Stage::Fit, run));
    summary.seconds.push((Stage::Fit, t.elapsed().as_secs_f64()));

    // Figures.
    let fig_key = key_of(&["figures", &prof_key, &stats_key, &fit_key, &json(&p.raw.figures)]);
    let t = Instant::now();
    let figures = if p.raw.figures.enabled {
        let (run, figs) = stage(&stages_dir, Stage::Figures, &fig_key, || {
            let table = read_profiles(&prof_path)?;
            stages::figures(p, &table, tracks, &fit, link.learned.as_ref(), out)
        })?;
        summary.stages.push((Stage::Figures, run));
        figs
    } else {
        summary.stages.push((Stage::Figures, StageRun::NotRun("figures.enabled = false".into())));
        stages::Figures::default()
    };
    summary.seconds.push((Stage::Figures, t.elapsed().as_secs_f64()));

    // Report (always rewritten; it depends only on cached, deterministic data).
    let rep = report::ReportInput {
        pipeline: p,
        manifest: &m,
        records: &located.records,
        bad: &bad,
        first_cycle,
        stages: &summary.stages,
        stats: &stats,
        link: &link,
        fit: &fit,
        figures: &figures,
        generator: &generator,
    };
    summary.warnings = report::warnings(&rep);
    if located.parts.is_none() && located.bytes_per_cycle > p.memory_bytes {
        summary.warnings.push(format!(
            "one cycle needs about {:.2} GiB, more than memory_gb = {}: cycles were located one at a time",
            located.bytes_per_cycle / crate::io::stack::GIB,
            p.raw.memory_gb
        ));
    }
    report::write(out, &rep)?;
    summary.stages.push((Stage::Report, StageRun::Computed));
    summary.total_seconds = t0.elapsed().as_secs_f64();
    let path = out.join("run.json");
    write_atomic_bytes(&path, &serde_json::to_vec_pretty(&summary).unwrap_or_default())
        .map_err(write_err(&path))?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::VoxelSize;
    use ndarray::Array3;

    #[test]
    fn memory_budget_bounds_the_cycles_in_flight() {
        let gib = crate::io::stack::GIB;
        // 10 M voxels ≈ 0.84 GiB each: a 4 GiB budget holds 4, capped by the threads.
        assert_eq!(cycles_in_flight(4.0 * gib, 10_000_000, 8).0, 4);
        assert_eq!(cycles_in_flight(4.0 * gib, 10_000_000, 2).0, 2);
        // Too big for the budget: still one at a time.
        assert_eq!(cycles_in_flight(0.1 * gib, 10_000_000, 8).0, 1);
    }

    #[test]
    fn flip_and_crop_follow_the_box_interior() {
        let text = r#"
name = "t"
out = "o"
[input]
folder = "s"
[geometry]
box = [2.0, 1.0, 3.0]
origin = [1.0, 1.0, 2.0]
flip = ["z"]
diameters = [1.0, 1.0]
"#;
        let p = Pipeline::parse(Path::new("t.toml"), text).unwrap();
        // 4 × 3 × 6 voxels of 1 mm (x, y, z); mark the voxel at x = 1.5, y = 1.5 and file row 1.
        let mut data = Array3::<f32>::zeros((3, 6, 4));
        data[[1, 1, 1]] = 7.0;
        let v = orient_and_crop(Volume::new(data, VoxelSize::isotropic(1.0).unwrap()), &p).unwrap();
        assert_eq!(v.data.dim(), (1, 3, 2));
        // File row 1 from the top is row 4 after the flip, z = 6 − 4 − 0.5 = 1.5 mm: below the box
        // floor at z = 2 mm, so the mark is cropped away...
        assert_eq!(v.data.sum(), 0.0);
        let mut data = Array3::<f32>::zeros((3, 6, 4));
        // ...while file row 4 (z = 1.5 unflipped) becomes row 1, z = 4.5 mm: box height 2.5 mm, the
        // box's row 3 − 2.5 − 0.5 = 0 from its top, at x = 1.5 − 1 = 0.5 mm.
        data[[1, 4, 1]] = 7.0;
        let v = orient_and_crop(Volume::new(data, VoxelSize::isotropic(1.0).unwrap()), &p).unwrap();
        assert_eq!(v.data[[0, 0, 0]], 7.0);
        let bad = "box = [2.0, 1.0, 3.0]\norigin = [1.0, 1.0, 4.0]";
        let p = Pipeline::parse(
            Path::new("t.toml"),
            &text.replace("box = [2.0, 1.0, 3.0]\norigin = [1.0, 1.0, 2.0]", bad),
        )
        .unwrap();
        let err =
            orient_and_crop(Volume::new(Array3::zeros((3, 6, 4)), VoxelSize::isotropic(1.0).unwrap()), &p)
                .unwrap_err();
        assert!(err.contains("along z (4 + 3 mm) exceeds the stack"), "{err}");
    }

    #[test]
    fn a_run_of_slices_read_through_the_crop_is_that_run_of_the_cropped_volume() {
        for flip in ["[]", "[\"y\"]", "[\"y\", \"x\", \"z\"]"] {
            let text = format!(
                "name = \"t\"\nout = \"o\"\n[input]\nfolder = \"s\"\n[geometry]\nbox = [3.0, 7.0, 4.0]\norigin = [1.0, 2.0, 1.0]\nflip = {flip}\ndiameters = [1.0, 1.0]\n"
            );
            let p = Pipeline::parse(Path::new("t.toml"), &text).unwrap();
            let voxel = VoxelSize::isotropic(1.0).unwrap();
            // 10 pages of 6 rows × 5 columns, every voxel its own value.
            let stack = Array3::from_shape_fn((10, 6, 5), |(j, k, i)| (100 * j + 10 * k + i) as f32);
            let whole = orient_and_crop(Volume::new(stack.clone(), voxel), &p).unwrap().data;
            let crop = Crop::new([10, 6, 5], voxel, &p).unwrap();
            assert_eq!((crop.slices(), crop.page()), (7, [4, 3]));
            for r in [0..7, 0..3, 2..5, 4..7, 6..7] {
                let pages = crop.pages(&r);
                let part = crop.apply(stack.slice(ndarray::s![pages, .., ..]).to_owned());
                assert_eq!(part, whole.slice(ndarray::s![r.clone(), .., ..]), "flip {flip}, slices {r:?}");
            }
        }
    }
}
