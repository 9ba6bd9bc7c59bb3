//! Scoring a pose independently of the field: [`evaluate`] and [`correspondences`].

use super::*;

/// How well a transform aligns two clouds, measured independently of the field
/// ([`evaluate`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    /// Share of source points whose nearest target point lies within the maximum distance.
    pub fitness: f64,
    /// RMS distance of those pairs (0 when there are none).
    pub rmse: f64,
    /// How many pairs lie within the maximum distance.
    pub inliers: usize,
}

/// Evaluates `transform` (`T_target_source`, world coordinates) as Open3D's
/// `evaluate_registration` does: every source point, moved by `transform`, is paired with its
/// nearest target point (exact, from a k-d tree, not the field's descent), and the pairs within
/// `max_distance` give the fitness and the RMSE. Use it to score a pose from elsewhere, or to
/// compare d2reg's result with another tool's on the same terms; [`correspondences`] gives the
/// pairs themselves.
///
/// # Errors
/// [`Error::InvalidInput`] for an empty cloud or a `max_distance` that is not positive and
/// finite.
///
/// # Example
/// ```
/// use d2reg::registration::evaluate;
/// let cloud = d2reg::PointCloud::from_world(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]).cloud;
/// let e = evaluate(&cloud, &cloud, &nalgebra::Isometry3::identity(), 0.1)?;
/// assert_eq!((e.fitness, e.rmse, e.inliers), (1.0, 0.0, 3));
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn evaluate(
    source: &PointCloud,
    target: &PointCloud,
    transform: &Isometry3<f64>,
    max_distance: f64,
) -> Result<Evaluation, Error> {
    let nearest = nearest_targets(source, target, transform, max_distance)?;
    // Sums in source order: the result does not depend on the thread count.
    let (inliers, sum) = nearest
        .iter()
        .flatten()
        .fold((0usize, 0.0f64), |(n, s), &(_, d2)| (n + 1, s + d2 as f64));
    Ok(Evaluation {
        fitness: inliers as f64 / source.len() as f64,
        rmse: if inliers > 0 {
            (sum / inliers as f64).sqrt()
        } else {
            0.0
        },
        inliers,
    })
}

/// A source point and its nearest target point ([`correspondences`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Correspondence {
    /// Index of the source point in the source cloud.
    pub source: usize,
    /// Index of its nearest target point in the target cloud.
    pub target: usize,
    /// Their distance, with the source point moved by the transform (world units).
    pub distance: f64,
}

/// The pairs that [`evaluate`] scores (Open3D's `correspondence_set`): for every source point
/// moved by `transform` (`T_target_source`) whose nearest target point lies within
/// `max_distance`, the two indices and their distance, in source order. Exact nearest
/// neighbours from a k-d tree (ties to the lower target index), independent of the field.
///
/// # Errors
/// As [`evaluate`].
///
/// # Example
/// ```
/// use d2reg::registration::correspondences;
/// let target = d2reg::PointCloud::from_world(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]).cloud;
/// let source = d2reg::PointCloud::from_world(&[[1.0, 0.05, 0.0], [5.0, 0.0, 0.0]]).cloud;
/// let c = correspondences(&source, &target, &nalgebra::Isometry3::identity(), 0.1)?;
/// assert_eq!(c.len(), 1);
/// assert_eq!((c[0].source, c[0].target), (0, 1));
/// assert!((c[0].distance - 0.05).abs() < 1e-6);
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn correspondences(
    source: &PointCloud,
    target: &PointCloud,
    transform: &Isometry3<f64>,
    max_distance: f64,
) -> Result<Vec<Correspondence>, Error> {
    let nearest = nearest_targets(source, target, transform, max_distance)?;
    Ok(nearest
        .into_iter()
        .enumerate()
        .filter_map(|(i, n)| {
            n.map(|(j, d2)| Correspondence {
                source: i,
                target: j,
                distance: (d2 as f64).sqrt(),
            })
        })
        .collect())
}

/// For every source point moved by `transform`, its nearest target point within
/// `max_distance` and their squared distance (what [`evaluate`] and [`correspondences`] read).
fn nearest_targets(
    source: &PointCloud,
    target: &PointCloud,
    transform: &Isometry3<f64>,
    max_distance: f64,
) -> Result<Vec<Option<(usize, f32)>>, Error> {
    use rayon::prelude::*;
    if source.is_empty() || target.is_empty() {
        return Err(Error::InvalidInput(
            "evaluating a pose needs a source and a target with points".into(),
        ));
    }
    let d2max = (max_distance * max_distance) as f32;
    if !(max_distance > 0.0 && d2max > 0.0 && d2max.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "max distance must be positive and finite, got {max_distance}"
        )));
    }
    let tree = crate::preprocess::KdTree::new(target.positions());
    let o = target.origin();
    Ok((0..source.len())
        .into_par_iter()
        .map(|i| {
            let w = source.world(i);
            let m = transform * nalgebra::Point3::new(w.x, w.y, w.z);
            let q = (DVec3::new(m.x, m.y, m.z) - o).as_vec3();
            tree.nearest_within(q, d2max).map(|n| (n.index, n.dist2))
        })
        .collect())
}
