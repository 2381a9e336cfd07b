//! Experiment folders: one stack per shear cycle (a multi-page TIFF file or a sub-folder of slices),
//! the cycle index being the last number in the entry's name (`cycle_007.tif` → cycle 7).
//!
//! Entries are taken in cycle order; a gap in the numbering is reported (as its own error variant,
//! or as a list from [`scan_cycles`] for a pipeline that prefers to skip the missing cycles).

use crate::io::stack::{StackError, natural_cmp};
use std::path::{Path, PathBuf};

/// Whether a cycle's stack is one file or a folder of slices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CycleKind {
    File,
    Folder,
}

/// One cycle's stack in an experiment folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CyclePath {
    /// Cycle index taken from the name.
    pub cycle: u64,
    pub path: PathBuf,
    pub kind: CycleKind,
}

/// The stacks of an experiment, in cycle order, with the cycle numbers missing between the first
/// and the last.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CycleScan {
    pub cycles: Vec<CyclePath>,
    pub missing: Vec<u64>,
}

/// The last run of ASCII digits in `name` as a number.
fn cycle_number(name: &str) -> Option<u64> {
    let bytes = name.as_bytes();
    let end = bytes.iter().rposition(|c| c.is_ascii_digit())? + 1;
    let start = bytes[..end].iter().rposition(|c| !c.is_ascii_digit()).map_or(0, |i| i + 1);
    name[start..end].parse().ok()
}

fn is_tiff(path: &Path) -> bool {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
    matches!(ext.as_deref(), Some("tif" | "tiff"))
}

/// The file name of cycle `cycle` in an experiment folder written by rims (`cycle_0007.tif`): the
/// one name `rims render --cycles` and the pipeline's demo both write, and that [`list_cycles`]
/// reads back (by its last number).
pub fn cycle_file_name(cycle: u64) -> String {
    format!("cycle_{cycle:04}.tif")
}

/// List an experiment folder's stacks: `.tif`/`.tiff` files and sub-folders (hidden entries and
/// other files, such as notes or pipeline files, are ignored), ordered by cycle number. Gaps are
/// returned in `missing`, not raised.
pub fn scan_cycles(dir: &Path) -> Result<CycleScan, StackError> {
    let read_err = |source| StackError::Read { path: dir.to_path_buf(), source };
    if !dir.exists() {
        return Err(StackError::Missing { path: dir.to_path_buf() });
    }
    let mut entries = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(read_err)? {
        let entry = entry.map_err(read_err)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let path = entry.path();
        if name.starts_with('.') {
            continue;
        }
        let kind = if path.is_dir() {
            CycleKind::Folder
        } else if is_tiff(&path) {
            CycleKind::File
        } else {
            continue;
        };
        let stem = match kind {
            CycleKind::File => path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            CycleKind::Folder => name.clone(),
        };
        let cycle = cycle_number(&stem).ok_or_else(|| StackError::NoCycleNumber { path: path.clone() })?;
        entries.push((name, CyclePath { cycle, path, kind }));
    }
    if entries.is_empty() {
        return Err(StackError::EmptyExperiment { path: dir.to_path_buf() });
    }
    entries.sort_by(|a, b| a.1.cycle.cmp(&b.1.cycle).then_with(|| natural_cmp(&a.0, &b.0)));
    let cycles: Vec<CyclePath> = entries.into_iter().map(|(_, c)| c).collect();
    let mut missing = Vec::new();
    for pair in cycles.windows(2) {
        if pair[0].cycle == pair[1].cycle {
            return Err(StackError::DuplicateCycle {
                first: pair[0].path.clone(),
                second: pair[1].path.clone(),
                cycle: pair[0].cycle,
            });
        }
        missing.extend(pair[0].cycle + 1..pair[1].cycle);
    }
    Ok(CycleScan { cycles, missing })
}

/// List an experiment folder's stacks in cycle order; a gap in the numbering is an error
/// ([`StackError::MissingCycle`]) naming the first missing cycle.
pub fn list_cycles(dir: &Path) -> Result<Vec<CyclePath>, StackError> {
    let scan = scan_cycles(dir)?;
    if let Some(&missing) = scan.missing.first() {
        let next = scan.cycles.iter().find(|c| c.cycle > missing).map(|c| c.path.clone()).unwrap_or_default();
        let first = scan.cycles[0].cycle;
        let last = scan.cycles[scan.cycles.len() - 1].cycle;
        return Err(StackError::MissingCycle { dir: dir.to_path_buf(), missing, first, last, next });
    }
    Ok(scan.cycles)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cycle_number_is_last_digit_run() {
        assert_eq!(cycle_number("cycle_003"), Some(3));
        assert_eq!(cycle_number("run2_cycle10"), Some(10));
        assert_eq!(cycle_number("scan"), None);
    }
}
