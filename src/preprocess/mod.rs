//! Preprocessing: finite/zero filters, voxel downsampling, subsampling, outlier removal,
//! neighbour search, normals and principal curvatures.

pub mod filter;
pub mod neighbors;

pub use filter::remove_zeros;
pub use neighbors::{point_spacing, KdTree, Neighbor};
