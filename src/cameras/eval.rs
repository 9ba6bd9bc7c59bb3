//! Errors of estimated relative poses against a truth, as the paper reports them: the position
//! error (mm) and the direction error of the z axis (degrees) of `⁰T_j`, averaged over the cameras
//! `j ≥ 1` (the three relative poses to the first camera).

use nalgebra::{Isometry3, Vector3};
use serde::Serialize;

use super::sim::Truth;

/// The paper's two errors of one relative pose or their mean over cameras.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PoseError {
    /// `|t_est − t_true|` in millimetres.
    pub position_mm: f64,
    /// Angle between the estimated and true z axes, degrees.
    pub z_axis_deg: f64,
    /// Full rotation error (angle of `R_estᵀ R_true`), degrees.
    pub rotation_deg: f64,
}

/// The errors of `est` (`⁰T_j`) against `truth`'s `⁰T_j`.
pub fn pose_error(est: &Isometry3<f64>, truth: &Isometry3<f64>) -> PoseError {
    let dz = (est.rotation * Vector3::z()).dot(&(truth.rotation * Vector3::z()));
    PoseError {
        position_mm: (est.translation.vector - truth.translation.vector).norm() * 1e3,
        z_axis_deg: dz.clamp(-1.0, 1.0).acos().to_degrees(),
        rotation_deg: est.rotation.angle_to(&truth.rotation).to_degrees(),
    }
}

/// The mean of [`pose_error`] over the cameras `j ≥ 1`, for poses `⁰T_j` (`j = 0..n`); a
/// missing pose counts as `None` for the whole mean.
pub fn mean_error(poses: &[Option<Isometry3<f64>>], truth: &Truth) -> Option<PoseError> {
    let n = truth.cameras.len();
    if poses.len() != n {
        return None;
    }
    let mut sum = PoseError::default();
    for j in 1..n {
        let e = pose_error(poses[j].as_ref()?, &truth.relative(0, j));
        sum.position_mm += e.position_mm;
        sum.z_axis_deg += e.z_axis_deg;
        sum.rotation_deg += e.rotation_deg;
    }
    let k = (n - 1) as f64;
    Some(PoseError {
        position_mm: sum.position_mm / k,
        z_axis_deg: sum.z_axis_deg / k,
        rotation_deg: sum.rotation_deg / k,
    })
}
