//! Atomic file replacement: the one writer of every file a crash or a second writer
//! must not tear (motor and camera calibrations, coverage plans).
//!
//! The new contents go to a temporary file beside the target, created exclusively
//! (`O_EXCL`) under a name no other writer uses (process id and a per-process
//! sequence number), then fsync, rename over the target, fsync the directory. A
//! crash at any point leaves the old file or the new one; two writers racing on the
//! same target each rename a complete file of their own (the last rename wins) instead
//! of interleaving their bytes in one shared temporary file.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Temporary names tried before giving up when earlier ones exist (a writer killed
/// before it could clean up, in an earlier process that had the same id).
const TEMP_ATTEMPTS: u64 = 64;

/// Sequence number of this process's temporary files (unique per process; the process
/// id makes them unique across processes).
static TEMP_SEQ: AtomicU64 = AtomicU64::new(0);

/// Which step of [`write_atomic`] failed, and why. The target is untouched.
#[derive(Debug, thiserror::Error)]
#[error("{step}: {source}")]
pub struct AtomicWriteError {
    /// "create temp file", "write temp file", "rename" or "sync directory".
    pub step: &'static str,
    /// The operating system's error.
    #[source]
    pub source: std::io::Error,
}

fn failed(step: &'static str) -> impl FnOnce(std::io::Error) -> AtomicWriteError {
    move |source| AtomicWriteError { step, source }
}

/// The hidden prefix and suffix of `path`'s temporary files: `.NAME.` and `.tmp`.
fn temp_affixes(path: &Path) -> (String, &'static str) {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "file".into());
    (format!(".{name}."), ".tmp")
}

/// Temporary files of `path` left in its directory (by a writer that was killed, or
/// one still writing): `.NAME.<pid>.<seq>.tmp`.
pub fn temp_files(path: &Path) -> Vec<PathBuf> {
    let (prefix, suffix) = temp_affixes(path);
    let dir = parent_dir(path);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut out: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .filter(|e| {
            let n = e.file_name();
            let n = n.to_string_lossy();
            n.starts_with(&prefix) && n.ends_with(suffix)
        })
        .map(|e| e.path())
        .collect();
    out.sort();
    out
}

/// The directory `path` lives in (`.` for a bare file name).
fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Create a fresh temporary file beside `path`.
fn create_temp(path: &Path) -> Result<(PathBuf, std::fs::File), AtomicWriteError> {
    let (prefix, suffix) = temp_affixes(path);
    let pid = std::process::id();
    let mut last = None;
    for _ in 0..TEMP_ATTEMPTS {
        let seq = TEMP_SEQ.fetch_add(1, Ordering::Relaxed);
        let tmp = path.with_file_name(format!("{prefix}{pid}.{seq}{suffix}"));
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
        {
            Ok(f) => return Ok((tmp, f)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last = Some(e),
            Err(e) => return Err(failed("create temp file")(e)),
        }
    }
    Err(failed("create temp file")(last.unwrap_or_else(|| {
        std::io::Error::other("no free temporary name")
    })))
}

/// Replace `path` with `bytes` atomically (see the module comment). On error the
/// target is unchanged and the temporary file is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), AtomicWriteError> {
    let (tmp, mut file) = create_temp(path)?;
    let written = file
        .write_all(bytes)
        .and_then(|_| file.sync_all())
        .map_err(failed("write temp file"));
    drop(file);
    let renamed = written.and_then(|_| std::fs::rename(&tmp, path).map_err(failed("rename")));
    if let Err(e) = renamed {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::File::open(parent_dir(path))
        .and_then(|d| d.sync_all())
        .map_err(failed("sync directory"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("motors.toml");
        std::fs::write(&path, "old").unwrap();
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new");
        assert!(temp_files(&path).is_empty());
    }

    #[test]
    fn concurrent_writers_never_tear_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("camera.toml");
        // Each writer's contents are one repeated byte, long enough that interleaved
        // writes into a shared temporary file would mix them.
        let texts: Vec<Vec<u8>> = (0..4u8).map(|i| vec![b'a' + i; 1 << 16]).collect();
        std::thread::scope(|s| {
            for t in &texts {
                let path = &path;
                s.spawn(move || {
                    for _ in 0..20 {
                        write_atomic(path, t).unwrap();
                    }
                });
            }
        });
        let got = std::fs::read(&path).unwrap();
        assert!(texts.contains(&got), "torn file of {} bytes", got.len());
        assert!(temp_files(&path).is_empty());
    }

    #[test]
    fn a_stale_temporary_is_skipped_not_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("plan.csv");
        // What a killed writer of this process id would have left at the next names
        // (enough of them that other tests bumping the sequence meanwhile still land
        // this write on one).
        const STALE: u64 = TEMP_ATTEMPTS / 2;
        let pid = std::process::id();
        let next = TEMP_SEQ.load(Ordering::Relaxed);
        let stale: Vec<PathBuf> = (next..next + STALE)
            .map(|seq| dir.path().join(format!(".plan.csv.{pid}.{seq}.tmp")))
            .collect();
        for s in &stale {
            std::fs::write(s, "stale").unwrap();
        }
        write_atomic(&path, b"x,y\n").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "x,y\n");
        for s in &stale {
            assert_eq!(std::fs::read_to_string(s).unwrap(), "stale");
        }
        let mut stale = stale;
        stale.sort();
        assert_eq!(temp_files(&path), stale);
    }

    #[test]
    fn a_failed_create_names_the_step_and_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        // A target name so long that the temporary's (longer) name is over NAME_MAX.
        let path = dir.path().join("m".repeat(250));
        std::fs::write(&path, "old").unwrap();
        let e = write_atomic(&path, b"new").unwrap_err();
        assert_eq!(e.step, "create temp file");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "old");
    }
}
