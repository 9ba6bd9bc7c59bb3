//! Multi-start: many rotation hypotheses spread evenly over SO(3), scored at once on the
//! squared distance field with one batched call ([`Backend::linearize_batch`]).
//!
//! Each hypothesis rotates the source about its centroid and puts that centroid on the
//! target's. Its score is the truncated point-to-point cost at a coarse maximum distance,
//! `Σ min(e², d_max²)` (every point without a correspondence costs `d_max²`): the lower, the
//! more of the source lies near the target surface.
//!
//! The rotations are a super-Fibonacci spiral (Alexa, "Super-Fibonacci Spirals: Fast,
//! Low-Discrepancy Sampling of SO(3)", CVPR 2022): sample `i` of `n`, with `s = i + ½`,
//! `r = √(s/n)`, `R = √(1 − s/n)`, `α = 2π s / φ`, `β = 2π s / ψ` (`φ = √2`, `ψ` the real root
//! of `ψ⁴ = ψ + 4`) is the unit quaternion `(r sin α, r cos α, R sin β, R cos β)`.

use std::sync::Arc;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::backend::Backend;
use crate::error::Error;
use crate::field::{FieldOptions, Model, SquaredDistanceField};
use crate::metric::{robust_weight_cost, Metric, RobustKernel};
use crate::stage::LinearizeParams;

/// `ψ` of the super-Fibonacci spiral: the real root of `ψ⁴ = ψ + 4` above 1.
const PSI: f64 = 1.533_751_168_755_204_3;

/// `n` rotations spread evenly over SO(3) (deterministic).
pub fn so3_grid(n: usize) -> Vec<UnitQuaternion<f64>> {
    let phi = std::f64::consts::SQRT_2;
    (0..n)
        .map(|i| {
            let s = i as f64 + 0.5;
            let r = (s / n as f64).sqrt();
            let big_r = (1.0 - s / n as f64).max(0.0).sqrt();
            let a = std::f64::consts::TAU * s / phi;
            let b = std::f64::consts::TAU * s / PSI;
            // nalgebra's Quaternion::new takes (w, i, j, k).
            UnitQuaternion::from_quaternion(Quaternion::new(
                big_r * b.cos(),
                r * a.sin(),
                r * a.cos(),
                big_r * b.sin(),
            ))
        })
        .collect()
}

/// One scored pose hypothesis.
#[derive(Clone, Debug, PartialEq)]
pub struct Scored {
    /// `T_target_source` (world coordinates).
    pub transform: Isometry3<f64>,
    /// Truncated cost (lower is better).
    pub score: f64,
    /// Data points within the maximum distance.
    pub inliers: u64,
    /// Index of the pose (or rotation) in the input.
    pub index: usize,
}

/// Scores `rotations` of `data` (source points relative to their centroid, which sits at
/// `source_centroid` in world coordinates) against `model` (whose field frame sits at
/// `target_centroid`) at maximum distance `max_distance`, and returns all of them, best first
/// (ties by index). Each rotation turns the source about its centroid and puts that centroid
/// on the target's.
#[allow(clippy::too_many_arguments)]
pub fn score_rotations(
    backend: &mut dyn Backend,
    model: Arc<Model>,
    data: &[glam::Vec3],
    source_centroid: nalgebra::Vector3<f64>,
    target_centroid: nalgebra::Vector3<f64>,
    rotations: &[UnitQuaternion<f64>],
    max_distance: f64,
    max_field_bytes: u64,
) -> Result<Vec<Scored>, Error> {
    let poses = rotation_poses(rotations, source_centroid, target_centroid);
    score_poses(
        backend,
        model,
        data,
        source_centroid,
        target_centroid,
        &poses,
        max_distance,
        max_field_bytes,
    )
}

