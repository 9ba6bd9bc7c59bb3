//! The CPU backend: rayon-parallel twins of the WGSL stages in `shaders/`, one file per stage
//! with the same name (`field_build.rs` ↔ `field_build.wgsl`, `linearize.rs` ↔
//! `linearize.wgsl`).

pub mod backend;
pub mod field_build;
pub mod lanes;
pub mod linearize;

pub use backend::{in_pool, thread_pool, CpuBackend};
