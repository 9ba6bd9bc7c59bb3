//! The GPU backend on wgpu.
//!
//! Layout of this module:
//! - [`context`]: [`GpuContext`], the device and queue d2reg works on (borrowed from a host
//!   application with [`GpuContext::from_device`], or created with
//!   [`GpuContext::new_headless`]), the adapter report and the cache of compiled pipelines.
//! - [`backend`]: [`GpuBackend`], the registration stages (field build, linearize, residual
//!   norms, batched hypotheses) implementing [`crate::backend::Backend`]; its module docs hold the
//!   stage table (shader and CPU twin).
//! - [`buffers`]: upload, zeroed storage, read-back and chunking helpers. Every allocation runs
//!   inside an out-of-memory error scope, so a failed allocation is a [`GpuError`], not a panic.
//! - [`shaders`]: the WGSL sources in `shaders/` and how they are put together into modules
//!   (`tests/gpu_shaders.rs` validates each with naga; `tests/gpu_layout.rs` checks every shared
//!   struct's size and offsets against naga's layout).
//! - [`reduce`]: column sums of a row-major `f32` matrix (`shaders/reduce.wgsl`), the
//!   second-level reduction of per-workgroup partial sums; the host finishes the sums in `f64`.
//!
//! # Example
//! ```no_run
//! use d2reg::gpu::{GpuBackend, GpuContext};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! # let (source, target) = (d2reg::PointCloud::new(Default::default(), vec![glam::Vec3::ZERO])?,
//! #     d2reg::PointCloud::new(Default::default(), vec![glam::Vec3::ZERO])?);
//! // Headless, or `GpuContext::from_device(&device, &queue, None)` on an app's own device.
//! let ctx = GpuContext::new_headless()?;
//! println!("{:?}", ctx.adapter_report());
//! let mut backend = GpuBackend::new(ctx);
//! let opts = d2reg::RegistrationOptions::default().metric(d2reg::Metric::Point);
//! let result = d2reg::register_with(&mut backend, &source, &target, &opts)?;
//! # Ok(()) }
//! ```
//!
//! WGSL has no float atomics, so every sum is reduced in workgroup memory (or with subgroup
//! operations where the adapter offers them) into one partial per workgroup, and the partials are
//! added on the host in `f64`.

pub mod backend;
pub mod buffers;
pub mod context;
pub mod reduce;
pub mod shaders;
#[doc(hidden)]
pub mod testing;

pub use backend::GpuBackend;
pub use context::{is_hardware, AdapterReport, GpuContext, SkippedAdapter};
pub use reduce::column_sums;

use thiserror::Error;

/// GPU failures.
///
/// Validation errors from wgpu are caught with error scopes around pipeline creation and every
/// dispatch, and carry the name of the shader (or operation) that caused them.
#[derive(Debug, Error)]
pub enum GpuError {
    /// No usable adapter; the message lists every adapter found and why it was skipped.
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
    /// The adapter refused to create a device.
    #[error("requesting a device failed: {0}")]
    RequestDevice(String),
    /// The device lacks a limit or feature that d2reg's shaders need.
    #[error("the GPU device is unsupported: {0}")]
    Unsupported(String),
    /// A buffer (or other allocation) did not fit in GPU memory: wgpu's out-of-memory error
    /// scope caught an error around the allocation or submission.
    #[error("out of GPU memory in {what}{}", byte_note(*.bytes))]
    OutOfMemory {
        /// What was being allocated (a buffer's label) or submitted (a shader's name).
        what: String,
        /// How many bytes were asked for (0 for a submission).
        bytes: u64,
    },
    /// The device was lost (driver reset, device destroyed, ...).
    #[error("GPU device lost: {0}")]
    DeviceLost(String),
    /// wgpu reported a validation error; `shader` names the shader or operation.
    #[error("GPU validation error in {shader}: {message}")]
    Validation {
        /// The shader (or operation) whose pipeline creation or dispatch failed.
        shader: String,
        /// wgpu's description of the error.
        message: String,
    },
    /// wgpu reported an internal error (driver or system limit).
    #[error("GPU internal error in {what}: {message}")]
    Internal {
        /// The operation that failed.
        what: String,
        /// wgpu's description of the error.
        message: String,
    },
    /// Mapping a buffer for read-back, or waiting for the device, failed.
    #[error("GPU buffer mapping failed: {0}")]
    Map(String),
    /// A buffer would exceed the device's limits.
    #[error("{what} needs {bytes} bytes, more than the device's limit of {limit} bytes")]
    TooLarge {
        /// What the buffer holds.
        what: String,
        /// Bytes needed.
        bytes: u64,
        /// The limit in force (`max_storage_buffer_binding_size` or `max_buffer_size`).
        limit: u64,
    },
    /// An argument is unusable (empty input, mismatched lengths, ...).
    #[error("invalid GPU input: {0}")]
    InvalidInput(String),
}

fn byte_note(bytes: u64) -> String {
    if bytes == 0 {
        String::new()
    } else {
        format!(" ({bytes} bytes)")
    }
}