/// [`score_rotations`] in two passes, for a grid larger than its basins: every rotation on the
/// first `subset` points of `data`, then the `rescore` best of those again on all of `data`.
/// Returns the rescored ones best first, then the rest in the first pass's order (their scores
/// scaled by `data.len() / subset` onto the second pass's scale). One field and one upload
/// serve both passes ([`Backend::set_data_with_subset`]).
///
/// The grid only has to find the basin of each good rotation, and a truncated cost on a
/// quarter of the points ranks 1,024 rotations 10-20° apart nearly as the whole set does: the
/// ranks that matter, the best few distinct basins, come from the second pass.
#[allow(clippy::too_many_arguments)]
pub fn score_rotations_in_two_passes(
    backend: &mut dyn Backend,
    model: Arc<Model>,
    data: &[glam::Vec3],
    subset: usize,
    source_centroid: nalgebra::Vector3<f64>,
    target_centroid: nalgebra::Vector3<f64>,
    rotations: &[UnitQuaternion<f64>],
    rescore: usize,
    max_distance: f64,
    max_field_bytes: u64,
) -> Result<Vec<Scored>, Error> {
    let subset = subset.clamp(1, data.len().max(1));
    let poses = rotation_poses(rotations, source_centroid, target_centroid);
    let field = verification_field(backend, model, max_distance, max_field_bytes)?;
    backend.set_data_with_subset(data, subset)?;
    let at = |p: &[Isometry3<f64>], n: usize, b: &mut dyn Backend| {
        score_in(
            b,
            &field,
            p,
            n,
            source_centroid,
            target_centroid,
            max_distance,
        )
    };
    let first = at(&poses, subset, backend)?;
    let best: Vec<Isometry3<f64>> = first.iter().take(rescore).map(|s| s.transform).collect();
    let mut out = at(&best, data.len(), backend)?;
    for s in &mut out {
        s.index = first[s.index].index;
    }
    let scale = data.len() as f64 / subset as f64;
    out.extend(first.into_iter().skip(rescore).map(|s| Scored {
        score: s.score * scale,
        ..s
    }));
    Ok(out)
}

/// The world poses of `rotations` about the source's centroid, which each puts on the
/// target's.
fn rotation_poses(
    rotations: &[UnitQuaternion<f64>],
    source_centroid: nalgebra::Vector3<f64>,
    target_centroid: nalgebra::Vector3<f64>,
) -> Vec<Isometry3<f64>> {
    rotations
        .iter()
        .map(|q| Translation3::from(target_centroid) * *q * Translation3::from(-source_centroid))
        .collect()
}

/// The field the verification scores in (and [`score_poses`]): truncated at `max_distance`,
/// cells a third of it. One field serves every maximum distance up to its own.
pub fn verification_field(
    backend: &mut dyn Backend,
    model: Arc<Model>,
    max_distance: f64,
    max_field_bytes: u64,
) -> Result<SquaredDistanceField, Error> {
    backend.build_field(
        model,
        &FieldOptions {
            cell: (max_distance / 3.0) as f32,
            band: max_distance as f32,
            max_bytes: max_field_bytes,
        },
    )
}

/// Scores world poses `T_target_source` of `data` (as for [`score_rotations`]) against `model`
/// by the truncated point-to-point cost at `max_distance`, all in one batched call, and returns
/// them best first (ties by index). This is the field verification of global registration:
/// hypotheses from any estimator compare on one scale.
#[allow(clippy::too_many_arguments)]
pub fn score_poses(
    backend: &mut dyn Backend,
    model: Arc<Model>,
    data: &[glam::Vec3],
    source_centroid: nalgebra::Vector3<f64>,
    target_centroid: nalgebra::Vector3<f64>,
    poses: &[Isometry3<f64>],
    max_distance: f64,
    max_field_bytes: u64,
) -> Result<Vec<Scored>, Error> {
    let field = verification_field(backend, model, max_distance, max_field_bytes)?;
    backend.set_data(data)?;
    score_in(
        backend,
        &field,
        poses,
        data.len(),
        source_centroid,
        target_centroid,
        max_distance,
    )
}

/// The linearize parameters of world poses `T_target_source` in the field's frame, where the
/// data sit at their centroid and the model at its own: the field pose of a world pose T is
/// Trans(-target centroid) T Trans(source centroid).
#[allow(clippy::too_many_arguments)]
fn field_params(
    poses: &[Isometry3<f64>],
    n: u32,
    source_centroid: nalgebra::Vector3<f64>,
    target_centroid: nalgebra::Vector3<f64>,
    max_distance: f64,
    metric: Metric,
    kernel: RobustKernel,
    scale: f64,
) -> Vec<LinearizeParams> {
    poses
        .iter()
        .map(|t| {
            let f = Translation3::from(-target_centroid) * t * Translation3::from(source_centroid);
            LinearizeParams::new(&f, max_distance as f32, metric, kernel, scale as f32, n)
        })
        .collect()
}

