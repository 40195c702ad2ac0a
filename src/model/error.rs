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
    /// A file of another kind than the one asked for (a demo, a training state).
    #[error("{path} is not a {what}: {reason}")]
    NotA {
        path: PathBuf,
        what: String,
        reason: String,
    },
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
    /// One of the errors above that does not say which file it is about, tagged with it.
    #[error("{path}: {source}")]
    InFile {
        path: PathBuf,
        #[source]
        source: Box<ModelError>,
    },
}

impl ModelError {
    /// The error itself, without the file [`ModelError::InFile`] added.
    pub fn inner(&self) -> &ModelError {
        match self {
            Self::InFile { source, .. } => source,
            other => other,
        }
    }

    /// Name the checkpoint file in an error that does not name one already.
    pub fn in_file(self, path: &std::path::Path) -> Self {
        match self {
            Self::Io { .. }
            | Self::NotACheckpoint { .. }
            | Self::NotA { .. }
            | Self::Damaged { .. } => self,
            Self::InFile { .. } => self,
            other => Self::InFile {
                path: path.to_path_buf(),
                source: Box::new(other),
            },
        }
    }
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
