//! One error type for the project's TOML files (suites, frozen prefixes, defence configs):
//! every error names the file, and for bad contents the line, column and key.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}:{column}: key `{key}`: {message}")]
    Invalid {
        path: PathBuf,
        line: usize,
        column: usize,
        key: String,
        message: String,
    },
}

impl ConfigError {
    /// A bad value at `span` of `src` (the file `path`), named by `key` when the caller knows
    /// it (see [`locate`]).
    pub fn invalid(
        path: &Path,
        src: &str,
        span: Option<std::ops::Range<usize>>,
        key: Option<&str>,
        message: impl Into<String>,
    ) -> Self {
        let message = message.into();
        let (line, column, key) = locate(src, span, key, &message);
        Self::Invalid {
            path: path.to_path_buf(),
            line,
            column,
            key,
            message,
        }
    }

    /// Tags an I/O error with its file.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Self + '_ {
        move |source| Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Reads a config file.
pub fn read(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(ConfigError::io(path))
}

/// Where an error in a TOML file sits: 1-based line and column of the span's start (the file's
/// start without a span) and the key, from `key`, else serde's message, else the text at that
/// place, else "?". The suite, frozen-prefix and defence parsers all name errors this way.
pub fn locate(
    src: &str,
    span: Option<std::ops::Range<usize>>,
    key: Option<&str>,
    message: &str,
) -> (usize, usize, String) {
    let at = span.map_or(0, |s| s.start);
    let (line, column) = line_col(src, at);
    let key = key
        .map(str::to_string)
        .or_else(|| missing_field(message))
        .or_else(|| key_at(src, at))
        .unwrap_or_else(|| "?".into());
    (line, column, key)
}

/// The span of the line that sets the top-level `key` (`key = ...`), for errors about a value
/// that serde accepted but a check refused.
pub fn key_span(src: &str, key: &str) -> Option<std::ops::Range<usize>> {
    let mut pos = 0;
    for line in src.split_inclusive('\n') {
        let t = line.trim_start();
        if let Some(rest) = t.strip_prefix(key) {
            if rest.trim_start().starts_with('=') {
                let at = pos + (line.len() - t.len());
                return Some(at..at + key.len());
            }
        }
        if t.starts_with('[') {
            return None; // past the top-level keys
        }
        pos += line.len();
    }
    None
}

/// The key of serde's "missing field `x`" message (its span is the enclosing table).
pub fn missing_field(message: &str) -> Option<String> {
    let rest = message.strip_prefix("missing field `")?;
    rest.split('`').next().map(str::to_string)
}

/// 1-based line and column (in chars) of a byte offset.
pub fn line_col(src: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(src.len());
    let before = &src[..src.floor_char_boundary_compat(offset)];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// The dotted key whose value (or name) sits at `offset`: the enclosing `[table]` header plus
/// the nearest `key =` at or above that line. Best effort: errors from the TOML parser carry a
/// span but not always the key.
pub fn key_at(src: &str, offset: usize) -> Option<String> {
    let offset = src.floor_char_boundary_compat(offset.min(src.len()));
    let mut table = String::new();
    let mut key: Option<String> = None;
    let mut pos = 0;
    for line in src.split_inclusive('\n') {
        if pos > offset {
            break;
        }
        pos += line.len();
        let t = line.trim();
        if t.starts_with('[') {
            table = t
                .trim_start_matches('[')
                .split(']')
                .next()
                .unwrap_or("")
                .trim()
                .to_string();
            key = None;
        } else if let Some((k, _)) = t.split_once('=') {
            let k = k.trim();
            if !k.is_empty() && !k.starts_with('#') && !k.contains(['{', ',', '"', '\'']) {
                key = Some(k.to_string());
            }
        }
    }
    match (table.is_empty(), key) {
        (true, k) => k,
        (false, Some(k)) => Some(format!("{table}.{k}")),
        (false, None) => Some(table),
    }
}

trait FloorCharBoundary {
    fn floor_char_boundary_compat(&self, i: usize) -> usize;
}

impl FloorCharBoundary for str {
    // str::floor_char_boundary is not stable on our MSRV.
    fn floor_char_boundary_compat(&self, mut i: usize) -> usize {
        while i > 0 && !self.is_char_boundary(i) {
            i -= 1;
        }
        i
    }
}
