//! `rims run PIPELINE.toml`: validate the pipeline file, then one library call
//! ([`rims::pipeline::run`]) that runs every stage into the output folder; print a summary with units.

use super::Global;
use anyhow::Result;
use rims::campaign::{Campaign, CampaignOptions};
use rims::pipeline::config::Pipeline;
use rims::pipeline::shard::Shard;
use rims::pipeline::{RunOptions, Stage, StageRun, run as run_pipeline};
use std::path::PathBuf;

/// Run a pipeline: render (demo) → locate → link → profiles → statistics → fit → figures → report.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Pipeline file (see pipelines/demo.toml and pipelines/shearbox.toml), or a campaign file of
    /// several experiments (`[[experiment]]` tables; see pipelines/demo_campaign.toml).
    pub pipeline: PathBuf,
    /// Output folder [default: the `out` the pipeline file names, relative to it].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Use the output folder even if it belongs to another pipeline (or is a non-empty folder
    /// without a manifest).
    #[arg(long)]
    pub force: bool,
    /// Locate only shard I of N (0 ≤ I < N): the cycles whose number is I modulo N. For job arrays;
    /// combine afterwards with --merge. For a campaign: run the experiments whose index is I modulo N,
    /// whole.
    #[arg(long, value_name = "I/N", conflicts_with = "merge")]
    pub shard: Option<Shard>,
    /// Merge the locate caches of these shard output folders into --out, then run every stage
    /// (with no folder: the shards wrote into --out itself). Locates nothing: a cycle no shard
    /// located is an error naming it. For a campaign: no folders; runs only the cross-experiment
    /// stage, refusing while an experiment is unfinished.
    #[arg(long, value_name = "SHARD_OUT", num_args = 0..)]
    pub merge: Option<Vec<PathBuf>>,
    /// Memory budget (GiB) for reading one cycle's stack: a bigger one is refused before anything
    /// is allocated [default: ¾ of this machine's memory]. (memory_gb in the pipeline file bounds
    /// the cycles located at once, and a cycle too big for it is located in parts, each part within
    /// it: the file's budget, so that every node splits alike.)
    #[arg(long, value_name = "GIB", allow_negative_numbers = true)]
    pub memory_gb: Option<f64>,
}

pub fn run(args: RunArgs, g: &Global) -> Result<()> {
    let text = std::fs::read_to_string(&args.pipeline)
        .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", args.pipeline.display()))?;
    if rims::campaign::config::is_campaign(&text) {
        return run_campaign(args, &text, g);
    }
    let mut pipeline = Pipeline::parse(&args.pipeline, &text)?;
    // Each cycle is read to be located: the budget holds locate's working memory.
    pipeline.read =
        super::ReadArgs { channel: pipeline.read.channel, memory_gb: args.memory_gb }.options()?.for_locate();
    let opts = RunOptions {
        out: args.out.clone().unwrap_or_else(|| pipeline.out.clone()),
        force: args.force,
        shard: args.shard,
        merge_only: args.merge.is_some(),
        merge: args.merge.unwrap_or_default(),
    };
    let bar = |stage: &str, len: u64| g.bar(len, stage);
    let s = run_pipeline(&pipeline, &opts, &bar)?;
    // A skipped cycle is lost data: shown even with --quiet, and the run says its results are partial
    // (it exits 0: the pipeline asked to skip bad cycles rather than fail).
    warn_skipped("", &s.bad);
    if !s.bad.is_empty() {
        super::to_stderr(&format!(
            "rims: warning: results are partial: {} of {} cycles skipped (on_bad_cycle = \"skip\"); fix or remove them and run again, or set on_bad_cycle = \"fail\"",
            s.bad.len(),
            s.cycles
        ));
    }
    let secs = |stage: Stage| s.seconds.iter().find(|(n, _)| *n == stage).map_or(0.0, |(_, t)| *t);
    let shard = s.shard.as_ref().map(|x| format!(" (shard {x})")).unwrap_or_default();
    g.say(format!(
        "{} cycles{shard}: {} located, {} from the cache, {} merged from shards, {} bad",
        s.cycles,
        s.located.len(),
        s.reused.len(),
        s.merged.len(),
        s.bad.len()
    ));
    if !s.located.is_empty() {
        let t = secs(Stage::Locate);
        g.say(format!(
            "locate: {:.2} s for {} cycles ({:.2} s/cycle, {:.2} M voxels/s, {} thread(s)), {} at a time (≈ {:.0} MiB each)",
            t,
            s.located.len(),
            t / s.located.len() as f64,
            (s.located.len() * s.voxels_per_cycle) as f64 / t.max(1e-9) / 1e6,
            rayon::current_num_threads(),
            s.in_flight,
            s.bytes_per_cycle / 1048576.0
        ));
    }
    if let Some(parts) = s.parts {
        g.say(format!(
            "each cycle located in {} parts of {} slices, read with {} more on each side (a whole cycle does not fit memory_gb at {} B/voxel, or locate.part_slices is set); its imaging model measured on slices {} to {} of the cropped volume",
            parts.parts,
            parts.slices,
            parts.overlap,
            rims::io::stack::LOCATE_BYTES_PER_VOXEL,
            parts.measured_on[0],
            parts.measured_on[1]
        ));
    }
    for (name, state) in &s.stages {
        let text = match state {
            StageRun::Computed => "computed".to_string(),
            StageRun::Cached => "unchanged (kept)".to_string(),
            StageRun::NotRun(why) => format!("not run: {why}"),
        };
        let time = s.seconds.iter().find(|(n, _)| n == name).map(|(_, t)| format!(" ({t:.2} s)"));
        g.say(format!("  {name:>9}: {text}{}", time.unwrap_or_default()));
    }
    for w in s.warnings.iter().filter(|w| !w.contains("skipped:")) {
        g.say(format!("rims: warning: {w}"));
    }
    if s.shard.is_none() {
        g.say(format!(
            "{} spheres; report {} ({:.2} s in all)",
            s.particles,
            s.out.join("report.md").display(),
            s.total_seconds
        ));
    } else {
        g.say(format!("shard done in {:.2} s; caches in {}", s.total_seconds, s.out.join("cache").display()));
    }
    Ok(())
}

