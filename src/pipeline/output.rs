//! The output folder: who owns it (the manifest), the claim of a run on it (checked, locked, checked
//! again, manifest written) and the sweep of temporaries a killed run left.

use super::*;
use cache::hash_bytes;

/// The manifest: who owns an output folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub name: String,
    pub input: String,
    pub identity: String,
    pub rims_version: String,
    /// What the experiment's first cycle holds (absent for a demo and in manifests from before).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_cycle: Option<Fingerprint>,
    /// The identity an older rims gave the same run (from the input folder's absolute path), so an
    /// output folder it made is still recognised.
    #[serde(skip)]
    pub path_identity: Option<String>,
}

/// A cycle's stack by what it holds, not where it lies: its number, the file's name and size and
/// a hash of 16 blocks of 4 KiB spread through it (for a folder of slices, through its first
/// slice) — the head alone is often the background of the first slice in every scan.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fingerprint {
    pub cycle: u64,
    pub file: String,
    pub bytes: u64,
    pub head: String,
}

const BLOCKS: u64 = 16;
const BLOCK_BYTES: u64 = 4 << 10;

/// The fingerprint of one cycle's stack.
pub fn fingerprint(c: &CyclePath) -> std::io::Result<Fingerprint> {
    use std::io::{Read, Seek, SeekFrom};
    let file = match c.kind {
        crate::io::experiment::CycleKind::File => c.path.clone(),
        crate::io::experiment::CycleKind::Folder => crate::io::stack::slice_files(&c.path)
            .map_err(std::io::Error::other)?
            .into_iter()
            .next()
            .ok_or_else(|| std::io::Error::other("no slices"))?,
    };
    let mut f = std::fs::File::open(&file)?;
    let bytes = f.metadata()?.len();
    let mut sample = Vec::new();
    for k in 0..BLOCKS {
        f.seek(SeekFrom::Start(bytes.saturating_sub(BLOCK_BYTES) * k / (BLOCKS - 1)))?;
        (&mut f).take(BLOCK_BYTES).read_to_end(&mut sample)?;
    }
    Ok(Fingerprint {
        cycle: c.cycle,
        file: c.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        bytes,
        head: hash_bytes(&sample),
    })
}

pub(super) const MANIFEST_FORMAT: &str = "rims pipeline output 1";

/// The manifest of `p` on all the cycles of its input folder (none for a demo): the name and what the
/// first readable cycle holds define the identity, so a moved or renamed project folder is still the same
/// experiment, and a different experiment under the same name is not. Settings may change between
/// runs; that recomputes stages but is still the same experiment.
pub fn manifest(p: &Pipeline, cycles: Option<&[CyclePath]>) -> Result<Manifest, PipelineError> {
    let (input, first, path_identity) = match (&p.source, cycles.filter(|c| !c.is_empty())) {
        (Source::Folder { folder, .. }, Some(cycles)) => {
            let abs = std::fs::canonicalize(folder).unwrap_or_else(|_| folder.clone());
            let old = key_of(&[&p.raw.name, &format!("folder {}", abs.display())]);
            // The first cycle that can be read (a bad one is the locate stage's to report).
            let fp = cycles.iter().find_map(|c| fingerprint(c).ok());
            (format!("folder {}", folder.display()), fp, Some(old))
        }
        _ => ("demo (rendered on the fly)".to_string(), None, None),
    };
    let content = first.as_ref().map_or_else(|| input.clone(), json);
    Ok(Manifest {
        format: MANIFEST_FORMAT.into(),
        name: p.raw.name.clone(),
        identity: key_of(&[&p.raw.name, &content]),
        input,
        rims_version: VERSION.into(),
        first_cycle: first,
        path_identity,
    })
}

/// Whether a manifest found in a folder is the run `m` on `cycles`: the same identity, the same
/// name with the found first cycle still among ours and holding the same (a changed cycle range),
/// or an older rims's path identity.
pub(super) fn same_experiment(found: &Manifest, m: &Manifest, cycles: Option<&[CyclePath]>) -> bool {
    if found.identity == m.identity || m.path_identity.as_ref() == Some(&found.identity) {
        return true;
    }
    let (Some(theirs), Some(cycles)) = (&found.first_cycle, cycles) else { return false };
    found.name == m.name
        && cycles
            .iter()
            .find(|c| c.cycle == theirs.cycle)
            .and_then(|c| fingerprint(c).ok())
            .is_some_and(|ours| &ours == theirs)
}

