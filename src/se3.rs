//! Rigid motions and the one tangent-space convention of d2reg.
//!
//! **Convention.** A pose is an `Isometry3<f64>` named by frames: `T_target_source` maps source
//! coordinates into the target frame, `x_target = R x_source + t`. An increment is a 6-vector
//! `ξ = (ω, v)`, **rotation first**, applied on the **left**: `T ← Exp(ξ) · T`. For a point
//! `x = T q`, the perturbed point is `Exp(ξ) x ≈ x + ω × x + v`, so
//! `∂x/∂ξ = [ −[x]×  I ]` and, for a residual `r = a · (x − f)`,
//! `∂r/∂ξ = [ (x × a)ᵀ  aᵀ ]`. Every Jacobian in d2reg (CPU and WGSL) follows this, and the tests
//! check it against finite differences.

use crate::error::Error;
use nalgebra::{Isometry3, Matrix3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

/// The SE(3) exponential of `ξ = (ω, v)` (rotation first), as an isometry.
pub fn exp(xi: &Vector6<f64>) -> Isometry3<f64> {
    let w = Vector3::new(xi[0], xi[1], xi[2]);
    let v = Vector3::new(xi[3], xi[4], xi[5]);
    let theta = w.norm();
    let rot = UnitQuaternion::from_scaled_axis(w);
    // V = I + (1 - cos θ)/θ² [w]× + (θ - sin θ)/θ³ [w]×², with series near θ = 0.
    let k = w.cross_matrix();
    let (a, b) = if theta < 1e-6 {
        (
            0.5 - theta * theta / 24.0,
            1.0 / 6.0 - theta * theta / 120.0,
        )
    } else {
        let t2 = theta * theta;
        (
            (1.0 - theta.cos()) / t2,
            (theta - theta.sin()) / (t2 * theta),
        )
    };
    let vmat = Matrix3::identity() + k * a + k * k * b;
    Isometry3::from_parts(Translation3::from(vmat * v), rot)
}

/// The SE(3) logarithm: the `ξ = (ω, v)` with `exp(ξ) = T`.
pub fn log(t: &Isometry3<f64>) -> Vector6<f64> {
    let w = t.rotation.scaled_axis();
    let theta = w.norm();
    let k = w.cross_matrix();
    // V⁻¹ = I − ½[w]× + (1/θ² − (1 + cos θ)/(2θ sin θ)) [w]×²
    let c = if theta < 1e-6 {
        1.0 / 12.0 + theta * theta / 720.0
    } else {
        1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin())
    };
    let vinv = Matrix3::identity() - k * 0.5 + k * k * c;
    let v = vinv * t.translation.vector;
    Vector6::new(w[0], w[1], w[2], v[0], v[1], v[2])
}

/// Applies a left increment: `Exp(ξ) · T`.
pub fn retract(t: &Isometry3<f64>, xi: &Vector6<f64>) -> Isometry3<f64> {
    exp(xi) * t
}

/// Rotation angle (radians) and translation length of `T`: the usual error measures.
pub fn magnitude(t: &Isometry3<f64>) -> (f64, f64) {
    (t.rotation.angle(), t.translation.vector.norm())
}

/// Rotation angle (radians) and translation distance between two poses, `a⁻¹ b`.
pub fn distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    magnitude(&(a.inverse() * b))
}

/// An isometry from a row-major 4x4 matrix, checking that it is rigid: finite, the rotation
/// block orthonormal with determinant +1 (to `tol`), and the last row (0, 0, 0, 1).
///
/// # Errors
/// [`Error::InvalidInput`] saying which of these the matrix fails.
pub fn from_matrix(m: &[[f64; 4]; 4], tol: f64) -> Result<Isometry3<f64>, Error> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Error::InvalidInput(
            "the matrix has a NaN or infinite entry".into(),
        ));
    }
    if m[3][0].abs() > tol
        || m[3][1].abs() > tol
        || m[3][2].abs() > tol
        || (m[3][3] - 1.0).abs() > tol
    {
        return Err(Error::InvalidInput(format!(
            "the last row is {:?}, not (0, 0, 0, 1)",
            m[3]
        )));
    }
    let r = Matrix3::new(
        m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
    );
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    if ortho > tol {
        return Err(Error::InvalidInput(format!(
            "the rotation block is not orthonormal (|RᵀR − I| = {ortho:.3e})"
        )));
    }
    let det = r.determinant();
    if (det - 1.0).abs() > tol {
        return Err(Error::InvalidInput(format!(
            "the rotation block has determinant {det:.6}, not +1"
        )));
    }
    let rot = UnitQuaternion::from_matrix(&r);
    Ok(Isometry3::from_parts(
        Translation3::new(m[0][3], m[1][3], m[2][3]),
        rot,
    ))
}

