//! The crate-wide error type. Each area has its own error enum (reading files, the GPU), and
//! [`Error`](enum@Error) wraps them so that one `?` works across areas.

use thiserror::Error;

/// Every error d2reg returns.
#[derive(Debug, Error)]
pub enum Error {
    /// Reading a point cloud or matrix file failed.
    #[error(transparent)]
    Read(#[from] crate::io::ReadError),
    /// Writing a point cloud failed.
    #[error(transparent)]
    Write(#[from] crate::io::WriteError),
    /// The GPU backend failed (no adapter, out of memory, device lost, validation).
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    /// An argument or input cloud is unusable; the message names it and its value.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// A voxel grid would not fit in memory.
    #[error(
        "voxel grid of {}x{}x{} cells at voxel size {voxel} would need {bytes} bytes (limit {limit})",
        dims[0], dims[1], dims[2]
    )]
    GridTooLarge {
        /// Cells along x, y, z.
        dims: [u64; 3],
        /// Voxel size asked for.
        voxel: f64,
        /// Memory the grid would need.
        bytes: u64,
        /// The limit in force.
        limit: u64,
    },
    /// The geometry does not determine the answer (too few points, collinear points, ...).
    #[error("degenerate input: {0}")]
    Degenerate(String),
}

/// Shorthand for `Result<T, d2reg::Error>`.
pub type Result<T> = std::result::Result<T, Error>;
