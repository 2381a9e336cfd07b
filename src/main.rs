//! The `rims` command line: parse flags, validate them into settings, call the library, and turn any
//! error into one clear line and a non-zero exit.

mod cmd;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "rims",
    version,
    about = "Sphere centres, tracks and segregation physics from laser-sheet scans"
)]
struct Cli {
    /// No progress bars or summaries (errors are still printed).
    #[arg(long, short, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Solve the segregation equation from the layered start into a profiles table.
    Solve(cmd::solve::SolveArgs),
    /// Fit S_r, D_r (and κ) to a profiles table, with model choice.
    Fit(cmd::fit::FitArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let global = cmd::Global { quiet: cli.quiet };
    let result: anyhow::Result<()> = match cli.command {
        Command::Solve(args) => cmd::solve::run(&args, &global),
        Command::Fit(args) => cmd::fit::run(&args, &global),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let _ = global;
            eprintln!("rims: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
