//! Preprocessing: finite/zero filters, voxel downsampling, subsampling, outlier removal,
//! spatial sorting, neighbour search, normals and principal curvatures.
//!
//! Everything here is deterministic: the same input gives the same output whatever the number
//! of rayon threads (per-point work depends only on the point's neighbourhood, reductions run in
//! a fixed order).

pub mod curvature;
pub mod filter;
pub mod neighbors;
pub mod normals;
pub mod outliers;
pub mod sample;
pub mod sort;
pub mod voxel;

pub use curvature::{
    estimate_curvatures, estimate_normals_and_curvatures, CurvatureOptions, CurvatureReport,
    AUTO_CURVATURE_K,
};
pub use filter::remove_zeros;
pub use neighbors::{point_spacing, KdTree, Neighbor};
pub use normals::{
    estimate_normals, Neighborhood, NormalOptions, NormalReport, Orientation, ResolvedNeighborhood,
    AUTO_NORMAL_K,
};
pub use outliers::statistical_outlier_removal;
pub use sample::random_subsample;
pub use sort::{morton3, spatial_sort, spatial_sort_with_cell};
pub use voxel::voxel_downsample;
