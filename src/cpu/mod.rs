//! The CPU backend: rayon-parallel twins of the WGSL stages in `shaders/`, one file per stage
//! with the same name (`field_build.rs` ↔ `field_build.wgsl`, `linearize.rs` ↔
//! `linearize.wgsl`).

pub mod backend;
pub mod field_build;
// The lanes moved to `crate::lanes` (the field's lookup and the metric use them too, and
// neither should depend on the CPU backend); kept reachable at their old path.
pub use crate::lanes;
pub mod linearize;

pub use backend::{in_pool, thread_pool, CpuBackend};
