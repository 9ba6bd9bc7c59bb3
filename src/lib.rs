//! # d2reg
//!
//! GPU-accelerated geometric registration of point clouds in the squared distance field
//! (Mitra, Gelfand, Pottmann, Guibas 2004; Pottmann and Hofer 2003).
#![warn(missing_docs)]

pub mod backend;
pub mod cloud;
pub mod cpu;
pub mod error;
pub mod field;
pub mod gpu;
pub mod io;
pub mod metric;
pub mod preprocess;
pub mod registration;
pub mod se3;
pub mod solver;

pub use backend::{Backend, BackendChoice, BackendReport};
pub use cloud::{Attribute, Curvature, FiniteReport, PointCloud};
pub use error::{Error, Result};
pub use field::SquaredDistanceField;
pub use metric::{Metric, RobustKernel};
pub use registration::{register_with, Registration, RegistrationOptions, StopReason};
pub use solver::DofMask;
