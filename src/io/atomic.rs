//! Atomic file writes: write to a hidden temporary name in the target's folder, sync, rename.
//!
//! An output that is a symbolic link keeps the link: its target gets the new content. A target
//! that is not a regular file (a FIFO, a socket, a block device) is refused, since the rename would
//! replace it with a regular file; a character device (`/dev/null`) is written to directly, as
//! there is nothing there a crash could leave half-written. Temporaries in flight are registered so an interrupt
//! ([`remove_in_flight_and_exit`], called by the binary's Ctrl-C handler) leaves none behind, and the ones a
//! killed process left beside a file (untouched for ten minutes) are swept the next time that file
//! is written.

use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};

/// The temporary name used while `path` is being written (same folder, so rename is atomic).
pub fn temp_name(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = format!(".{name}.tmp-{}", std::process::id());
    path.with_file_name(tmp)
}

/// Temporaries being written right now, by any thread. Global because the one who needs it is a
/// signal handler, which has no other way in.
static IN_FLIGHT: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

/// Create the temporary and register it under one lock, so an interrupt either sees it or comes
/// before it exists.
fn create_registered(tmp: &Path) -> io::Result<File> {
    let mut v = IN_FLIGHT.lock().unwrap_or_else(PoisonError::into_inner);
    let file = File::create(tmp)?;
    v.push(tmp.to_path_buf());
    Ok(file)
}

fn unregister(tmp: &Path) {
    let mut v = IN_FLIGHT.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(i) = v.iter().position(|p| p == tmp) {
        v.swap_remove(i);
    }
}

/// On an interrupt: remove every temporary still being written, then end the process with `code`
/// (holding the registry, so no new temporary appears in between).
pub fn remove_in_flight_and_exit(code: i32) -> ! {
    let v = IN_FLIGHT.lock().unwrap_or_else(PoisonError::into_inner);
    for tmp in v.iter() {
        let _ = fs::remove_file(tmp);
    }
    std::process::exit(code)
}

/// The file a write to `path` must replace: `path` itself, or the end of its chain of symbolic
/// links (which may not exist yet). Folders and non-regular files are refused.
pub fn resolve_target(path: &Path) -> io::Result<PathBuf> {
    let mut p = path.to_path_buf();
    for _ in 0..40 {
        match fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => {
                let target = fs::read_link(&p)?;
                p = match p.parent() {
                    Some(dir) if target.is_relative() => dir.join(target),
                    _ => target,
                };
            }
            Ok(m) if m.is_file() || is_char_device(&m) => return Ok(p),
            Ok(m) if m.is_dir() => {
                return Err(io::Error::new(io::ErrorKind::IsADirectory, "is a folder, not a file"));
            }
            Ok(_) => {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidInput,
                    "is not a regular file (a FIFO, socket or block device): results are written only to regular files",
                ));
            }
            // Missing, or under a path that is not a folder: the folder check says which.
            Err(e) if matches!(e.kind(), io::ErrorKind::NotFound | io::ErrorKind::NotADirectory) => {
                return Ok(p);
            }
            Err(e) => return Err(e),
        }
    }
    Err(io::Error::new(io::ErrorKind::InvalidInput, "too many levels of symbolic links"))
}

#[cfg(unix)]
fn is_char_device(m: &fs::Metadata) -> bool {
    std::os::unix::fs::FileTypeExt::is_char_device(&m.file_type())
}

#[cfg(not(unix))]
fn is_char_device(_: &fs::Metadata) -> bool {
    false
}

/// `path` (resolved) is a character device, written to directly rather than replaced.
fn is_device(path: &Path) -> bool {
    fs::metadata(path).is_ok_and(|m| is_char_device(&m))
}

/// Whether process `pid` is running, where the system can tell (Linux's /proc).
fn pid_alive(pid: u32) -> Option<bool> {
    let proc = Path::new("/proc");
    proc.is_dir().then(|| proc.join(pid.to_string()).exists())
}

/// Age beyond which a temporary of a process that is not running here counts as left behind.
const STALE_AFTER: std::time::Duration = std::time::Duration::from_secs(600);

/// Remove the temporaries of `path` that processes no longer running left behind (and not touched
/// for [`STALE_AFTER`]).
fn sweep_stale(path: &Path) {
    let (Some(dir), Some(name)) = (path.parent(), path.file_name()) else { return };
    let prefix = format!(".{}.tmp-", name.to_string_lossy());
    let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
    let Ok(entries) = fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let entry = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = entry.strip_prefix(&prefix).and_then(|p| p.parse::<u32>().ok()) else { continue };
        // Only old ones: the folder may be shared with other machines (Slurm shards), whose
        // processes this one cannot see, and a file being written is modified as it grows.
        let old = e.metadata().and_then(|m| m.modified()).ok().and_then(|t| t.elapsed().ok());
        if pid != std::process::id() && pid_alive(pid) == Some(false) && old.is_some_and(|a| a > STALE_AFTER)
        {
            let _ = fs::remove_file(e.path());
        }
    }
}

