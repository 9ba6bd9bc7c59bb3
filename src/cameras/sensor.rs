//! The depth camera's measurement model, shared by the simulator, the particle filter and the
//! maximum-likelihood estimator.
//!
//! A camera looks along its +z axis (x right, y down). An object at `m = (m_x, m_y, m_z)` in the
//! camera's frame is measured as the normalised image coordinates `x = m_x/m_z`, `y = m_y/m_z`
//! and the range `depth = |m|` (the distance along the ray, not `m_z`), each with independent
//! Gaussian noise: `σ_image` on `x` and `y`, `σ_depth` on the range. The lateral error of the
//! back-projected point therefore grows with the range, about `r · σ_image`.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// One camera's measurement of the object at one step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// Normalised image coordinate `m_x / m_z`.
    pub x: f64,
    /// Normalised image coordinate `m_y / m_z`.
    pub y: f64,
    /// Range `|m|` in metres.
    pub depth: f64,
}

/// The noise of the measurement model: standard deviations of `x` and `y` (unitless) and of the
/// range (metres).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Noise {
    /// Standard deviation of each normalised image coordinate.
    pub sigma_image: f64,
    /// Standard deviation of the range, in metres.
    pub sigma_depth: f64,
}

impl Noise {
    /// `Err` naming the field when a standard deviation is not finite and positive.
    ///
    /// # Errors
    /// [`CamerasError::InvalidParameter`](crate::cameras::CamerasError::InvalidParameter).
    pub fn check(&self) -> Result<(), crate::cameras::CamerasError> {
        match self.problem() {
            Some(m) => Err(crate::cameras::CamerasError::InvalidParameter(m)),
            None => Ok(()),
        }
    }

    /// What [`Self::check`] refuses, in words, for callers that report it in an error of their
    /// own (a truth file's).
    pub(crate) fn problem(&self) -> Option<String> {
        for (name, v) in [
            ("sigma_image", self.sigma_image),
            ("sigma_depth", self.sigma_depth),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Some(format!("{name} = {v}: must be finite and positive"));
            }
        }
        None
    }
}

/// The point in the camera's frame that a noise-free measurement `m` describes:
/// `depth · (x, y, 1) / |(x, y, 1)|`.
pub fn back_project(m: &Measurement) -> Vector3<f64> {
    let ray = Vector3::new(m.x, m.y, 1.0);
    ray * (m.depth / ray.norm())
}

/// The measurement of a point `p` in the camera's frame; `None` when `p` is not in front of the
/// camera (`p_z ≤ 0`), where the image coordinates do not exist.
pub fn project(p: &Vector3<f64>) -> Option<Measurement> {
    if !(p.z > 0.0) {
        return None;
    }
    Some(Measurement {
        x: p.x / p.z,
        y: p.y / p.z,
        depth: p.norm(),
    })
}

/// `∂(x, y, depth)/∂p` at a point `p` in front of the camera (rows: x, y, depth).
pub fn project_jacobian(p: &Vector3<f64>) -> Matrix3<f64> {
    let iz = 1.0 / p.z;
    let r = p.norm();
    Matrix3::new(
        iz,
        0.0,
        -p.x * iz * iz,
        0.0,
        iz,
        -p.y * iz * iz,
        p.x / r,
        p.y / r,
        p.z / r,
    )
}

/// `∂p/∂(x, y, depth)` of [`back_project`] (columns: x, y, depth).
pub fn back_project_jacobian(m: &Measurement) -> Matrix3<f64> {
    let s2 = m.x * m.x + m.y * m.y + 1.0;
    let s = s2.sqrt();
    let ray = Vector3::new(m.x, m.y, 1.0);
    let r = m.depth;
    // ∂(r ray / s)/∂x = r (e_x / s − ray x / s³), likewise y.
    let dx = (Vector3::x() / s - ray * (m.x / (s2 * s))) * r;
    let dy = (Vector3::y() / s - ray * (m.y / (s2 * s))) * r;
    let dr = ray / s;
    Matrix3::from_columns(&[dx, dy, dr])
}

/// The covariance of the back-projected point in the camera's frame, to first order:
/// `J diag(σ_image², σ_image², σ_depth²) Jᵀ` with `J` = [`back_project_jacobian`]. Its lateral
/// axes are about `depth · σ_image`, its axis along the ray `σ_depth`.
pub fn point_covariance(m: &Measurement, noise: &Noise) -> Matrix3<f64> {
    let j = back_project_jacobian(m);
    let d = Matrix3::from_diagonal(&Vector3::new(
        noise.sigma_image * noise.sigma_image,
        noise.sigma_image * noise.sigma_image,
        noise.sigma_depth * noise.sigma_depth,
    ));
    j * d * j.transpose()
}

