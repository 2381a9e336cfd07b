//! Shards: a deterministic share of the cycles for one job of an array (`--shard I/N`, I from 0), and
//! merging the locate caches of shard output folders into one.
//!
//! Cycle c belongs to shard `c mod N`: every job sees the same share whatever the others do, the
//! shares are disjoint and cover every cycle, and neighbouring cycles (which cost about the same)
//! are spread over the jobs.

use crate::pipeline::cache::{cycle_paths, load_record};
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Shard `index` of `count` (0 ≤ index < count).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl Shard {
    pub fn new(index: u64, count: u64) -> Result<Self, String> {
        if count == 0 {
            return Err("shard count N must be ≥ 1".into());
        }
        if index >= count {
            return Err(format!("shard index {index} must be below the count {count} (shards are 0..N-1)"));
        }
        Ok(Self { index, count })
    }

    /// Whether cycle number `cycle` is this shard's.
    pub fn owns(&self, cycle: u64) -> bool {
        cycle % self.count == self.index
    }
}

impl FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (i, n) = s.split_once('/').ok_or_else(|| format!("expected I/N such as 0/4, got {s:?}"))?;
        let num =
            |t: &str| t.trim().parse::<u64>().map_err(|_| format!("expected I/N such as 0/4, got {s:?}"));
        Shard::new(num(i)?, num(n)?)
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// Copy the valid cache entries of `cycles` (with their expected keys) from `from` into `into`,
/// skipping those `into` already holds. Returns the cycles copied. Copies are atomic (CSV first,
/// the record last), so an interrupted merge leaves complete entries or none.
pub fn merge_cycles(from: &Path, into: &Path, cycles: &[(u64, String)]) -> std::io::Result<Vec<u64>> {
    let mut copied = Vec::new();
    for (cycle, key) in cycles {
        if load_record(into, *cycle, key).is_some() || load_record(from, *cycle, key).is_none() {
            continue;
        }
        let (src_csv, src_meta) = cycle_paths(from, *cycle);
        let (dst_csv, dst_meta) = cycle_paths(into, *cycle);
        for (src, dst) in [(src_csv, dst_csv), (src_meta, dst_meta)] {
            let bytes = std::fs::read(&src).map_err(|e| with_path(e, &src))?;
            crate::io::atomic::write_atomic_bytes(&dst, &bytes).map_err(|e| with_path(e, &dst))?;
        }
        copied.push(*cycle);
    }
    Ok(copied)
}

/// An I/O error naming its file, its kind and cause kept.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
struct AtPath {
    path: PathBuf,
    source: std::io::Error,
}

fn with_path(source: std::io::Error, p: &Path) -> std::io::Error {
    std::io::Error::new(source.kind(), AtPath { path: p.to_path_buf(), source })
}

/// The locate cache folder of an output folder.
pub fn locate_cache(out: &Path) -> PathBuf {
    out.join("cache").join("locate")
}

/// The cycles the shard runs writing into `out` or into `merge` found bad (`run-shard-I-of-N.json`),
/// as they recorded them. A record left by an earlier array with another shard count is read too:
/// a cycle it found bad and the new array never reached would count as bad, not as missing.
pub(super) fn bad_cycles(out: &Path, merge: &[PathBuf]) -> std::collections::HashMap<u64, super::BadCycle> {
    let mut bad = std::collections::HashMap::new();
    for dir in std::iter::once(out).chain(merge.iter().map(PathBuf::as_path)) {
        let Ok(entries) = std::fs::read_dir(dir) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if !(name.starts_with("run-shard-") && name.ends_with(".json")) {
                continue;
            }
            // Only the bad cycles of the shard's `RunSummary`.
            #[derive(serde::Deserialize)]
            struct ShardRun {
                bad: Vec<super::BadCycle>,
            }
            let Ok(text) = std::fs::read(e.path()) else { continue };
            let Ok(run) = serde_json::from_slice::<ShardRun>(&text) else { continue };
            bad.extend(run.bad.into_iter().map(|b| (b.cycle, b)));
        }
    }
    bad
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_cycles() {
        let shards: Vec<Shard> = (0..3).map(|i| Shard::new(i, 3).unwrap()).collect();
        for c in 0..20 {
            assert_eq!(shards.iter().filter(|s| s.owns(c)).count(), 1);
        }
        assert_eq!("1/4".parse::<Shard>().unwrap(), Shard { index: 1, count: 4 });
        assert!("4/4".parse::<Shard>().unwrap_err().contains("below the count"));
        assert!("x".parse::<Shard>().is_err());
    }
}
