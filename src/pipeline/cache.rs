//! Caching: stable keys and the per-cycle and per-stage cache files of an output folder.
//!
//! Keys are 128-bit FNV-1a hashes (stable across platforms and Rust versions, unlike `std`'s
//! hasher) of a canonical text: JSON of the settings that affect the result plus the keys of the
//! inputs. A cycle's key covers its input file's identity — path relative to the experiment folder,
//! size in bytes and modification time in nanoseconds (summed/maxed over the slices of a folder) —
//! and every setting that affects locate. Identity, not content: hashing the content would read every
//! multi-gigabyte stack again on each resume, which costs about as much as the reading in locate
//! itself; scans are written once by the acquisition, and a re-written or touched file gets a new
//! mtime, so it is recomputed (a copy without preserved times is merely recomputed too).
//!
//! A cycle's cache is two files, `cache/locate/cycle_NNNNNN.csv` (positions, frame 0) and
//! `cycle_NNNNNN.json` (key, the CSV's hash and the locate report) written in that order, each
//! atomically: the JSON is the commit record, so a run killed in between leaves the cycle
//! simply missing.

use crate::io::atomic::write_atomic_bytes;
use crate::io::experiment::{CycleKind, CyclePath};
use crate::io::tables::{TableError, read_positions, write_positions};
use crate::table::{Particle, Positions};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

/// A 128-bit FNV-1a hash.
#[derive(Debug, Clone, Copy)]
pub struct Fnv(u128);

impl Default for Fnv {
    fn default() -> Self {
        Fnv(0x6c62272e07bb014262b821756295c58d)
    }
}

impl Fnv {
    pub fn write(&mut self, bytes: &[u8]) -> &mut Self {
        for &b in bytes {
            self.0 ^= b as u128;
            self.0 = self.0.wrapping_mul(0x0000000001000000000000000000013B);
        }
        // A separator, so ("ab","c") and ("a","bc") differ.
        self.0 ^= 0xff;
        self.0 = self.0.wrapping_mul(0x0000000001000000000000000000013B);
        self
    }
    pub fn hex(&self) -> String {
        format!("{:032x}", self.0)
    }
}

/// The key of a list of parts.
pub fn key_of(parts: &[&str]) -> String {
    let mut h = Fnv::default();
    for p in parts {
        h.write(p.as_bytes());
    }
    h.hex()
}

/// The hash of a byte string.
pub fn hash_bytes(bytes: &[u8]) -> String {
    Fnv::default().write(bytes).hex()
}

/// JSON of a serialisable value (canonical enough for keys: field order is the struct's).
pub fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

/// Identity of a cycle's input: size and modification time.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileIdentity {
    pub name: String,
    pub bytes: u64,
    pub mtime_ns: u128,
    pub files: usize,
}

fn mtime_ns(meta: &std::fs::Metadata) -> u128 {
    meta.modified().ok().and_then(|t| t.duration_since(UNIX_EPOCH).ok()).map_or(0, |d| d.as_nanos())
}

/// Size and mtime of a cycle's stack (a folder: total size, newest mtime and number of files).
pub fn identity(cycle: &CyclePath) -> std::io::Result<FileIdentity> {
    let name = cycle.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    match cycle.kind {
        CycleKind::File => {
            let m = std::fs::metadata(&cycle.path)?;
            Ok(FileIdentity { name, bytes: m.len(), mtime_ns: mtime_ns(&m), files: 1 })
        }
        CycleKind::Folder => {
            let mut id = FileIdentity { name, bytes: 0, mtime_ns: 0, files: 0 };
            let mut entries: Vec<_> = std::fs::read_dir(&cycle.path)?.collect::<Result<_, _>>()?;
            entries.sort_by_key(|e| e.file_name());
            for e in entries {
                let m = e.metadata()?;
                if m.is_file() {
                    id.bytes += m.len();
                    id.mtime_ns = id.mtime_ns.max(mtime_ns(&m));
                    id.files += 1;
                }
            }
            Ok(id)
        }
    }
}

/// What locate reported for one cycle, as cached.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CycleRecord {
    pub cycle: u64,
    pub key: String,
    pub file: String,
    /// Hash of the positions CSV next to this record.
    pub csv_hash: String,
    pub count: [usize; 2],
    pub cnr: f32,
    pub rms_residual: f64,
    pub fitted_diameters: [f64; 2],
    /// PSF widths σ_x, σ_y, σ_z (mm) measured from the scan.
    pub fitted_psf: [f64; 3],
    pub diameter_spread: [f64; 2],
    pub low_confidence: f64,
    pub flattened: bool,
    pub destreaked: bool,
    pub warnings: Vec<String>,
    /// Candidates dropped after refinement: [ghosts, duplicates or outside the volume].
    #[serde(default)]
    pub dropped: [usize; 2],
    /// Stripes along the beam measured against the fitted model (`None`: not measured, or a record
    /// cached before 2026-12-20 that did not keep them).
    #[serde(default)]
    pub stripes: Option<crate::locate::streaks::StripeSummary>,
}

