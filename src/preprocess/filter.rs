//! Point filters that need no neighbourhood: invalid LiDAR returns.

use glam::DVec3;

use crate::cloud::PointCloud;

/// Removes invalid returns that a LiDAR driver writes as points at exactly (0, 0, 0) in world
/// coordinates. Returns the filtered cloud and how many points were removed.
///
/// Exact zeros, not a small radius: a real return can lie near the sensor origin, a driver's
/// "no return" marker is bit-exact zero.
pub fn remove_zeros(cloud: &PointCloud) -> (PointCloud, usize) {
    use rayon::prelude::*;
    // In parallel, in order (a scan of tens of thousands of points is a pass of its own).
    let keep: Vec<usize> = (0..cloud.len())
        .into_par_iter()
        .with_min_len(4096)
        .filter(|&i| cloud.world(i) != DVec3::ZERO)
        .collect();
    let removed = cloud.len() - keep.len();
    if removed == 0 {
        return (cloud.clone(), 0);
    }
    (cloud.gather(&keep), removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_zeros_go_and_near_zeros_stay() {
        let c =
            PointCloud::from_world(&[[0.0; 3], [1e-7, 0.0, 0.0], [0.0; 3], [1.0, 2.0, 3.0]]).cloud;
        let (f, removed) = remove_zeros(&c);
        assert_eq!(removed, 2);
        assert_eq!(f.len(), 2);
        // Working coordinates are f32: 1e-7 survives to f32 precision, not bit for bit.
        assert!(
            (f.world(0) - DVec3::new(1e-7, 0.0, 0.0)).length() < 1e-13,
            "{:?}",
            f.world(0)
        );
    }
}