/// A campaign file (`[[experiment]]` tables): every experiment's pipeline, then the
/// cross-experiment stage.
fn run_campaign(args: RunArgs, text: &str, g: &Global) -> Result<()> {
    let mut campaign = Campaign::parse(&args.pipeline, text)?;
    if args.merge.as_ref().is_some_and(|m| !m.is_empty()) {
        anyhow::bail!(
            "{}: a campaign's shards write into one output folder: give --merge without folders",
            args.pipeline.display()
        );
    }
    let read = super::ReadArgs { channel: None, memory_gb: args.memory_gb }.options()?.for_locate();
    for e in &mut campaign.experiments {
        e.pipeline.read = rims::io::stack::ReadOptions { channel: e.pipeline.read.channel, ..read };
    }
    let opts = CampaignOptions {
        out: args.out.clone().unwrap_or_else(|| campaign.out.clone()),
        force: args.force,
        shard: args.shard,
        merge_only: args.merge.is_some(),
    };
    let bar = |stage: &str, len: u64| g.bar(len, stage);
    let say = |line: String| g.say(line);
    let s = rims::campaign::run(&campaign, &opts, &bar, &say)?;
    for (name, r) in &s.runs {
        let computed = r.stages.iter().filter(|(_, st)| *st == StageRun::Computed).count();
        g.say(format!(
            "  {name}: {} cycles ({} located, {} from the cache), {} of {} stages computed, {} spheres, {:.2} s",
            r.cycles,
            r.located.len(),
            r.reused.len(),
            computed,
            r.stages.len(),
            r.particles,
            r.total_seconds
        ));
        warn_skipped(&format!("{name}: "), &r.bad);
        for w in r.warnings.iter().filter(|w| !w.contains("skipped:")) {
            g.say(format!("rims: warning: {name}: {w}"));
        }
    }
    match &s.cross {
        Some(c) => {
            for t in &c.times {
                let value = match (t.t_s, t.sigma) {
                    (Some(v), Some(e)) => format!("{v:.2} ± {e:.2} cycles"),
                    (Some(v), None) => format!("{v:.2} cycles (no error)"),
                    (None, _) => "not reached".into(),
                };
                g.say(format!("  t_s({}, Φ = {:.3}) = {value}", t.label, t.phi));
            }
            for n in &c.notes {
                g.say(format!("rims: note: {n}"));
            }
            g.say(format!(
                "{} experiments; campaign report {} ({:.2} s in all)",
                campaign.experiments.len(),
                s.out.join("report.md").display(),
                s.total_seconds
            ));
        }
        None => g.say(format!(
            "shard done: {} experiment(s) in {:.2} s; run again with --merge for the cross-experiment stage",
            s.runs.len(),
            s.total_seconds
        )),
    }
    Ok(())
}

/// Each skipped cycle on stderr, even with --quiet (lost data), after `prefix` (the experiment).
fn warn_skipped(prefix: &str, bad: &[rims::pipeline::BadCycle]) {
    for b in bad {
        super::to_stderr(&format!(
            "rims: warning: {prefix}{}: cycle {} skipped: {}",
            b.path.display(),
            b.cycle,
            b.reason
        ));
    }
}
