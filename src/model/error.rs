//! Errors of checkpoint loading and model evaluation; each names the file or key at fault.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a VIMA checkpoint: {reason}")]
    NotACheckpoint { path: PathBuf, reason: String },
    #[error("{path} is truncated or damaged: {reason}")]
    Damaged { path: PathBuf, reason: String },
    #[error("checkpoint is missing the key `{0}`")]
    MissingKey(String),
    #[error("checkpoint has unexpected keys: {}", .0.join(", "))]
    UnexpectedKeys(Vec<String>),
    #[error("key `{key}` has shape {found:?}, expected {expected}")]
    WrongShape {
        key: String,
        expected: String,
        found: Vec<usize>,
    },
    #[error("key `{key}` holds {count} non-finite values (NaN or inf)")]
    NonFinite { key: String, count: usize },
    #[error("key `{key}` has unsupported dtype {dtype}")]
    UnsupportedDtype { key: String, dtype: String },
    #[error("bad model config: {0}")]
    Config(String),
    #[error("bad model input: {0}")]
    Input(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, ModelError>;

impl From<crate::common::files::PathError> for ModelError {
    fn from(e: crate::common::files::PathError) -> Self {
        Self::Io {
            path: e.path,
            source: e.source,
        }
    }
}
