//! Errors of the data layer. Every message is one line that names the file, the key and
//! what was expected, so a user can fix the input without reading our code.

use std::path::{Path, PathBuf};

/// Anything that goes wrong while reading, validating or writing a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be opened or read at the OS level (missing, permissions, I/O).
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    /// The file exists but is not an HDF5 file, or its HDF5 structure is damaged (truncated).
    #[error("{}: not a readable HDF5 file ({reason})", path.display())]
    NotHdf5 { path: PathBuf, reason: String },
    /// The file is HDF5 but not laid out as a robomimic dataset; `key` is the HDF5 path.
    #[error("{}: {key}: {message}", path.display())]
    Layout {
        path: PathBuf,
        key: String,
        message: String,
    },
    /// A value inside a dataset is invalid (NaN, infinite), with where it is.
    #[error("{}: {key}: {message}", path.display())]
    Value {
        path: PathBuf,
        key: String,
        message: String,
    },
    /// The HDF5 library failed on an operation that should have worked.
    #[error("{}: {key}: HDF5 error: {message}", path.display())]
    Hdf5 {
        path: PathBuf,
        key: String,
        message: String,
    },
    /// A caller asked for something the data cannot give (an index out of range, a bad
    /// configuration value).
    #[error("{0}")]
    Invalid(String),
    /// A long job was interrupted (Ctrl-C); nothing partial was left behind.
    #[error("interrupted; no partial output was kept")]
    Interrupted,
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;

impl DataError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            err: source,
        }
    }

    pub(crate) fn layout(path: &Path, key: impl Into<String>, message: impl Into<String>) -> Self {
        DataError::Layout {
            path: path.to_path_buf(),
            key: key.into(),
            message: message.into(),
        }
    }

    pub(crate) fn value(path: &Path, key: impl Into<String>, message: impl Into<String>) -> Self {
        DataError::Value {
            path: path.to_path_buf(),
            key: key.into(),
            message: message.into(),
        }
    }

    pub(crate) fn hdf5(path: &Path, key: impl Into<String>, err: impl std::fmt::Display) -> Self {
        DataError::Hdf5 {
            path: path.to_path_buf(),
            key: key.into(),
            message: one_line(&err.to_string()),
        }
    }
}

/// HDF5 error stacks span several lines; keep the first, most specific one.
fn one_line(message: &str) -> String {
    message
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("unknown error")
        .to_string()
}