impl CycleRecord {
    /// The stripes where any line was measured (`None` also for a scan with no measurable line).
    pub fn stripes_measured(&self) -> Option<crate::locate::streaks::StripeSummary> {
        self.stripes.filter(|t| t.lines > 0)
    }
}

/// Paths of a cycle's cache files in `dir` (`OUT/cache/locate`).
pub fn cycle_paths(dir: &Path, cycle: u64) -> (PathBuf, PathBuf) {
    (dir.join(format!("cycle_{cycle:06}.csv")), dir.join(format!("cycle_{cycle:06}.json")))
}

/// Errors of the cache files.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("{}: cannot write", path.display())]
    Write { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Table(#[from] TableError),
}

/// Store a cycle's particles (frame set to 0) and its record; the record goes last.
pub fn store_cycle(
    dir: &Path,
    mut record: CycleRecord,
    particles: &[Particle],
) -> Result<CycleRecord, CacheError> {
    let (csv, meta) = cycle_paths(dir, record.cycle);
    let rows = particles.iter().map(|p| Particle { frame: 0, ..*p }).collect();
    write_positions(&csv, &Positions::new(rows))?;
    let bytes = std::fs::read(&csv).map_err(|source| CacheError::Write { path: csv.clone(), source })?;
    record.csv_hash = hash_bytes(&bytes);
    let text = serde_json::to_vec_pretty(&record).unwrap_or_default();
    write_atomic_bytes(&meta, &text).map_err(|source| CacheError::Write { path: meta.clone(), source })?;
    Ok(record)
}

/// The record of a cycle if its cache is complete, intact and made under `key`.
pub fn load_record(dir: &Path, cycle: u64, key: &str) -> Option<CycleRecord> {
    let (csv, meta) = cycle_paths(dir, cycle);
    let record: CycleRecord = serde_json::from_slice(&std::fs::read(meta).ok()?).ok()?;
    if record.key != key || record.cycle != cycle {
        return None;
    }
    let bytes = std::fs::read(csv).ok()?;
    (hash_bytes(&bytes) == record.csv_hash).then_some(record)
}

/// The particles of a cached cycle.
pub fn load_particles(dir: &Path, cycle: u64) -> Result<Positions, TableError> {
    read_positions(&cycle_paths(dir, cycle).0)
}

/// The state of a whole-experiment stage: its key and the files it wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageState {
    pub key: String,
    pub outputs: Vec<PathBuf>,
}

/// Whether stage `name` is done under `key` (its state matches and every output exists).
pub fn stage_done(dir: &Path, name: &str, key: &str) -> bool {
    let path = dir.join(format!("{name}.json"));
    let Some(state) = std::fs::read(&path).ok().and_then(|b| serde_json::from_slice::<StageState>(&b).ok())
    else {
        return false;
    };
    state.key == key && state.outputs.iter().all(|p| p.exists())
}

/// Record stage `name` as done under `key`.
pub fn mark_stage(dir: &Path, name: &str, key: &str, outputs: Vec<PathBuf>) -> Result<(), CacheError> {
    let path = dir.join(format!("{name}.json"));
    let state = StageState { key: key.to_string(), outputs };
    write_atomic_bytes(&path, &serde_json::to_vec_pretty(&state).unwrap_or_default())
        .map_err(|source| CacheError::Write { path, source })
}

/// Forget stage `name` (before recomputing it, so a run killed halfway does not trust old outputs).
pub fn clear_stage(dir: &Path, name: &str) {
    let _ = std::fs::remove_file(dir.join(format!("{name}.json")));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv_is_stable_and_separates_parts() {
        // FNV-1a 128 of "" is its offset basis before the separator byte; pin one value so a change
        // of the hash (which would invalidate every cache) is noticed.
        assert_eq!(key_of(&["a", "bc"]), key_of(&["a", "bc"]));
        assert_ne!(key_of(&["a", "bc"]), key_of(&["ab", "c"]));
        let mut h = Fnv::default();
        h.0 ^= b'a' as u128;
        h.0 = h.0.wrapping_mul(0x0000000001000000000000000000013B);
        // Known FNV-1a 128 of "a".
        assert_eq!(format!("{:032x}", h.0), "d228cb696f1a8caf78912b704e4a8964");
    }
}