/// The scoring of [`score_poses`] on the first `n` uploaded data points, in a built field.
fn score_in(
    backend: &mut dyn Backend,
    field: &SquaredDistanceField,
    poses: &[Isometry3<f64>],
    n: usize,
    source_centroid: nalgebra::Vector3<f64>,
    target_centroid: nalgebra::Vector3<f64>,
    max_distance: f64,
) -> Result<Vec<Scored>, Error> {
    let n = n as u32;
    let params = field_params(
        poses,
        n,
        source_centroid,
        target_centroid,
        max_distance,
        Metric::Point,
        RobustKernel::None,
        1.0,
    );
    let systems = backend.linearize_batch(field, &params)?;
    let outlier = robust_weight_cost(RobustKernel::None, max_distance as f32, 1.0).1 as f64;
    let mut out: Vec<Scored> = systems
        .iter()
        .zip(poses)
        .enumerate()
        .map(|(k, (s, t))| Scored {
            transform: *t,
            score: s.cost + (n as u64).saturating_sub(s.inliers) as f64 * outlier,
            inliers: s.inliers,
            index: k,
        })
        .collect();
    out.sort_by(|a, b| a.score.total_cmp(&b.score).then(a.index.cmp(&b.index)));
    Ok(out)
}

/// The field verification's measures of one pose ([`plane_fit_in`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaneFit {
    /// How closely the pose lays the data on the target's surface, in [0, 1]: the mean over
    /// the data of `u³`, `u = max(0, 1 − e²/s²)`, with `e` a point's distance to its nearest
    /// model point's tangent plane and `s` the scale (that is `1 − ρ(e)/ρ(∞)` for Tukey's
    /// biweight ρ); points without a model point within the maximum distance score 0.
    pub fit: f64,
    /// Share of the data with a model point within the maximum distance.
    pub share: f64,
    /// Truncated point-to-point cost `Σ min(|x − f|², d²)` at the maximum distance `d` (the
    /// score of [`score_poses`]).
    pub point_cost: f64,
}

/// How closely each world pose `T_target_source` lays `data` on the target's surface
/// ([`PlaneFit`]), with the point-to-point measures beside it, all poses in one batched call
/// in a built [`verification_field`]. Returns them in `poses` order.
///
/// Why the tangent plane, on a scale well under the maximum distance: at a right pose the
/// overlap lies on the target's surface to within the sampling's own error, at a wrong one
/// that lays similar structure on the target (a cabinet on the wrong cabinet, a room corner
/// on another) only to within a good part of a voxel; the point-to-point share cannot tell
/// the two apart, since voxel centroids lie up to a voxel from each other on one surface.
///
/// # Errors
/// `max_distance` beyond the field's band, and what the backend's stages return.
#[allow(clippy::too_many_arguments)]
pub fn plane_fit_in(
    backend: &mut dyn Backend,
    field: &SquaredDistanceField,
    data: &[glam::Vec3],
    source_centroid: nalgebra::Vector3<f64>,
    target_centroid: nalgebra::Vector3<f64>,
    poses: &[Isometry3<f64>],
    max_distance: f64,
    scale: f64,
) -> Result<Vec<PlaneFit>, Error> {
    let zero = PlaneFit {
        fit: 0.0,
        share: 0.0,
        point_cost: 0.0,
    };
    if poses.is_empty() || data.is_empty() {
        return Ok(vec![zero; poses.len()]);
    }
    let band = field.grid.band_cells as f64 * field.grid.cell as f64;
    if !(max_distance > 0.0 && max_distance <= band * (1.0 + 1e-6) && scale > 0.0) {
        return Err(Error::InvalidInput(format!(
            "plane fit: maximum distance {max_distance} must be positive and within the \
             field's band {band}, and the scale {scale} positive"
        )));
    }
    backend.set_data(data)?;
    let n = data.len();
    let params = field_params(
        poses,
        n as u32,
        source_centroid,
        target_centroid,
        max_distance,
        Metric::Plane,
        RobustKernel::Tukey,
        scale,
    );
    let systems = backend.linearize_batch(field, &params)?;
    // Tukey's cost is ρ(∞)·(1 − u³) within the scale and ρ(∞) = s²/3 beyond it.
    let rho_max = scale * scale / 3.0;
    let d2 = max_distance * max_distance;
    Ok(systems
        .iter()
        .map(|s| PlaneFit {
            fit: (s.inliers as f64 - s.cost / rho_max).max(0.0) / n as f64,
            share: s.inliers as f64 / n as f64,
            point_cost: s.sq_dist + (n as u64).saturating_sub(s.inliers) as f64 * d2,
        })
        .collect())
}
