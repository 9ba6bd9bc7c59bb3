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
pub mod metric;
pub mod multiway;
pub mod pipeline;
pub mod prepared;
pub mod preprocess;
pub mod qp;
pub mod registration;
pub mod se3;
pub mod solver;
pub mod stats;
pub mod synthetic;

pub use backend::{make_backend, Backend, BackendChoice, BackendReport};
pub use cloud::{Attribute, Curvature, FiniteReport, PointCloud};
pub use error::{Error, Result};
pub use field::SquaredDistanceField;
pub use metric::{Metric, RobustKernel};
pub use prepared::{PoseScore, PreparedTarget};
pub use registration::{
    register, register_prepared, register_with, Registration, RegistrationOptions, StopReason,
};
pub use solver::DofMask;
