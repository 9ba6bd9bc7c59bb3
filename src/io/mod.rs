//! Reading and writing point clouds: PLY, PCD, XYZ/CSV text, LAS/LAZ, and 4x4 matrix files.
//! (Being written: this stub is replaced by the I/O work.)

use std::path::PathBuf;
use thiserror::Error;

/// Reading a file failed.
#[derive(Debug, Error)]
#[error("{path}: {message}")]
pub struct ReadError {
    /// The file.
    pub path: PathBuf,
    /// What went wrong.
    pub message: String,
}

/// Writing a file failed.
#[derive(Debug, Error)]
#[error("{path}: {message}")]
pub struct WriteError {
    /// The file.
    pub path: PathBuf,
    /// What went wrong.
    pub message: String,
}
