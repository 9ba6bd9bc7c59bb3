//! The crate-wide error type. Each area has its own error enum (reading files, the GPU), and
//! [`Error`](enum@Error) wraps them so that one `?` works across areas.
//!
//! That makes `error` and each area (`io`, `gpu`, `fit`, ...) name each other, a cycle kept by
//! design: the area's own error enum has no arrow back to this module, only the functions
//! that return [`Error`](enum@Error) do.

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
    /// The GPU backend failed (no adapter, out of memory, device lost, validation), or was asked
    /// for in a build without the `gpu` feature.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    /// A curve or surface fit cannot start or go on (see [`crate::fit::FitError`]).
    #[error(transparent)]
    Fit(#[from] crate::fit::FitError),
    /// A quadratic programme is malformed or infeasible (see [`crate::qp::QpError`]).
    #[error(transparent)]
    Qp(#[from] crate::qp::QpError),
    /// An argument or input cloud is unusable; the message names it and its value.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// A voxel grid would not fit in memory.
    #[error(
        "voxel grid of {}x{}x{} cells at voxel size {voxel} would need {} (limit {})",
        dims[0], dims[1], dims[2], human_bytes(*bytes), human_bytes(*limit)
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
    /// Multi-camera pose estimation: a bad observation or truth file, cameras that are not
    /// linked, an option out of range.
    #[error(transparent)]
    Cameras(#[from] crate::cameras::CamerasError),
    /// The registration benchmark's files: a malformed `gt.log` line, a missing fragment, a
    /// directory not in the benchmark's layout.
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    /// The geometry does not determine the answer (too few points, collinear points, ...).
    #[error("degenerate input: {0}")]
    Degenerate(String),
}

impl Error {
    /// The error with `what` (the argument or file the value came from) before its message, for
    /// [`Error::InvalidInput`] and [`Error::Degenerate`]: `"invalid input: --init m.txt: the
    /// last row is ..."`. Other variants already name their file, device or option and are
    /// returned as they are.
    pub fn context(self, what: impl std::fmt::Display) -> Self {
        match self {
            Error::InvalidInput(m) => Error::InvalidInput(format!("{what}: {m}")),
            Error::Degenerate(m) => Error::Degenerate(format!("{what}: {m}")),
            e => e,
        }
    }

    /// The message without the `"invalid input: "` or `"degenerate input: "` that
    /// [`Display`](std::fmt::Display) puts before it (every other variant as displayed), for a
    /// caller that puts it into an error of its own.
    pub fn message(&self) -> String {
        match self {
            Error::InvalidInput(m) | Error::Degenerate(m) => m.clone(),
            e => e.to_string(),
        }
    }
}

/// Shorthand for `Result<T, d2reg::Error>`.
pub type Result<T> = std::result::Result<T, Error>;

/// `bytes` as a count and, from a KiB up, in binary units: "3221225472 bytes (3.0 GiB)"; the
/// largest value (a size that overflowed) as "more than 16 EiB".
fn human_bytes(bytes: u64) -> String {
    if bytes == u64::MAX {
        return "more than 16 EiB".into();
    }
    let units = ["KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut v = bytes as f64;
    let mut unit = None;
    for u in units {
        if v < 1024.0 {
            break;
        }
        v /= 1024.0;
        unit = Some(u);
    }
    match unit {
        Some(u) => format!("{bytes} bytes ({v:.1} {u})"),
        None => format!("{bytes} bytes"),
    }
}

/// `v` widened to f64 as it reads in decimal (`0.001f32` becomes `0.001`, not
/// `0.0010000000474974513`), for messages that print an f32 setting as f64.
pub(crate) fn f32_as_f64(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(v as f64)
}
