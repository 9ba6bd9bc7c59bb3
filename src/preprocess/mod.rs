//! Preprocessing: finite/zero filters, voxel downsampling, subsampling, outlier removal,
//! neighbour search, normals and principal curvatures. (Being written.)
