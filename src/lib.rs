//! # d2reg
//!
//! GPU-accelerated geometric registration of point clouds in the squared distance field
//! (Mitra, Gelfand, Pottmann, Guibas 2004; Pottmann and Hofer 2003).
#![warn(missing_docs)]

pub mod cloud;
pub mod error;
pub mod gpu;
pub mod io;
pub mod preprocess;

pub use cloud::{Attribute, Curvature, FiniteReport, PointCloud};
pub use error::{Error, Result};
