//! # d2reg
//!
//! GPU-accelerated geometric registration of point clouds in the squared distance field
//! (Mitra, Gelfand, Pottmann, Guibas 2004; Pottmann and Hofer 2003).
#![warn(missing_docs)]
// Numeric kernels index several parallel arrays by the same loop variable, `!(x > 0.0)` is how
// they reject NaN together with non-positive values, and the stage twins mirror WGSL entry points
// whose bindings are many separate buffers: these lints would make that code harder to hold side
// by side with the shaders.
#![allow(
    clippy::needless_range_loop,
    clippy::neg_cmp_op_on_partial_ord,
    clippy::too_many_arguments
)]

pub mod backend;
pub mod cameras;
pub mod cloud;
pub mod cpu;
pub mod error;
pub mod eval;
pub mod field;
pub mod fit;
pub mod funnel;
pub mod global;
pub mod gpu;
pub mod icp;
pub mod io;
pub mod kabsch;
pub mod lanes;
pub mod metric;
pub mod multiway;
mod options;
pub mod pipeline;
pub mod prepared;
pub mod preprocess;
pub mod qp;
pub mod registration;
pub mod se3;
pub mod solver;
pub mod stage;
pub mod stats;
pub mod synthetic;

/// The vector crate of the point types: [`PointCloud`] stores [`glam::Vec3`] working
/// coordinates and a [`glam::DVec3`] origin. Re-exported so that a user's crate names the same
/// version d2reg was built with (`d2reg::glam::Vec3`) without a dependency of its own.
pub use glam;
/// The linear algebra crate of the poses: registrations return [`nalgebra::Isometry3`]
/// (`T_target_source`) and take initial guesses as one. Re-exported, like [`glam`], so that a
/// user's crate uses the version d2reg was built with (`d2reg::nalgebra::Isometry3`).
pub use nalgebra;

pub use backend::{make_backend, Backend, BackendChoice, BackendReport};
pub use cloud::{Attribute, Curvature, Filtered, FiniteReport, PointCloud};
pub use error::{Error, Result};
pub use field::SquaredDistanceField;
pub use metric::{Metric, RobustKernel};
pub use prepared::{PoseScore, PreparedTarget};
pub use registration::{
    register, register_prepared, register_with, Registration, RegistrationOptions, StopReason,
};
pub use solver::DofMask;
pub use stage::{LinearSystem, LinearizeParams};
