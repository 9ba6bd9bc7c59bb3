//! Errors of the multi-camera pose estimation: each names the file, line, field and value, or
//! the cameras involved.

use thiserror::Error;

/// Every error of [`crate::cameras`].
#[derive(Debug, Error)]
pub enum CamerasError {
    /// A file could not be read or written.
    #[error("{file}: {message}")]
    Io {
        /// The file.
        file: String,
        /// What failed.
        message: String,
    },
    /// A line of an observation file is malformed (wrong header, field count, a field that is
    /// not a number).
    #[error("{file}:{line}: {problem}")]
    Parse {
        /// The file (`<observations>` for data given in memory).
        file: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong, naming the field and its value.
        problem: String,
    },
    /// A depth that is NaN, infinite, zero or negative.
    #[error(
        "{file}:{line}: field depth = {value}: a depth must be a finite positive range in metres"
    )]
    BadDepth {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// The value as written.
        value: String,
    },
    /// An image coordinate that is NaN or infinite.
    #[error("{file}:{line}: field {field} = {value}: image coordinates must be finite")]
    BadCoordinate {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// `x` or `y`.
        field: &'static str,
        /// The value as written.
        value: String,
    },
    /// A step smaller than the one on the line before.
    #[error("{file}:{line}: step {step} comes after step {previous}: steps must not decrease")]
    StepsOutOfOrder {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// The step on this line.
        step: u64,
        /// The step on the line before.
        previous: u64,
    },
    /// The same camera twice at one step.
    #[error("{file}:{line}: camera {camera} already has an observation at step {step}")]
    DuplicateObservation {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// The camera.
        camera: usize,
        /// The step.
        step: u64,
    },
    /// A camera id outside the cameras known (from the truth file, or past the limit).
    #[error("{file}:{line}: camera {camera} is unknown: {why}")]
    UnknownCamera {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// The id as read.
        camera: usize,
        /// The cameras that are known.
        why: String,
    },
    /// A camera that never sees the object (ids run from 0 to the largest one seen).
    #[error("camera {camera} has no observations (cameras are numbered 0 to {last}, each must see the object at least once)")]
    NoObservations {
        /// The camera.
        camera: usize,
        /// The largest camera id.
        last: usize,
    },
    /// Fewer than two cameras, or no step at all.
    #[error("{0}")]
    TooFewCameras(String),
    /// Two cameras that never see the object at the same step, and no chain of cameras with
    /// common observations connects them.
    #[error("cameras {a} and {b} never see the object at the same step, and no chain of cameras that do connects them: their relative pose is undetermined")]
    NotConnected {
        /// A camera connected to camera 0.
        a: usize,
        /// A camera not connected to it.
        b: usize,
    },
    /// The only link of a camera to the others has fewer than 3 common observations.
    #[error("cameras {i} and {j} see the object together at only {count} step(s); a relative pose needs at least 3, and no other chain of cameras connects them")]
    TooFewCommon {
        /// One camera.
        i: usize,
        /// The other.
        j: usize,
        /// Their common observations.
        count: usize,
    },
    /// A truth file that does not hold what `d2reg cameras simulate` writes.
    #[error("{file}: {problem}")]
    Truth {
        /// The file.
        file: String,
        /// What is wrong.
        problem: String,
    },
    /// The GPU likelihood stage failed (out of memory, device lost, validation).
    #[error("the particle filter's GPU likelihood stage: {0}")]
    Gpu(#[from] crate::gpu::GpuError),
    /// An option out of range (particles, noise, steps), naming it and its value.
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
}
