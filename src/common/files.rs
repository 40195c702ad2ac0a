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
    {
        let mut f = std::fs::File::create(&tmp).map_err(at(&tmp))?;
        f.write_all(bytes).map_err(at(&tmp))?;
        f.sync_all().map_err(at(&tmp))?;
    }
    std::fs::rename(&tmp, path).map_err(at(path))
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
