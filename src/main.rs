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
    /// Run a whole pipeline (pipelines/*.toml) into one output folder, resumably.
    Run(cmd::run::RunArgs),
    /// Make a synthetic scene: packing, laser-sheet stack and ground truth.
    Render(cmd::render::Args),
    /// Read stacks and describe them (size, bit depth, voxel size, grey levels).
    Inspect(cmd::inspect::InspectArgs),
    /// Locate sphere centres in stacks (one frame per stack).
    Locate(cmd::locate::LocateArgs),
    /// Score located positions against ground truth.
    Score(cmd::score::ScoreArgs),
    /// Link per-cycle positions into tracks.
    Link(cmd::link::LinkArgs),
    /// Volume-fraction profiles per frame in height bins.
    Profile(cmd::profile::ProfileArgs),
    /// Statistics of a tracks table, one CSV per statistic.
    Stats(cmd::stats::StatsArgs),
    /// Solve the segregation equation from the layered start into a profiles table.
    Solve(cmd::solve::SolveArgs),
    /// Fit S_r, D_r (and κ) to a profiles table, with model choice.
    Fit(cmd::fit::FitArgs),
}

fn main() -> ExitCode {
    // glibc's malloc raises its mmap threshold each time a big buffer is freed, after which later
    // big buffers (maps, per-iteration tables) come from the heap and stay there once freed, so the
    // resident size grows through a locate. A fixed trim threshold keeps the mmap threshold fixed
    // too: measured on the 10.3 M-voxel dy = 2·dx reference scan, peak RSS 99–101 → 77 MB, and on the
    // 20.5 M-voxel one 123 → 116 MB, CPU time unchanged (README, speed of the exact model).
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; it is called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 20);
    }
    // SIGPIPE stays ignored (Rust's default): a closed stderr must not kill a run before it writes
    // its results. Printing goes through `cmd::to_stdout` / `cmd::to_stderr`, which handle a closed
    // pipe themselves.
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                e.exit();
            }
            // One line, like every other error: clap's first line carries the problem.
            let text = e.render().to_string();
            let first = text.lines().next().unwrap_or("invalid command line");
            cmd::to_stderr(&format!("rims: {}", first.trim()));
            return ExitCode::from(2);
        }
    };
    // Ctrl-C, or SIGTERM from a scheduler (`scancel`), stops where it is: finished outputs stay,
    // half-written temporaries go (a pipeline resumes from its caches when run again).
    let _ = ctrlc::set_handler(|| {
        cmd::to_stderr("rims: interrupted: outputs not yet finished were removed; run again to redo them");
        rims::io::atomic::remove_in_flight_and_exit(130);
    });
    let global = cmd::Global { quiet: cli.quiet };
    let result: anyhow::Result<()> = match cli.command {
        Command::Locate(a) => cmd::locate::run(a, &global),
        Command::Score(a) => cmd::score::run(a, &global),
        Command::Inspect(a) => cmd::inspect::run(a, &global),
        Command::Profile(args) => cmd::profile::run(args, &global),
        Command::Stats(args) => cmd::stats::run(args, &global),
        Command::Link(args) => cmd::link::run(&args, &global),
        Command::Solve(args) => cmd::solve::run(&args, &global),
        Command::Fit(args) => cmd::fit::run(&args, &global),
        Command::Render(args) => cmd::render::run(args, global),
        Command::Run(args) => cmd::run::run(args, &global),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            cmd::to_stderr(&format!("rims: error: {}", one_line(&e)));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, each cause once: the library's errors already print their
/// source in their own message (`file: cannot read: why`), which anyhow's chain would repeat.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}