/// Write `path` through `fill`, atomically: on any error the temporary file is removed and `path`
/// keeps whatever it held before.
pub fn write_atomic<F>(path: &Path, fill: F) -> io::Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> io::Result<()>,
{
    let path = resolve_target(path)?;
    if is_device(&path) {
        let mut w = BufWriter::new(fs::OpenOptions::new().write(true).open(&path)?);
        fill(&mut w)?;
        return w.flush();
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir)?;
    }
    sweep_stale(&path);
    let tmp = temp_name(&path);
    let result = (|| {
        let mut w = BufWriter::new(create_registered(&tmp)?);
        fill(&mut w)?;
        w.flush()?;
        w.get_ref().sync_all()?;
        Ok(())
    })();
    let result = match result.and_then(|()| fs::rename(&tmp, &path)) {
        Ok(()) => Ok(()),
        Err(e) => {
            let _ = fs::remove_file(&tmp);
            Err(e)
        }
    };
    unregister(&tmp);
    result
}

/// Check, before any work, that `path` can be written: it is not a folder, and its folder (or the
/// nearest existing folder above it, where the missing ones would be made) takes a new file. Nothing
/// is left behind.
pub fn check_writable(path: &Path) -> io::Result<()> {
    let path = resolve_target(path)?;
    if is_device(&path) {
        return fs::OpenOptions::new().write(true).open(&path).map(drop);
    }
    check_folder_writable(path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new(".")))
}

/// Check that files can be made in folder `dir` (or, if it does not exist yet, in the nearest
/// existing folder above it). Nothing is left behind.
pub fn check_folder_writable(dir: &Path) -> io::Result<()> {
    let mut dir = dir.to_path_buf();
    while !dir.exists() {
        match dir.parent().filter(|d| !d.as_os_str().is_empty()) {
            Some(up) => dir = up.to_path_buf(),
            None => dir = PathBuf::from("."),
        }
    }
    if !dir.is_dir() {
        return Err(io::Error::new(
            io::ErrorKind::NotADirectory,
            format!("{} is not a folder", dir.display()),
        ));
    }
    let probe = dir.join(format!(".rims-write-probe.tmp-{}", std::process::id()));
    File::create_new(&probe)?;
    fs::remove_file(&probe)
}

/// Write a byte buffer to `path` atomically.
pub fn write_atomic_bytes(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic(path, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_keeps_old_content() {
        let dir = std::env::temp_dir().join(format!("rims-atomic-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("out.txt");
        write_atomic_bytes(&path, b"old").unwrap();
        let err = write_atomic(&path, |w| {
            w.write_all(b"half")?;
            Err(io::Error::other("disk full"))
        });
        assert!(err.is_err());
        assert_eq!(fs::read(&path).unwrap(), b"old");
        assert!(!temp_name(&path).exists());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn links_are_followed_and_fifos_refused() {
        let dir = std::env::temp_dir().join(format!("rims-atomic-links-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(dir.join("real")).unwrap();
        let target = dir.join("real/out.txt");
        write_atomic_bytes(&target, b"old").unwrap();
        let link = dir.join("out.txt");
        std::os::unix::fs::symlink("real/out.txt", &link).unwrap();
        write_atomic_bytes(&link, b"new").unwrap();
        assert!(fs::symlink_metadata(&link).unwrap().file_type().is_symlink(), "the link was replaced");
        assert_eq!(fs::read(&target).unwrap(), b"new");
        // A dangling link makes its target.
        let dangling = dir.join("later.txt");
        std::os::unix::fs::symlink("real/later.txt", &dangling).unwrap();
        write_atomic_bytes(&dangling, b"made").unwrap();
        assert_eq!(fs::read(dir.join("real/later.txt")).unwrap(), b"made");
        // A FIFO is refused, before and at the write, and stays a FIFO.
        let fifo = dir.join("fifo");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        for err in [check_writable(&fifo).unwrap_err(), write_atomic_bytes(&fifo, b"x").unwrap_err()] {
            assert!(err.to_string().contains("not a regular file"), "{err}");
        }
        assert!(!fs::symlink_metadata(&fifo).unwrap().is_file());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn stale_temporaries_of_dead_processes_are_swept() {
        let dir = std::env::temp_dir().join(format!("rims-atomic-stale-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("out.csv");
        // PIDs above the kernel's limit (4194304) are never running; 1 always is.
        let dead = dir.join(".out.csv.tmp-4294967295");
        let alive = dir.join(".out.csv.tmp-1");
        let other = dir.join(".other.csv.tmp-4294967295");
        let fresh = dir.join(".out.csv.tmp-4294967294");
        let hour_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
        for p in [&dead, &alive, &other, &fresh] {
            fs::write(p, b"half").unwrap();
            if p != &fresh {
                fs::File::options().write(true).open(p).unwrap().set_modified(hour_ago).unwrap();
            }
        }
        write_atomic_bytes(&path, b"done").unwrap();
        if pid_alive(1).is_some() {
            assert!(!dead.exists());
        }
        // A fresh one may belong to a process on another machine sharing the folder.
        assert!(alive.exists() && other.exists() && fresh.exists());
        fs::remove_dir_all(&dir).unwrap();
    }
}
