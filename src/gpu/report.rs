//! The GPU's error and adapter report: plain types, compiled with or without the `gpu`
//! feature, so that [`crate::Error`] and [`crate::BackendReport`] are the same in every build.

use serde::Serialize;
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
    /// The GPU was asked for (`BackendChoice::Gpu`, a GPU likelihood) but this build of d2reg
    /// has no GPU backend: it was compiled without its `gpu` feature.
    #[error(
        "the GPU backend is not available: d2reg was built without its `gpu` feature \
         (enable it, or choose the CPU backend)"
    )]
    NotBuilt,
}

fn byte_note(bytes: u64) -> String {
    if bytes == 0 {
        String::new()
    } else {
        format!(" ({bytes} bytes)")
    }
}

/// An adapter that [`GpuContext::new_headless`](crate::gpu::GpuContext::new_headless) did not
/// use, and why.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct SkippedAdapter {
    /// The adapter's name.
    pub name: String,
    /// The wgpu backend it was found on (`Vulkan`, `Metal`, `Dx12`).
    pub backend: String,
    /// Why it was not used.
    pub reason: String,
}

/// Which adapter a [`GpuContext`](crate::gpu::GpuContext) runs on. Serializable, so the CLI and
/// registration results can report it.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct AdapterReport {
    /// Adapter name (`llvmpipe (LLVM 15.0.6, 256 bits)` for lavapipe).
    pub name: String,
    /// Driver name, if the backend reports one.
    pub driver: String,
    /// Driver version and details, if the backend reports them.
    pub driver_info: String,
    /// The wgpu backend (`Vulkan`, `Metal`, `Dx12`).
    pub backend: String,
    /// Device type: `DiscreteGpu`, `IntegratedGpu`, `VirtualGpu`, `Cpu` or `Other`.
    pub device_type: String,
    /// Whether subgroup operations are enabled on the device (faster reductions).
    pub subgroups: bool,
    /// True when the context wraps a host application's device
    /// ([`GpuContext::from_device`](crate::gpu::GpuContext::from_device)).
    pub host_device: bool,
    /// Adapters found but not used, with the reason (empty for a host device).
    pub skipped: Vec<SkippedAdapter>,
}
