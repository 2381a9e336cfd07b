//! `rims stats`: every statistic of a tracks table (centres of mass, segregation time,
//! displacements, P(Δz|φ), σ(τ) and its fit, neighbour RMSD), one CSV each into a folder.

use crate::cmd::Global;
use crate::cmd::profile::FieldArgs;
use clap::Args;
use rims::io::tables::read_positions;
use rims::stats::{StatsOptions, StatsSettings, compute, write_report};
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
    /// Bin height DZ (mm) of the φ profiles behind the local φ [default: the smallest diameter].
    #[arg(long, value_name = "DZ")]
    pub bin: Option<f64>,
    /// Segregation time tolerance, as a fraction of the total centre-of-mass change.
    #[arg(long, default_value_t = 0.1)]
    pub tolerance: f64,
    /// Equal-count φ bins for ⟨Δz⟩(φ) and P(Δz|φ).
    #[arg(long, default_value_t = 10)]
    pub phi_bins: usize,
    /// Largest lag τ (cycles) for σ(τ) [default: half the span of frames].
    #[arg(long)]
    pub tau_max: Option<u32>,
    /// Bootstrap resamples for the σ(τ) intervals.
    #[arg(long, default_value_t = 200)]
    pub bootstrap: usize,
    /// Seed of the bootstrap.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Neighbour radius (mm) for the neighbour RMSD [default: 1.5 × the largest diameter].
    #[arg(long)]
    pub radius: Option<f64>,
}

pub fn run(args: StatsArgs, g: &Global) -> anyhow::Result<()> {
    let table = read_positions(&args.tracks)?;
    let bin = match args.bin {
        Some(b) => b,
        None => table.rows.iter().map(|p| p.diameter).fold(f64::INFINITY, f64::min),
    };
    if !bin.is_finite() {
        anyhow::bail!("{}: table has no rows; nothing to compute", args.tracks.display());
    }
    let opts = StatsOptions {
        tolerance: args.tolerance,
        phi_bins: args.phi_bins,
        tau_max: args.tau_max,
        bootstrap: args.bootstrap,
        seed: args.seed,
        neighbour_radius: args.radius,
        ..StatsOptions::default()
    };
    let settings = StatsSettings::new(args.field.settings(bin)?, opts)?;
    let bar = g.bar(table.n_frames() as u64, "stats");
    let report = compute(&table, &settings, &bar)?;
    bar.finish_and_clear();
    let written = write_report(&args.out, &report)?;
    for w in &report.warnings {
        g.say(format!("warning: {w}"));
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
    g.say(format!("{} tables written to {}", written.len(), args.out.display()));
    Ok(())
}