/// The adjoint of `T = (R, t)` on increments `ξ = (ω, v)`: `Exp(Ad_T ξ) = T · Exp(ξ) · T⁻¹`,
/// `Ad_T = [[R, 0], [[t]× R, R]]`. An increment expressed in frame B is `Ad_{T_A_B}` of itself
/// in frame A, so an information matrix `H_B` (a quadratic form on B's increments) is
/// `Ad_{T_A_B}⁻ᵀ H_B Ad_{T_A_B}⁻¹ = Ad_{T_B_A}ᵀ H_B Ad_{T_B_A}` in A.
pub fn adjoint(t: &Isometry3<f64>) -> Matrix6<f64> {
    let r = t.rotation.to_rotation_matrix().into_inner();
    let tr = t.translation.vector.cross_matrix() * r;
    let mut a = Matrix6::zeros();
    a.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    a.fixed_view_mut::<3, 3>(3, 0).copy_from(&tr);
    a.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    a
}

/// The row-major 4x4 matrix of an isometry.
pub fn to_matrix(t: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let h = t.to_homogeneous();
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = h[(i, j)];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adjoint_moves_increments_between_frames() {
        // Exp(Ad_T ξ) = T Exp(ξ) T⁻¹ for a general T and ξ (exactly: conjugation maps the
        // one-parameter subgroup onto the one of Ad_T ξ).
        let t = exp(&Vector6::new(0.4, -0.3, 0.8, 1.5, -2.0, 0.7));
        for xi in [
            Vector6::new(0.1, -0.2, 0.3, 1.0, 2.0, -3.0),
            Vector6::new(0.0, 0.0, 0.0, 0.5, 0.0, 0.0),
            Vector6::new(0.7, 0.0, 0.0, 0.0, 0.0, 0.0),
        ] {
            let (rot, trans) = distance(&exp(&(adjoint(&t) * xi)), &(t * exp(&xi) * t.inverse()));
            assert!(rot < 1e-12 && trans < 1e-12, "{rot} {trans}");
        }
        // Ad of the inverse is the inverse of Ad.
        let p = adjoint(&t) * adjoint(&t.inverse());
        assert!((p - Matrix6::identity()).norm() < 1e-12);
    }

    #[test]
    fn exp_log_round_trip() {
        for xi in [
            Vector6::new(0.1, -0.2, 0.3, 1.0, 2.0, -3.0),
            Vector6::new(1e-9, 0.0, 0.0, 0.0, 1e-3, 0.0),
            Vector6::new(2.5, 0.4, -0.3, 0.0, 0.0, 0.0),
        ] {
            let back = log(&exp(&xi));
            assert!((back - xi).norm() < 1e-9, "{xi} -> {back}");
        }
    }

    #[test]
    fn left_perturbation_jacobian_matches_finite_differences() {
        let t = exp(&Vector6::new(0.3, -0.1, 0.7, 0.5, -1.0, 2.0));
        let q = nalgebra::Point3::new(0.4, -0.3, 1.2);
        let x = t * q;
        let a = Vector3::new(0.2, 0.9, -0.4).normalize();
        let f = Vector3::new(0.1, 0.1, 0.1);
        let r = |tt: &Isometry3<f64>| a.dot(&((tt * q).coords - f));
        let analytic = {
            let c = x.coords.cross(&a);
            Vector6::new(c[0], c[1], c[2], a[0], a[1], a[2])
        };
        let h = 1e-6;
        for k in 0..6 {
            let mut e = Vector6::zeros();
            e[k] = h;
            let num = (r(&retract(&t, &e)) - r(&retract(&t, &(-e)))) / (2.0 * h);
            assert!(
                (num - analytic[k]).abs() < 1e-7,
                "k={k} {num} vs {}",
                analytic[k]
            );
        }
    }

    #[test]
    fn non_rigid_matrices_are_rejected() {
        let mut m = to_matrix(&exp(&Vector6::new(0.1, 0.2, 0.3, 1.0, 2.0, 3.0)));
        assert!(from_matrix(&m, 1e-6).is_ok());
        m[0][0] *= 1.1;
        assert!(from_matrix(&m, 1e-6)
            .unwrap_err()
            .to_string()
            .contains("orthonormal"));
        let mut n = to_matrix(&Isometry3::identity());
        n[1][1] = -1.0; // reflection
        assert!(from_matrix(&n, 1e-6)
            .unwrap_err()
            .to_string()
            .contains("determinant"));
        let mut p = to_matrix(&Isometry3::identity());
        p[2][3] = f64::NAN;
        assert!(from_matrix(&p, 1e-6).is_err());
    }
}
