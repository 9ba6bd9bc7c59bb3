//! Closed-form alignment from known correspondences: weighted Kabsch (rigid) and Umeyama
//! (similarity, with scale).
//!
//! Minimises `Σ w_i |s R p_i + t − q_i|²` over rotations `R` (proper: det +1; the SVD's
//! reflection is corrected, Umeyama 1991 eq. 39–43), translations `t` and, optionally, a scale
//! `s > 0`. Degenerate configurations, fewer than 3 points, non-positive total weight or points
//! all on one line, are errors, since the rotation about that line is then undetermined.

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::error::Error;

/// A similarity `q ≈ scale · R p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    /// The rigid part `(R, t)`.
    pub isometry: Isometry3<f64>,
    /// The scale (1 for [`kabsch`]).
    pub scale: f64,
}

/// The rigid motion `T` minimising `Σ w_i |T p_i − q_i|²`. `weights = None` weighs all points 1.
///
/// # Example
/// ```
/// use nalgebra::{Isometry3, Point3, Vector3};
/// let t = Isometry3::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.1, 0.2, 0.3));
/// let p = [Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, 0.0, 0.0), Point3::new(0.0, 1.0, 0.0), Point3::new(0.0, 0.0, 1.0)];
/// let q: Vec<_> = p.iter().map(|x| t * x).collect();
/// let est = d2reg::kabsch::kabsch(&p, &q, None)?;
/// assert!((est.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-12);
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn kabsch(
    p: &[Point3<f64>],
    q: &[Point3<f64>],
    weights: Option<&[f64]>,
) -> Result<Isometry3<f64>, Error> {
    Ok(fit(p, q, weights, false)?.isometry)
}

/// The similarity minimising `Σ w_i |s R p_i + t − q_i|²` (Umeyama).
pub fn umeyama(
    p: &[Point3<f64>],
    q: &[Point3<f64>],
    weights: Option<&[f64]>,
) -> Result<Similarity, Error> {
    fit(p, q, weights, true)
}

