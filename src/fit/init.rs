//! Initial curves and surfaces: a circle or the principal-axes ellipse of the data for closed
//! curves, a plane patch over the principal plane for surfaces, or a given control net.
//!
//! Closed curves are made by a least-squares fit of the control points to 64 samples per
//! control point of the target shape at parameters proportional to the angle, so any degree and
//! knot vector gives the circle (or ellipse) as closely as the spline can.

use nalgebra::{DMatrix, SVector, Vector2, Vector3};

use super::bspline::{BSplineCurve, BSplineSurface, KnotVector};
use super::engine::{check_spread, principal_axes};
use super::FitError;

/// A closed curve of `n` control points and `degree` (uniform periodic knots) approximating
/// the ellipse `centre + a cos θ · e1 + b sin θ · e2`, θ = 2πu.
pub fn ellipse(
    centre: Vector2<f64>,
    e1: Vector2<f64>,
    a: f64,
    b: f64,
    n: usize,
    degree: usize,
) -> Result<BSplineCurve<2>, FitError> {
    for (name, v) in [("semi-axis a", a), ("semi-axis b", b)] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(FitError::BadOption {
                name: "initial ellipse",
                value: format!("{name} = {v}"),
                why: "semi-axes must be positive and finite",
            });
        }
    }
    let e1 = e1.normalize();
    let e2 = Vector2::new(-e1.y, e1.x);
    let knots = KnotVector::periodic_uniform(n, degree)?;
    let m = 64 * n;
    let samples: Vec<(f64, Vector2<f64>)> = (0..m)
        .map(|j| {
            let u = j as f64 / m as f64;
            let t = std::f64::consts::TAU * u;
            (u, centre + e1 * (a * t.cos()) + e2 * (b * t.sin()))
        })
        .collect();
    let control = least_squares(&knots, &samples);
    BSplineCurve::new(knots, control)
}

/// A closed curve approximating the circle of `radius` around `centre`.
pub fn circle(
    centre: Vector2<f64>,
    radius: f64,
    n: usize,
    degree: usize,
) -> Result<BSplineCurve<2>, FitError> {
    ellipse(centre, Vector2::new(1.0, 0.0), radius, radius, n, degree)
}

/// The shape [`closed_curve_from_data`] starts from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum InitShape {
    /// A circle around the centroid with the RMS radius of the data, times `scale`.
    Circle,
    /// The ellipse of the data's principal axes (semi-axes `√2 σ`, which an ellipse sampled
    /// uniformly in angle has), times `scale`.
    Ellipse,
}

/// A closed curve from the data's centroid and principal axes, scaled by `scale` (> 1 starts
/// outside the data, as enclosing fits prefer).
///
/// # Errors
/// [`FitError::Collinear`] when the points lie on a line, [`FitError::TooFewPoints`] for
/// fewer than 3 points.
pub fn closed_curve_from_data(
    points: &[Vector2<f64>],
    shape: InitShape,
    scale: f64,
    n: usize,
    degree: usize,
) -> Result<BSplineCurve<2>, FitError> {
    if points.len() < 3 {
        return Err(FitError::TooFewPoints {
            points: points.len(),
            needed: 3,
        });
    }
    check_spread(points, "closed curve")?;
    let (c, axes, sd) = principal_axes(points);
    let e1 = Vector2::new(axes[(0, 0)], axes[(1, 0)]);
    match shape {
        InitShape::Circle => {
            let r = (sd[0] * sd[0] + sd[1] * sd[1]).sqrt();
            ellipse(c, e1, r * scale, r * scale, n, degree)
        }
        InitShape::Ellipse => ellipse(
            c,
            e1,
            std::f64::consts::SQRT_2 * sd[0] * scale,
            std::f64::consts::SQRT_2 * sd[1] * scale,
            n,
            degree,
        ),
    }
}