/// Weights of the seven sigma points of [`sigma_points`]: the measurement itself 1/4, each of the
/// six others 1/8 (the unscented transform of a 3-D Gaussian with `W_0 = 1/4`).
pub const SIGMA_WEIGHTS: [f64; 7] = [0.25, 0.125, 0.125, 0.125, 0.125, 0.125, 0.125];

/// Distance of the six outer sigma points from the measurement, in standard deviations:
/// `√(n / (1 − W_0)) = 2` for `n = 3` and `W_0 = 1/4`, so that the seven points reproduce the
/// measurement's covariance exactly (`2 · (1/8) · (2σ)² = σ²` per coordinate).
pub const SIGMA_SPREAD: f64 = 2.0;

/// The seven sigma points of `p(p | ζ)` in the camera's frame (Ueda et al. eqs 25-27): the
/// back-projected measurement, then ±x, ±y, ±depth by [`SIGMA_SPREAD`] standard deviations in
/// measurement space, back-projected. Weights: [`SIGMA_WEIGHTS`].
pub fn sigma_points(m: &Measurement, noise: &Noise) -> [Vector3<f64>; 7] {
    let di = SIGMA_SPREAD * noise.sigma_image;
    let dd = SIGMA_SPREAD * noise.sigma_depth;
    let at = |dx: f64, dy: f64, dr: f64| {
        back_project(&Measurement {
            x: m.x + dx,
            y: m.y + dy,
            // A depth sigma point past the camera centre is pulled back to just in front of it.
            depth: (m.depth + dr).max(1e-3),
        })
    };
    [
        at(0.0, 0.0, 0.0),
        at(di, 0.0, 0.0),
        at(-di, 0.0, 0.0),
        at(0.0, di, 0.0),
        at(0.0, -di, 0.0),
        at(0.0, 0.0, dd),
        at(0.0, 0.0, -dd),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_inverts_back_projection_and_jacobians_match_finite_differences() {
        let m = Measurement {
            x: 0.3,
            y: -0.2,
            depth: 2.5,
        };
        let p = back_project(&m);
        let back = project(&p).unwrap();
        assert!((back.x - m.x).abs() < 1e-12 && (back.y - m.y).abs() < 1e-12);
        assert!((back.depth - m.depth).abs() < 1e-12);
        let j = project_jacobian(&p);
        let h = 1e-6;
        for c in 0..3 {
            let mut dp = Vector3::zeros();
            dp[c] = h;
            let a = project(&(p + dp)).unwrap();
            let b = project(&(p - dp)).unwrap();
            let num = Vector3::new(a.x - b.x, a.y - b.y, a.depth - b.depth) / (2.0 * h);
            assert!((num - j.column(c)).norm() < 1e-7, "column {c}");
        }
        let jb = back_project_jacobian(&m);
        let mut k = [m; 6];
        k[0].x += h;
        k[1].x -= h;
        k[2].y += h;
        k[3].y -= h;
        k[4].depth += h;
        k[5].depth -= h;
        for c in 0..3 {
            let num = (back_project(&k[2 * c]) - back_project(&k[2 * c + 1])) / (2.0 * h);
            assert!((num - jb.column(c)).norm() < 1e-7, "column {c}");
        }
        // The two Jacobians are inverses.
        assert!((j * jb - Matrix3::identity()).norm() < 1e-10);
        assert!(project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn sigma_points_reproduce_the_measurement_covariance() {
        // In measurement space the seven points have the measurement as mean and exactly the
        // noise covariance; back-projected, their covariance approaches point_covariance when the
        // noise is small against the range.
        let m = Measurement {
            x: 0.1,
            y: 0.2,
            depth: 3.0,
        };
        let noise = Noise {
            sigma_image: 1e-4,
            sigma_depth: 1e-3,
        };
        let pts = sigma_points(&m, &noise);
        let mean: Vector3<f64> = pts.iter().zip(SIGMA_WEIGHTS).map(|(p, w)| p * w).sum();
        let cov: Matrix3<f64> = pts
            .iter()
            .zip(SIGMA_WEIGHTS)
            .map(|(p, w)| (p - mean) * (p - mean).transpose() * w)
            .sum();
        let want = point_covariance(&m, &noise);
        assert!((cov - want).norm() < 1e-3 * want.norm(), "{cov} vs {want}");
        assert!((SIGMA_WEIGHTS.iter().sum::<f64>() - 1.0).abs() < 1e-15);
    }
}
