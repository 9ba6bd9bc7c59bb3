//! The GPU backend on wgpu (the `gpu` feature, on by default; without it only [`GpuError`]
//! and [`AdapterReport`] are here, and asking for the GPU is [`GpuError::NotBuilt`]).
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

// Everything that talks to wgpu is behind the `gpu` feature (on by default); the error and
// the adapter report are plain types and always present.
#[cfg(feature = "gpu")]
pub mod backend;
#[cfg(feature = "gpu")]
pub mod buffers;
#[cfg(feature = "gpu")]
pub mod context;
#[cfg(feature = "gpu")]
mod device_nodes;
#[cfg(feature = "gpu")]
pub mod reduce;
mod report;
#[cfg(feature = "gpu")]
pub mod shaders;
#[cfg(feature = "gpu")]
#[doc(hidden)]
pub mod testing;

#[cfg(feature = "gpu")]
pub use backend::GpuBackend;
#[cfg(feature = "gpu")]
pub use context::{is_hardware, GpuContext};
#[cfg(feature = "gpu")]
pub use device_nodes::linux_gpu_device_node;
#[cfg(feature = "gpu")]
pub use reduce::column_sums;
pub use report::{AdapterReport, GpuError, SkippedAdapter};
