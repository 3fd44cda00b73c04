//! The one error type of the crate. Every variant says what was wrong in words a user can act on.

use std::path::PathBuf;

/// Everything that can go wrong in OSIS.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument was out of range or inconsistent (a stride < 3, a negative eps, ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A file could not be opened, read or written.
    #[error("I/O error on {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A weights file is missing pieces, corrupt, of another version, or does not match its config.
    #[error("bad weights: {0}")]
    BadWeights(String),
    /// A model configuration is inconsistent (grid not divisible by 16, no thing class, ...).
    #[error("bad model config: {0}")]
    BadConfig(String),
    /// A sweep was rejected (bad stride, non-increasing timestamp, non-rigid pose, ...).
    #[error("bad sweep: {0}")]
    BadSweep(String),
    /// `segment` was called before any sweep was pushed.
    #[error("no sweep has been pushed yet: call push_sweep before segment")]
    NoSweep,
    /// A data file (point cloud, labels, poses) is malformed.
    #[error("malformed file {}: {msg}", path.display())]
    BadFile { path: PathBuf, msg: String },
    /// A failure inside the tensor library or another bug; not the caller's fault.
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Internal(format!("tensor operation failed: {e}"))
    }
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn bad_file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::BadFile {
            path: path.into(),
            msg: msg.into(),
        }
    }
}

/// Result with the crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