/// A flat patch of `nu × nv` control points (clamped uniform knots of `degree`) over the data's
/// principal plane, covering the data's extent there; the normal `x_u × x_v` is the direction of
/// least spread, oriented towards `+z` (or kept where it lies in the xy plane).
///
/// # Errors
/// [`FitError::Collinear`] when the points lie on a line.
pub fn plane_patch(
    points: &[Vector3<f64>],
    nu: usize,
    nv: usize,
    degree: usize,
) -> Result<BSplineSurface, FitError> {
    if points.len() < 3 {
        return Err(FitError::TooFewPoints {
            points: points.len(),
            needed: 3,
        });
    }
    check_spread(points, "surface")?;
    let (c, axes, sd) = principal_axes(points);
    let mut n: Vector3<f64> = axes.column(2).into();
    if n.z < 0.0 {
        n = -n;
    }
    // In-plane axes: the principal axes where the two spreads differ; where they are about
    // equal (a square patch) the principal axes are arbitrary, and the world x axis projected
    // into the plane (y where x is nearly normal to it) gives the patch that covers the data.
    let mut e1: Vector3<f64> = if sd[0] > 1.2 * sd[1] {
        axes.column(0).into()
    } else {
        let x = Vector3::x();
        let a = if x.dot(&n).abs() < 0.9 {
            x
        } else {
            Vector3::y()
        };
        (a - n * a.dot(&n)).normalize()
    };
    if e1.x < 0.0 || (e1.x == 0.0 && e1.y < 0.0) {
        e1 = -e1;
    }
    let e2 = n.cross(&e1);
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points {
        let v = p - c;
        for (k, e) in [e1, e2].iter().enumerate() {
            let t = v.dot(e);
            lo[k] = lo[k].min(t);
            hi[k] = hi[k].max(t);
        }
    }
    let ku = KnotVector::clamped_uniform(nu, degree)?;
    let kv = KnotVector::clamped_uniform(nv, degree)?;
    let (gu, gv) = (ku.greville(), kv.greville());
    let mut control = Vec::with_capacity(nu * nv);
    for &a in &gu {
        for &b in &gv {
            control
                .push(c + e1 * (lo[0] + a * (hi[0] - lo[0])) + e2 * (lo[1] + b * (hi[1] - lo[1])));
        }
    }
    BSplineSurface::new(ku, kv, control)
}

/// Control points minimising `Σ |x(uⱼ) − sⱼ|²` over the samples.
fn least_squares<const D: usize>(
    knots: &KnotVector,
    samples: &[(f64, SVector<f64, D>)],
) -> Vec<SVector<f64, D>> {
    let n = knots.len();
    let mut ata = DMatrix::<f64>::zeros(n, n);
    let mut atb = DMatrix::<f64>::zeros(n, D);
    for (u, s) in samples {
        let b = knots.eval(*u, 0);
        for i in 0..=knots.degree() {
            let ci = knots.index(b.first + i);
            for j in 0..=knots.degree() {
                let cj = knots.index(b.first + j);
                ata[(ci, cj)] += b.values[0][i] * b.values[0][j];
            }
            for d in 0..D {
                atb[(ci, d)] += b.values[0][i] * s[d];
            }
        }
    }
    // Dense Cholesky: n is the number of control points (tens), and the samples cover every
    // basis function, so AᵀA is positive definite.
    let sol = ata
        .cholesky()
        .map(|c| c.solve(&atb))
        .unwrap_or_else(|| DMatrix::zeros(n, D));
    (0..n)
        .map(|i| SVector::<f64, D>::from_fn(|d, _| sol[(i, d)]))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_init_is_close_to_the_circle() {
        let c = circle(Vector2::new(1.0, -2.0), 3.0, 16, 3).unwrap();
        for (_, x) in c.sample(200) {
            let r = (x - Vector2::new(1.0, -2.0)).norm();
            assert!((r - 3.0).abs() < 2e-3, "radius {r}");
        }
    }

    #[test]
    fn ellipse_from_data_recovers_the_axes() {
        let pts: Vec<_> = (0..400)
            .map(|i| {
                let t = i as f64 * std::f64::consts::TAU / 400.0;
                let (a, b) = (2.0 * t.cos(), 1.0 * t.sin());
                Vector2::new(0.5 + a * 0.8 - b * 0.6, -1.0 + a * 0.6 + b * 0.8)
            })
            .collect();
        let c = closed_curve_from_data(&pts, InitShape::Ellipse, 1.0, 16, 3).unwrap();
        let worst = c
            .sample(300)
            .iter()
            .map(|(_, x)| {
                pts.iter()
                    .map(|p| (p - x).norm())
                    .fold(f64::INFINITY, f64::min)
            })
            .fold(0.0, f64::max);
        assert!(worst < 0.03, "init ellipse {worst} from the data");
    }

    #[test]
    fn collinear_data_are_refused() {
        let pts: Vec<_> = (0..50)
            .map(|i| Vector2::new(i as f64, 2.0 * i as f64))
            .collect();
        assert!(matches!(
            closed_curve_from_data(&pts, InitShape::Circle, 1.0, 8, 3),
            Err(FitError::Collinear { .. })
        ));
        let pts3: Vec<_> = (0..50).map(|i| Vector3::new(i as f64, 0.0, 1.0)).collect();
        assert!(matches!(
            plane_patch(&pts3, 4, 4, 3),
            Err(FitError::Collinear { .. })
        ));
    }
}
