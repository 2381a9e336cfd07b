//! `rims stats`: every statistic of a tracks table (centres of mass, segregation time,
//! displacements, P(Δz|φ), σ(τ) and its fit, neighbour RMSD), one CSV each into a folder, and the
//! figures of them as PNGs beside the CSVs.

use crate::cmd::Global;
use crate::cmd::profile::FieldArgs;
use crate::cmd::solve::NormArg;
use anyhow::Context;
use clap::Args;
use rims::figures::stats::{StatsFigureOptions, write_figures};
use rims::figures::theory::DisplacementModel;
use rims::io::tables::read_tracks;
use rims::stats::{StatsParams, StatsSettings, compute, write_report};
use rims::theory::{Flux, Normalisation};
use std::path::PathBuf;

/// Statistics of a tracks table, one CSV per statistic into --out.
#[derive(Debug, Clone, Args)]
pub struct StatsArgs {
    /// Tracks CSV (positions columns plus `particle`).
    pub tracks: PathBuf,
    #[command(flatten)]
    pub field: FieldArgs,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Segregation time tolerance, as a fraction of the total centre-of-mass change.
    #[arg(long, default_value_t = d().tolerance, allow_negative_numbers = true)]
    pub tolerance: f64,
    /// Last frames averaged for the final centre of mass.
    #[arg(long, default_value_t = d().final_window)]
    pub final_window: usize,
    /// Equal-count φ bins for ⟨Δz⟩(φ) and P(Δz|φ).
    #[arg(long, default_value_t = d().phi_bins)]
    pub phi_bins: usize,
    /// Δz bins of the P(Δz|φ) histogram.
    #[arg(long, default_value_t = d().dz_bins)]
    pub dz_bins: usize,
    /// Largest lag τ (cycles) for σ(τ) [default: half the span of frames].
    #[arg(long)]
    pub tau_max: Option<u32>,
    /// Bootstrap resamples for the σ(τ) intervals.
    #[arg(long, default_value_t = d().bootstrap)]
    pub bootstrap: usize,
    /// Seed of the bootstrap.
    #[arg(long, default_value_t = d().seed)]
    pub seed: u64,
    /// Neighbour radius (mm) for the neighbour RMSD [default: 1.5 × the largest diameter].
    #[arg(long, alias = "radius", allow_negative_numbers = true)]
    pub neighbour_radius: Option<f64>,
    /// Write only the CSVs, no figures.
    #[arg(long)]
    pub no_figures: bool,
    /// Bed height h (mm) for the z/h axis of the φ map [default: estimated from the first frame].
    #[arg(long, value_name = "H")]
    pub height: Option<f64>,
    /// Grain displacement amplitude A = h·tan θ_max (mm): draw |⟨Δz⟩| in units of A.
    #[arg(long, value_name = "A")]
    pub amplitude: Option<f64>,
    /// Theory curve over the displacement figures, `quadratic:SR` or `cubic:SR:KAPPA` (repeatable;
    /// needs --amplitude).
    #[arg(long = "theory", value_name = "MODEL")]
    pub theory: Vec<String>,
    /// Normalisation of the cubic's A_κ for --theory.
    #[arg(long, value_enum, default_value = "amplitude")]
    pub normalisation: NormArg,
}

fn d() -> StatsParams {
    StatsParams::default()
}

impl StatsArgs {
    /// The library's settings from the flags.
    pub fn params(&self) -> StatsParams {
        StatsParams {
            tolerance: self.tolerance,
            final_window: self.final_window,
            phi_bins: self.phi_bins,
            dz_bins: self.dz_bins,
            tau_max: self.tau_max,
            bootstrap: self.bootstrap,
            seed: self.seed,
            neighbour_radius: self.neighbour_radius,
        }
    }
}

