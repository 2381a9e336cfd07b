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
    /// Make a synthetic scene: packing, laser-sheet stack and ground truth.
    Render(cmd::render::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let global = cmd::Global { quiet: cli.quiet };
    let result: anyhow::Result<()> = match cli.command {
        Command::Render(args) => cmd::render::run(args, global),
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
