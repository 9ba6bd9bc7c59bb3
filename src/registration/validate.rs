//! Checks of the inputs: clouds that can be registered, usable normals and frames, poses.

use super::*;

/// Checks that a cloud can be registered: at least 3 points, not all on one line.
pub fn check_cloud(cloud: &PointCloud, role: &str) -> Result<(), Error> {
    if cloud.len() < 3 {
        return Err(Error::InvalidInput(format!(
            "the {role} cloud has {} point{}; registration needs at least 3",
            cloud.len(),
            if cloud.len() == 1 { "" } else { "s" }
        )));
    }
    // Point indices are u32 in the field, the k-d tree, the stages' point counts and on the
    // GPU (u32::MAX marks "none"): a larger cloud would be truncated silently.
    if cloud.len() >= u32::MAX as usize {
        return Err(Error::InvalidInput(format!(
            "the {role} cloud has {} points; at most {} are supported",
            cloud.len(),
            u32::MAX - 1
        )));
    }
    let c = cloud.centroid().unwrap_or(Vec3::ZERO).as_dvec3();
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in cloud.positions() {
        let d = p.as_dvec3() - c;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        cov += v * v.transpose();
    }
    let mut e: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    e.sort_by(f64::total_cmp);
    if e[2] <= 0.0 || e[1] <= 1e-12 * e[2] {
        return Err(Error::Degenerate(format!(
            "the {role} cloud's {} points are all on one line (or one point); \
             a rigid pose is not determined",
            cloud.len()
        )));
    }
    Ok(())
}

/// The normals (and, for the quadric metric, curvature frames) the target carries that
/// `metric` cannot use: a non-finite component, or a normal or principal direction of length
/// zero (PCL writes NaN normals for points with too few neighbours). Returns what they are
/// (`"normal"`, `"curvature frame"`) and their indices, ascending; `None` when every entry
/// `metric` reads is usable or none is present. Finite, non-zero directions of another length
/// are usable: [`Model::from_cloud`] normalises them.
///
/// Unchecked, such an entry turns H into NaN while the cost stays finite, and the stage stops
/// at once as "converged" at its starting pose.
pub(crate) fn unusable_frames(
    target: &PointCloud,
    metric: Metric,
) -> Option<(&'static str, Vec<usize>)> {
    if metric == Metric::Point {
        return None;
    }
    let normals = target.normals()?;
    let bad: Vec<usize> = (0..normals.len())
        .filter(|&i| !usable_direction(normals[i]))
        .collect();
    if !bad.is_empty() {
        return Some(("normal", bad));
    }
    if metric != Metric::Quadric {
        return None;
    }
    let frames = target.curvatures()?;
    let bad: Vec<usize> = (0..frames.len())
        .filter(|&i| {
            let c = &frames[i];
            !(c.k1.is_finite() && c.k2.is_finite() && usable_direction(Vec3::from(c.e1)))
        })
        .collect();
    (!bad.is_empty()).then_some(("curvature frame", bad))
}

/// Whether a normal or principal direction read from a file can be used: finite and not of
/// length zero (any other length is normalised when the model is packed). `d2reg info` counts
/// a file's normals by the same rule.
pub fn usable_direction(v: Vec3) -> bool {
    v.is_finite() && v.length_squared() > 1e-12
}

/// [`unusable_frames`] in words: the first such entry, its value, and how many there are.
pub(crate) fn frame_problem(target: &PointCloud, metric: Metric) -> Option<String> {
    let (what, bad) = unusable_frames(target, metric)?;
    Some(describe_frames(target, what, &bad))
}

pub(crate) fn describe_frames(target: &PointCloud, what: &str, bad: &[usize]) -> String {
    let i = bad[0];
    let value = if what == "normal" {
        target.normals().map(|n| format!("{:?}", n[i]))
    } else {
        target.curvatures().map(|c| format!("{:?}", c[i]))
    }
    .unwrap_or_default();
    format!(
        "target {what} {i} is {value} ({} of the target's {} {what}s are not finite or of \
         length zero)",
        bad.len(),
        target.len()
    )
}

/// A pose given by the caller (`what`: "initial pose", "truth"), refused when it holds a
/// non-finite entry or a translation beyond [`crate::io::MAX_COORD`]: the registration would
/// otherwise return a NaN transform as a result.
pub(crate) fn check_pose(pose: &Isometry3<f64>, what: &str) -> Result<(), Error> {
    if let Some(v) = pose.to_homogeneous().iter().find(|v| !v.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "the {what} holds a non-finite entry ({v})"
        )));
    }
    let t = pose.translation.vector.amax();
    if t > crate::io::MAX_COORD {
        return Err(Error::InvalidInput(format!(
            "the {what}'s translation ({t:e}) exceeds {:e}, the largest coordinate d2reg \
             accepts",
            crate::io::MAX_COORD
        )));
    }
    Ok(())
}