/// Check that `dir` is new, empty, or ours, writing nothing.
pub(super) fn check_output(
    dir: &Path,
    m: &Manifest,
    cycles: Option<&[CyclePath]>,
    force: bool,
) -> Result<(), PipelineError> {
    let path = dir.join("manifest.json");
    match std::fs::read(&path) {
        Ok(bytes) => {
            let found: Option<Manifest> = serde_json::from_slice(&bytes).ok();
            let same = found.as_ref().is_some_and(|f| same_experiment(f, m, cycles));
            if !same && !force {
                let found = found
                    .map_or("unreadable manifest".to_string(), |f| format!("{:?} on {}", f.name, f.input));
                return Err(PipelineError::Foreign {
                    dir: dir.to_path_buf(),
                    found,
                    expected: format!("{:?} on {}", m.name, m.input),
                });
            }
        }
        Err(_) => {
            // Hidden entries are ignored: a concurrent shard's manifest being written is one.
            let non_empty = std::fs::read_dir(dir)
                .map(|d| d.flatten().any(|e| !e.file_name().to_string_lossy().starts_with('.')))
                .unwrap_or(false);
            if non_empty && !force {
                return Err(PipelineError::NotOutputFolder { dir: dir.to_path_buf() });
            }
        }
    }
    Ok(())
}

/// Claim `dir` for `m`: checked, locked for this run (see [`lock_output`]), checked again under the
/// lock (another pipeline may have claimed it in between), then the manifest (re)written.
pub(super) fn claim_output(
    dir: &Path,
    m: &Manifest,
    cycles: Option<&[CyclePath]>,
    force: bool,
    shared: bool,
) -> Result<std::fs::File, PipelineError> {
    check_output(dir, m, cycles, force)?;
    let lock = lock_output(dir, shared)?;
    check_output(dir, m, cycles, force)?;
    let path = dir.join("manifest.json");
    let text = serde_json::to_vec_pretty(m).unwrap_or_default();
    write_atomic_bytes(&path, &text).map_err(write_err(&path))?;
    Ok(lock)
}

/// Hold the output folder for this run: an exclusive lock for a whole run, a shared one for a shard
/// (the shards of one job array write into one folder together, a whole run never beside them).
/// The lock file says who holds it; the lock goes with the process, however it ends.
pub(super) fn lock_output(dir: &Path, shared: bool) -> Result<std::fs::File, PipelineError> {
    std::fs::create_dir_all(dir).map_err(write_err(dir))?;
    let path = dir.join(".lock");
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(write_err(&path))?;
    let taken = if shared { file.try_lock_shared() } else { file.try_lock() };
    match taken {
        Ok(()) => {
            let me = format!(
                "rims run{}, process {}, started {} s after the epoch",
                if shared { " shard" } else { "" },
                std::process::id(),
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
            );
            // Shards share the file: the last one's note is kept.
            let _ = file.set_len(0);
            let _ = std::io::Write::write_all(&mut &file, me.as_bytes());
            Ok(file)
        }
        Err(std::fs::TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path).ok().filter(|t| !t.trim().is_empty());
            Err(PipelineError::Busy {
                dir: dir.to_path_buf(),
                holder: holder.unwrap_or_else(|| "unknown process".into()),
            })
        }
        // Some network file systems (NFS without a lock daemon) refuse locks outright: the folder
        // is then used unprotected, as before locks existed, rather than not at all.
        Err(std::fs::TryLockError::Error(_)) => Ok(file),
    }
}

/// Remove the temporary files (`.NAME.tmp-PID`, see `io::atomic`) a killed run left in the output
/// folder's own sub-folders. Only for a whole run: shards of a job array may be writing theirs.
pub(super) fn sweep_temporaries(out: &Path) {
    let own = format!(".tmp-{}", std::process::id());
    for dir in ["", "stats", "figures", "cache/locate", "cache/stages", "demo", "demo/scans"] {
        let Ok(entries) = std::fs::read_dir(out.join(dir)) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.contains(".tmp-") && !name.ends_with(&own) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}