fn fit(
    p: &[Point3<f64>],
    q: &[Point3<f64>],
    weights: Option<&[f64]>,
    with_scale: bool,
) -> Result<Similarity, Error> {
    if p.len() != q.len() {
        return Err(Error::InvalidInput(format!(
            "{} source points but {} target points",
            p.len(),
            q.len()
        )));
    }
    if let Some(w) = weights {
        if w.len() != p.len() {
            return Err(Error::InvalidInput(format!(
                "{} weights for {} points",
                w.len(),
                p.len()
            )));
        }
        if let Some(i) = w.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(Error::InvalidInput(format!(
                "weight {i} is {}, not finite and non-negative",
                w[i]
            )));
        }
    }
    if p.len() < 3 {
        return Err(Error::Degenerate(format!(
            "{} correspondences; a rigid fit needs at least 3",
            p.len()
        )));
    }
    if p.iter()
        .chain(q)
        .any(|x| !x.coords.iter().all(|v| v.is_finite()))
    {
        return Err(Error::InvalidInput(
            "a correspondence has a non-finite coordinate".into(),
        ));
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let wsum: f64 = (0..p.len()).map(w).sum();
    if !(wsum > 0.0) {
        return Err(Error::Degenerate("the weights sum to zero".into()));
    }
    let mp = (0..p.len()).fold(Vector3::zeros(), |s, i| s + p[i].coords * w(i)) / wsum;
    let mq = (0..q.len()).fold(Vector3::zeros(), |s, i| s + q[i].coords * w(i)) / wsum;
    let mut cov = Matrix3::zeros();
    let mut cov_p = Matrix3::zeros();
    let mut var_p = 0.0;
    for i in 0..p.len() {
        let a = p[i].coords - mp;
        let b = q[i].coords - mq;
        cov += b * a.transpose() * w(i);
        cov_p += a * a.transpose() * w(i);
        var_p += a.norm_squared() * w(i);
    }
    // Collinear (or coincident) source points leave the rotation about their line free.
    let mut ev: Vec<f64> = cov_p.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(f64::total_cmp);
    if !(ev[1] > 1e-12 * ev[2].max(f64::MIN_POSITIVE)) {
        return Err(Error::Degenerate(
            "the correspondences are collinear: the rotation about their line is undetermined"
                .into(),
        ));
    }
    let svd = cov.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(Error::Degenerate(
            "SVD of the cross-covariance failed".into(),
        ));
    };
    // Collinear or coincident target points (the source's are checked above), or pairs whose
    // offsets are uncorrelated, leave the cross-covariance of rank 1 or 0: the rotation about
    // one axis is then as free.
    let mut sv: Vec<f64> = svd.singular_values.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    if !(sv[1] > 1e-12 * sv[0].max(f64::MIN_POSITIVE)) {
        return Err(Error::Degenerate(
            "the cross-covariance has rank below 2 (the target points of the correspondences \
             are collinear or one point, or carry no rotation): the rotation about one axis \
             is undetermined"
                .into(),
        ));
    }
    // Reflection correction: flip the smallest singular direction if det(U Vᵀ) < 0.
    let d = if (u * vt).determinant() < 0.0 {
        -1.0
    } else {
        1.0
    };
    let s_mat = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let r = u * s_mat * vt;
    let scale = if with_scale {
        let sv = svd.singular_values;
        (sv[0] + sv[1] + d * sv[2]) / var_p
    } else {
        1.0
    };
    let t = mq - r * mp * scale;
    let rot = UnitQuaternion::from_matrix(&r);
    Ok(Similarity {
        isometry: Isometry3::from_parts(Translation3::from(t), rot),
        scale,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cloud(n: usize, seed: u64) -> Vec<Point3<f64>> {
        (0..n)
            .map(|i| {
                let t = (i as f64 + seed as f64 * 0.37) * 1.3;
                Point3::new(
                    t.sin() * 2.0,
                    (t * 0.7).cos(),
                    (t * 1.9).sin() * 0.5 + i as f64 * 0.01,
                )
            })
            .collect()
    }

    proptest! {
        /// Kabsch (and Umeyama) of exact correspondences is exact.
        #[test]
        fn exact_correspondences_are_recovered(
            rx in -3.0f64..3.0, ry in -3.0f64..3.0, rz in -3.0f64..3.0,
            tx in -10.0f64..10.0, ty in -10.0f64..10.0, tz in -10.0f64..10.0,
            s in 0.1f64..10.0, n in 3usize..40,
        ) {
            let t = Isometry3::new(Vector3::new(tx, ty, tz), Vector3::new(rx, ry, rz));
            let p = cloud(n, 1);
            let q: Vec<_> = p.iter().map(|x| t * x).collect();
            let est = kabsch(&p, &q, None).unwrap();
            prop_assert!((est.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-9);
            let qs: Vec<_> = p.iter().map(|x| t * Point3::from(x.coords * s)).collect();
            let sim = umeyama(&p, &qs, None).unwrap();
            prop_assert!((sim.scale - s).abs() < 1e-9 * s);
            prop_assert!((sim.isometry.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-8 * s.max(1.0));
        }
    }

    #[test]
    fn reflections_give_a_proper_rotation() {
        let p = cloud(20, 2);
        let q: Vec<_> = p.iter().map(|x| Point3::new(-x.x, x.y, x.z)).collect(); // a mirror image
        let t = kabsch(&p, &q, None).unwrap();
        assert!((t.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn weights_select_the_points_that_count() {
        let p = cloud(10, 3);
        let t = Isometry3::new(Vector3::new(1.0, 0.0, 0.0), Vector3::new(0.0, 0.3, 0.0));
        let mut q: Vec<_> = p.iter().map(|x| t * x).collect();
        q[0] = Point3::new(100.0, 100.0, 100.0); // an outlier with zero weight
        let mut w = vec![1.0; 10];
        w[0] = 0.0;
        let est = kabsch(&p, &q, Some(&w)).unwrap();
        assert!((est.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-9);
    }

    #[test]
    fn degenerate_configurations_are_errors() {
        let two = [Point3::origin(), Point3::new(1.0, 0.0, 0.0)];
        assert!(matches!(
            kabsch(&two, &two, None),
            Err(Error::Degenerate(_))
        ));
        let line: Vec<_> = (0..10)
            .map(|i| Point3::new(i as f64, 2.0 * i as f64, 0.0))
            .collect();
        let e = kabsch(&line, &line, None).unwrap_err();
        assert!(e.to_string().contains("collinear"), "{e}");
        // Target points on a line, or all one point, with a general source: the rotation
        // about that line is as free (this returned some rotation, and Umeyama scale 0).
        let p = cloud(10, 3);
        let one = vec![Point3::new(1.0, 2.0, 3.0); 10];
        for q in [line.clone(), one] {
            for e in [
                kabsch(&p, &q, None).unwrap_err(),
                umeyama(&p, &q, None).unwrap_err(),
            ] {
                assert!(
                    matches!(&e, Error::Degenerate(m) if m.contains("target points")),
                    "{e}"
                );
            }
        }
        // A planar target (rank 2) is still determined.
        let flat: Vec<_> = p.iter().map(|x| Point3::new(x.x, x.y, 0.0)).collect();
        assert!(kabsch(&p, &flat, None).is_ok());
        let p = cloud(5, 1);
        assert!(kabsch(&p, &p[..4], None).is_err());
        assert!(kabsch(&p, &p, Some(&[1.0, 1.0, f64::NAN, 1.0, 1.0])).is_err());
        assert!(matches!(
            kabsch(&p, &p, Some(&[0.0; 5])),
            Err(Error::Degenerate(_))
        ));
    }
}
