//! Statistical outlier removal: a point whose mean distance to its `k` nearest neighbours is far
//! above the cloud's typical value is isolated (a reflection, dust, a mixed pixel).

use rayon::prelude::*;

use crate::cloud::PointCloud;
use crate::error::Error;
use crate::preprocess::neighbors::KdTree;

/// Removes points whose mean distance to their `k` nearest other points exceeds
/// `mean + std_ratio * std` of that quantity over the cloud.
///
/// Returns the kept points (original order, every attribute carried along) and how many were
/// removed. A cloud with at most `k` points is returned unchanged (there is no neighbourhood of
/// `k` other points to measure).
///
/// # Errors
/// [`Error::InvalidInput`] if `k == 0` or `std_ratio` is not finite.
pub fn statistical_outlier_removal(
    cloud: &PointCloud,
    k: usize,
    std_ratio: f32,
) -> Result<(PointCloud, usize), Error> {
    if k == 0 {
        return Err(Error::InvalidInput(
            "outlier removal needs k >= 1 neighbours, got k = 0".into(),
        ));
    }
    if !std_ratio.is_finite() {
        return Err(Error::InvalidInput(format!(
            "outlier removal std_ratio must be finite, got {std_ratio}"
        )));
    }
    let n = cloud.len();
    if n <= k {
        return Ok((cloud.clone(), 0));
    }
    let pts = cloud.positions();
    let tree = KdTree::new(pts);
    let mean_dist: Vec<f64> = (0..n)
        .into_par_iter()
        .map(|i| {
            let nb = tree.knn(pts[i], k + 1);
            // Skip the point itself (a duplicate at distance 0 counts as a neighbour).
            let d: f64 = nb
                .iter()
                .filter(|b| b.index != i)
                .take(k)
                .map(|b| (b.dist2 as f64).sqrt())
                .sum();
            d / k as f64
        })
        .collect();
    // Sequential sums: the result must not depend on how rayon splits the work.
    let mean = mean_dist.iter().sum::<f64>() / n as f64;
    let var = mean_dist
        .iter()
        .map(|d| (d - mean) * (d - mean))
        .sum::<f64>()
        / n as f64;
    let threshold = mean + std_ratio as f64 * var.sqrt();
    let keep: Vec<usize> = (0..n).filter(|&i| mean_dist[i] <= threshold).collect();
    let removed = n - keep.len();
    log::debug!("outlier removal: k={k} std_ratio={std_ratio} threshold={threshold:.4} removed {removed} of {n}");
    Ok((cloud.gather(&keep), removed))
}
