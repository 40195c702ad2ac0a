//! Atomic writes, file hashes and the project's own files.

use sha2::{Digest, Sha256};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// An I/O error and the file it happened to.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
pub struct PathError {
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

/// Tags an I/O error with its file.
pub fn at(path: &Path) -> impl FnOnce(std::io::Error) -> PathError + '_ {
    move |source| PathError {
        path: path.to_path_buf(),
        source,
    }
}

/// The entries of `dir` whose names end in `suffix`, sorted (directory order is not portable).
pub fn files_in(dir: &Path, suffix: &str) -> std::io::Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|f| {
            f.file_name()
                .is_some_and(|n| n.to_string_lossy().ends_with(suffix))
        })
        .collect();
    out.sort();
    Ok(out)
}

/// Writes `bytes` to `path` atomically (parent created, temp file synced, then renamed), so a
/// kill never leaves half a file; the error names the path that failed. Every file the harness
/// writes goes through here.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), PathError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(at(dir))?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(at(&tmp))?;
        f.write_all(bytes).map_err(at(&tmp))?;
        f.sync_all().map_err(at(&tmp))?;
        std::fs::rename(&tmp, path).map_err(at(path))
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp); // a full disk must not leave `*.tmp` behind
    }
    written
}

/// The name of the lock file in an output directory.
pub const LOCK_FILE: &str = ".harness.lock";

/// An exclusive lock on an output directory, held until dropped (or the process dies: the OS
/// releases it, so a killed run never leaves a stale lock).
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
}

/// Why an output directory could not be locked.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(transparent)]
    Io(#[from] PathError),
    #[error(
        "{dir} is in use by another harness run ({holder}); wait for it, or choose another --out"
    )]
    Held { dir: PathBuf, holder: String },
}

/// Lock `dir` (created if missing) for this process; the lock file records the holder's pid.
pub fn lock_dir(dir: &Path) -> Result<DirLock, LockError> {
    std::fs::create_dir_all(dir).map_err(at(dir))?;
    let path = dir.join(LOCK_FILE);
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .map_err(at(&path))?;
    // flock(2) rather than File::try_lock, which is newer than our MSRV.
    use std::os::fd::AsRawFd;
    // SAFETY: flock takes the descriptor of a file we hold open, and plain flags.
    let rc = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    let err = std::io::Error::last_os_error();
    match rc {
        0 => {}
        _ if err.kind() == std::io::ErrorKind::WouldBlock => {
            let mut who = String::new();
            let _ = f.read_to_string(&mut who);
            let who = who.trim();
            return Err(LockError::Held {
                dir: dir.to_path_buf(),
                holder: if who.is_empty() {
                    format!("see {}", path.display())
                } else {
                    who.to_string()
                },
            });
        }
        _ => return Err(at(&path)(err).into()),
    }
    f.set_len(0).map_err(at(&path))?;
    writeln!(f, "pid {}", std::process::id()).map_err(at(&path))?;
    Ok(DirLock { _file: f })
}

/// sha256 of a file, hex.
pub fn sha256_file(path: &Path) -> Result<String, PathError> {
    let mut f = std::fs::File::open(path).map_err(at(path))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(at(path))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// A file the project ships (`rel` to the repository root): from the working directory when it
/// is there, else from the source tree this binary was built from, so a fresh clone's
/// `cargo run` and an installed binary both find it.
pub fn project_file(rel: &str) -> Option<PathBuf> {
    let here = PathBuf::from(rel);
    if here.is_file() {
        return Some(here);
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    built.is_file().then_some(built)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_locked_directory_is_refused_naming_the_holder_until_released() {
        let d = tempfile::tempdir().unwrap();
        let held = lock_dir(d.path()).unwrap();
        let e = lock_dir(d.path()).unwrap_err().to_string();
        assert!(
            e.contains("in use by another harness run")
                && e.contains(&format!("pid {}", std::process::id())),
            "{e}"
        );
        drop(held);
        lock_dir(d.path()).unwrap();
    }

    #[test]
    fn a_failed_write_leaves_no_temp_file() {
        let d = tempfile::tempdir().unwrap();
        // The target is a directory: the rename fails after the temp file was written.
        let target = d.path().join("report.json");
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join("x"), b"x").unwrap();
        assert!(write_atomic(&target, b"{}").is_err());
        assert!(!d.path().join("report.json.tmp").exists());
    }
}
