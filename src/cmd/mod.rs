//! Command-line front ends: each subcommand turns raw flags into validated settings, then makes one
//! library call. Only this layer prints and owns progress bars.

#[cfg(test)]
mod defaults;
pub mod fit;
pub mod inspect;
pub mod link;
pub mod locate;
pub mod profile;
pub mod render;
pub mod run;
pub mod score;
pub mod solve;
pub mod stats;

use indicatif::{ProgressBar, ProgressStyle};

/// A setting the library refused, as the command line says it: the flag and the problem
/// (`--max-chi2: must be > 0 (got -1)`).
pub fn flag_error(e: rims::settings::Invalid) -> anyhow::Error {
    anyhow::anyhow!(e.for_flag())
}

/// Options shared by every subcommand.
#[derive(Debug, Clone, Copy)]
pub struct Global {
    pub quiet: bool,
}

/// The flags of the commands that read stacks.
#[derive(clap::Args, Debug, Clone)]
pub struct ReadArgs {
    /// The channel (from 1) of multi-channel ImageJ or OME-TIFF stacks.
    #[arg(long, value_name = "N")]
    pub channel: Option<usize>,
    /// Memory budget (GiB) for reading one stack: a bigger one is refused before anything is
    /// allocated [default: ¾ of this machine's memory].
    #[arg(long, value_name = "GIB", allow_negative_numbers = true)]
    pub memory_gb: Option<f64>,
}

impl ReadArgs {
    /// The library's read options from the flags (its defaults where a flag is absent), validated.
    pub fn options(&self) -> anyhow::Result<rims::io::stack::ReadOptions> {
        rims::io::stack::ReadOptions::new(self.memory_gb, self.channel).map_err(flag_error)
    }
}

impl Global {
    /// A progress bar for a stage of `len` steps, hidden with `--quiet`.
    pub fn bar(&self, len: u64, what: &str) -> ProgressBar {
        if self.quiet {
            return ProgressBar::hidden();
        }
        let bar = ProgressBar::new(len);
        bar.set_style(
            ProgressStyle::with_template("{msg:>20} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
                .expect("static template")
                .progress_chars("=> "),
        );
        bar.set_message(what.to_string());
        bar
    }

    /// Print a line unless `--quiet`.
    pub fn say(&self, line: impl AsRef<str>) {
        if !self.quiet {
            to_stderr(line.as_ref());
        }
    }
}

/// Refuse, before any work, an output file that could not be written at the end.
pub fn writable(path: &std::path::Path) -> anyhow::Result<()> {
    rims::io::atomic::check_writable(path)
        .map_err(|e| anyhow::anyhow!("{}: cannot write the output here: {e}", path.display()))
}

/// Refuse, before any work, an output folder that could not take the results at the end.
pub fn writable_folder(dir: &std::path::Path) -> anyhow::Result<()> {
    rims::io::atomic::check_folder_writable(dir)
        .map_err(|e| anyhow::anyhow!("{}: cannot write the outputs here: {e}", dir.display()))
}

/// One line of results on stdout. A reader that has stopped (`rims score … | head`) ends the
/// command quietly, as it would end any Unix filter.
pub fn to_stdout(line: &str) {
    use std::io::Write;
    if writeln!(std::io::stdout().lock(), "{line}").is_err() {
        std::process::exit(141);
    }
}

/// One line on stderr. A closed or broken stderr (`… 2>&1 | head -c 10`) loses the message, never
/// the result: `eprintln!` would panic there, before the output is written.
pub fn to_stderr(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "{line}");
}