fn parse_theory(text: &str, norm: Normalisation, dashed: bool) -> anyhow::Result<DisplacementModel> {
    let num = |s: &str, what: &str| -> anyhow::Result<f64> {
        let v =
            s.trim().parse::<f64>().with_context(|| format!("--theory {text:?}: {what} is not a number"))?;
        if !(v.is_finite() && v >= 0.0) {
            anyhow::bail!("--theory {text:?}: {what} must be finite and ≥ 0");
        }
        Ok(v)
    };
    let parts: Vec<&str> = text.split(':').collect();
    let (flux, sr) = match parts.as_slice() {
        ["quadratic", sr] => (Flux::quadratic(), num(sr, "S_r")?),
        ["cubic", sr, k] => (
            Flux::cubic(num(k, "kappa")?, norm).with_context(|| format!("--theory {text:?}"))?,
            num(sr, "S_r")?,
        ),
        _ => anyhow::bail!("--theory {text:?}: expected `quadratic:SR` or `cubic:SR:KAPPA`"),
    };
    Ok(DisplacementModel { flux, sr, dashed })
}

pub fn run(args: StatsArgs, g: &Global) -> anyhow::Result<()> {
    super::writable_folder(&args.out)?;
    let table = read_tracks(&args.tracks)?;
    if table.is_empty() {
        anyhow::bail!("{}: table has no rows; nothing to compute", args.tracks.display());
    }
    let opts = args.params();
    opts.validate().map_err(super::flag_error)?;
    let profile = args.field.settings(&table).with_context(|| args.tracks.display().to_string())?;
    if let Some(note) = profile.bin_note() {
        g.say(note);
    }
    let bin = profile.bin();
    let settings = StatsSettings::new(profile, opts)?;
    for (name, v) in [("--height", args.height), ("--amplitude", args.amplitude)] {
        if let Some(v) = v
            && !(v.is_finite() && v > 0.0)
        {
            anyhow::bail!("{name} {v}: must be a length > 0 mm");
        }
    }
    if !args.theory.is_empty() && args.amplitude.is_none() {
        anyhow::bail!("--theory needs --amplitude A (mm) to put the curves in mm");
    }
    let norm = args.normalisation.into();
    let figure_opts = StatsFigureOptions {
        bed_height: args.height,
        amplitude: args.amplitude,
        models: args
            .theory
            .iter()
            .enumerate()
            .map(|(i, t)| parse_theory(t, norm, i > 0))
            .collect::<anyhow::Result<_>>()?,
    };
    let bar = g.bar(table.n_frames() as u64, "stats");
    let report = compute(&table, &settings, &bar)?;
    bar.finish_and_clear();
    let written = write_report(&args.out, &report)?;
    for n in &report.notes {
        g.say(n);
    }
    for w in &report.warnings {
        g.say(format!("rims: warning: {w}"));
    }
    let figures = if args.no_figures { None } else { Some(write_figures(&args.out, &report, &figure_opts)?) };
    for s in figures.iter().flat_map(|f| &f.skipped) {
        g.say(format!("rims: warning: figure {} not drawn: {}", s.figure, s.reason));
    }
    g.say(format!(
        "{} frames, {} particles, {} displacements; profiles in bins of {bin} mm",
        table.n_frames(),
        table.len(),
        report.displacements.len()
    ));
    match report.segregation.t_s {
        Some(t) => {
            g.say(format!("segregation time t_s = {t} cycles (tolerance {})", report.segregation.tolerance))
        }
        None => g.say("segregation time: not reached"),
    }
    for f in &report.segregation.fits {
        g.say(format!(
            "  {} centre of mass: exponential τ = {:.3} cycles, z∞ = {:.3} mm",
            f.species, f.tau, f.z_inf
        ));
    }
    for f in &report.rmsd_fit {
        g.say(format!(
            "  {} σ² = D₀τ + w²τ²: D₀ = {:.4} mm²/cycle [{:.4}, {:.4}], w² = {:.4} mm²/cycle² [{:.4}, {:.4}]",
            f.species, f.d0, f.d0_lo, f.d0_hi, f.w2, f.w2_lo, f.w2_hi
        ));
    }
    let n_fig = figures.map_or(0, |f| f.written.len());
    g.say(format!("{} tables and {n_fig} figures written to {}", written.len(), args.out.display()));
    Ok(())
}
