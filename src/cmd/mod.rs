//! Command-line front ends: each subcommand turns raw flags into validated settings, then makes one
//! library call. Only this layer prints and owns progress bars.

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

/// Options shared by every subcommand.
#[derive(Debug, Clone, Copy)]
pub struct Global {
    pub quiet: bool,
}

impl Global {
    /// A progress bar for a stage of `len` steps, hidden with `--quiet`.
    pub fn bar(&self, len: u64, what: &str) -> ProgressBar {
        if self.quiet {
            return ProgressBar::hidden();
        }
        let bar = ProgressBar::new(len);
        bar.set_style(
            ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
                .expect("static template")
                .progress_chars("=> "),
        );
        bar.set_message(what.to_string());
        bar
    }

    /// Print a line unless `--quiet`.
    pub fn say(&self, line: impl AsRef<str>) {
        if !self.quiet {
            eprintln!("{}", line.as_ref());
        }
    }
}
