//! Fitting B-spline curves and surfaces to point clouds by minimising a local quadratic
//! approximant of the squared distance (Wang, Pottmann and Liu 2006; Flöry 2006), the same
//! idea the registration applies to rigid motions.
//!
//! A fit starts from an initial curve or surface ([`init`]) and repeats one *step*:
//! 1. **foot points** `fₖ = x(uₖ)` of every data point `pₖ`: the nearest of a dense sample of
//!    the curve (k-d tree), then Newton on `|x(u) − pₖ|²` with the parameter clamped to the
//!    domain (wrapped on closed curves), in parallel; for curves optionally on the GPU
//!    ([`FitOptions::backend`], [`gpu`]: the search in f32 there, each foot point polished in
//!    f64 on the host);
//! 2. **error terms** per data point, each a quadratic form `(x_c(uₖ) − pₖ)ᵀ Aₖ (x_c(uₖ) − pₖ)`
//!    in the control-point displacements `c` (see [`Method`]);
//! 3. **smoothing** `w_s ∫|x_c''|²` (thin-plate energy for surfaces), exact through the Gram
//!    matrix of the basis functions' second derivatives;
//! 4. the **step** `min ½cᵀHc + gᵀc`, with `H` from 2. and 3.: a Cholesky solve, or, with
//!    constraints (enclosing the data, forbidden regions), a QP solved by [`crate::qp`];
//! 5. **step control**: a proximal term `μ|c|²` (Levenberg–Marquardt) with an acceptance
//!    test on the *true* error: the moved curve's foot points are computed again, and the step
//!    is accepted when it lowers the exact ℓ1 penalty merit `f + ν/K Σ violations` (`f` the
//!    mean squared distance plus smoothing energy; the violations measured on the moved curve:
//!    distances of data points on the wrong side, depths of samples inside obstacles; `ν`
//!    kept above the QP multipliers). Otherwise `μ` grows tenfold and the step is solved
//!    again; accepted steps shrink it, down to a floor of `10⁻³` times `H`'s mean diagonal.
//!    Without it the constrained iteration can oscillate between two sets of active points,
//!    and far from the data TDM and SDM steps slide control points along the curve by
//!    hundreds of units.
//! 6. **projection**: after the fitting steps, while a constrained fit still violates its
//!    constraints (each fitting step leaves a violation second order in its length), up to two
//!    steps `min |c|²` subject to the linearised constraints (flagged in the history).
//!
//! # The sign convention of the squared-distance model
//! At a foot point `f` with unit tangent `t` and curvature `κ > 0` bending towards the unit
//! normal `N` (the centre of curvature is `f + N/κ`, radius `ρ = 1/κ`), let `d = (p − f)·N` be
//! the signed distance of the data point `p` *towards the centre of curvature*. The second-order
//! Taylor approximant of the squared distance to the curve at points `x` near `p` is
//! ```text
//! F(x) ≈ ((x − f)·N)² + d/(d − ρ) · ((x − f)·t)²       (2D; in 3D the whole normal plane)
//! ```
//! because the Hessian of `½F` is `I − t tᵀ/(1 − κd)`. Moving the curve by a displacement is,
//! to this order, moving `p` the other way, which gives the SDM error term with `x_c(u) − p` in
//! place of `x − f`. The tangential weight `d/(d − ρ) = −κd/(1 − κd)` lies in `(0, 1)` for
//! `d < 0` (the data point on the convex side, away from the centre) and is negative for
//! `0 < d < ρ`, where it is set to zero (the form must stay positive semidefinite): there the
//! SDM term is the TDM term. The weight is the one [`crate::metric::quadric_lambda`] computes
//! for the registration (`dκ ≤ 0`: `|dκ|/(1 + |dκ|)`), with `κd = (p − f)·x''/|x'|²` computed
//! from the derivatives directly. Surfaces use the principal frame: `d = (p − f)·n`, one weight
//! per principal direction with its own curvature (positive when bending towards `n`).
//! `fit::tests::sdm_model_matches_the_true_squared_distance_of_a_circle` and `..._sphere` check
//! the form against the exact squared distances and that the opposite sign does not.

pub mod bspline;
mod engine;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod init;
pub mod obstacle;
#[cfg(feature = "png")]
mod png;
mod shapes;

use serde::Serialize;
use thiserror::Error;

pub use bspline::{
    BSplineCurve, BSplineSurface, CurvePoint, KnotVector, PrincipalFrame, SurfacePoint,
};
pub use engine::{
    curve_foot_forms, curve_foot_points, curve_step_qp, fit_curve, fit_surface,
    surface_foot_points, CurveFit, FootForm, FootPoint, SurfaceFit,
};
pub use obstacle::{AaBox, Ball, FieldObstacle, Obstacle, ObstacleFoot, PointObstacle, Polygon};
#[cfg(feature = "png")]
pub use png::{render_curve_png, render_surface_png};

/// Why a fit cannot start or cannot go on.
#[derive(Debug, Error)]
pub enum FitError {
    /// Fewer data points than the spline has control points.
    #[error("{points} data points cannot determine a spline with {needed} control points")]
    TooFewPoints {
        /// Data points given.
        points: usize,
        /// Control points of the spline.
        needed: usize,
    },
    /// A data point, control point or option is NaN or infinite.
    #[error("{what} {index} is not finite")]
    NonFinite {
        /// "data point", "control point", ...
        what: &'static str,
        /// Its index.
        index: usize,
    },
    /// All data points lie on a line (or coincide): no closed curve or surface patch follows.
    #[error(
        "the {points} data points lie on a line (spread across it {spread:e} of {length:e} \
         along it): a {shape} needs two directions"
    )]
    Collinear {
        /// Number of points.
        points: usize,
        /// Standard deviation across the principal direction.
        spread: f64,
        /// Standard deviation along it.
        length: f64,
        /// "closed curve", "surface".
        shape: &'static str,
    },
    /// Some control points have no data point in their support (and no smoothing holds
    /// them): the control net is larger than the data supports.
    #[error(
        "control point {control} (and {others} others) has no data point in its support: the \
         control net is larger than the {points} data points support (use fewer control \
         points or a smoothing weight)"
    )]
    Unsupported {
        /// The first unsupported control point.
        control: usize,
        /// How many more there are.
        others: usize,
        /// Data points.
        points: usize,
    },
    /// The spline needs more control points for its degree.
    #[error("{given} control points are too few for degree {degree} (need {needed})")]
    TooFewControlPoints {
        /// Given.
        given: usize,
        /// Needed (`degree + 1`).
        needed: usize,
        /// The degree.
        degree: usize,
    },
    /// Degree outside `1..=7` (surfaces: `1..=3`).
    #[error("degree {degree} is not supported (curves 1 to 7, surfaces 1 to 3)")]
    BadDegree {
        /// The degree asked for.
        degree: usize,
    },
    /// Knots that do not form a valid knot vector.
    #[error("bad knots: {why}")]
    BadKnots {
        /// What is wrong.
        why: String,
    },
    /// Control points and knots disagree.
    #[error("{given} control points given, the knots have {expected}")]
    ControlCount {
        /// Given.
        given: usize,
        /// Expected.
        expected: usize,
    },
    /// An obstacle that is not a region.
    #[error("bad obstacle: {why}")]
    BadObstacle {
        /// What is wrong.
        why: String,
    },
    /// An option out of range.
    #[error("option {name} = {value}: {why}")]
    BadOption {
        /// The option.
        name: &'static str,
        /// Its value.
        value: String,
        /// What it must be.
        why: &'static str,
    },
    /// The constrained step has no solution: the constraints exclude each other.
    #[error("the constraints of step {iteration} are infeasible: {source}")]
    Infeasible {
        /// The fitting step (0-based).
        iteration: usize,
        /// The QP's report.
        source: crate::qp::QpError,
    },
    /// The step's system is singular even with the proximal term.
    #[error("the step's system at iteration {iteration} is singular: {why}")]
    Singular {
        /// The fitting step.
        iteration: usize,
        /// The solver's report.
        why: String,
    },
}

/// Which quadratic approximant of the squared distance each data point contributes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Point distance minimisation `|x_c(u) − p|²` (the foot point moves with the curve; slow
    /// near the curve, the classical parameter-correction scheme).
    Pdm,
    /// Tangent distance minimisation `((x_c(u) − p)·n)²` (Gauss–Newton on the distance; fast
    /// near the curve, unstable far from it or where the curvature is high).
    Tdm,
    /// Squared distance minimisation: the curvature-aware second-order approximant (see the
    /// module docs); TDM on the concave side, between TDM and PDM on the convex side.
    #[default]
    Sdm,
}

impl std::str::FromStr for Method {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "pdm" => Ok(Self::Pdm),
            "tdm" => Ok(Self::Tdm),
            "sdm" => Ok(Self::Sdm),
            _ => Err(crate::error::Error::InvalidInput(format!(
                "unknown method '{s}' (expected sdm, tdm or pdm)"
            ))),
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Pdm => "pdm",
            Self::Tdm => "tdm",
            Self::Sdm => "sdm",
        })
    }
}

/// Which side of the fit the data must stay on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Enclose {
    /// Closed curves: every data point inside (the fit is an outer boundary). Open curves and
    /// surfaces: every point on the side opposite the normal (left normal `(−x'_y, x'_x)`,
    /// `x_u × x_v`): "below".
    Outer,
    /// Closed curves: every data point outside (an inner boundary). Open curves and surfaces:
    /// every point on the normal's side: "above".
    Inner,
}

impl std::str::FromStr for Enclose {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "outer" | "below" => Ok(Self::Outer),
            "inner" | "above" => Ok(Self::Inner),
            _ => Err(crate::error::Error::InvalidInput(format!(
                "unknown side '{s}' (expected outer or inner; below or above for surfaces)"
            ))),
        }
    }
}

/// Settings of [`fit_curve`] and [`fit_surface`].
///
/// `#[non_exhaustive]`: outside d2reg start from `FitOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Debug, Serialize)]
#[non_exhaustive]
pub struct FitOptions {
    /// The error term.
    pub method: Method,
    /// Smoothing weight `w_s` of the bending (thin-plate) energy, relative to the mean squared
    /// distance (the objective is `mean dₖ² + w_s ∫|x''|²`, parameters in the knots' units).
    pub smoothing: f64,
    /// Factor applied to `w_s` after each step (`1` keeps it; `0.5` halves it per step).
    pub smoothing_decay: f64,
    /// Step limit.
    pub max_iterations: usize,
    /// Stop when a step lowers the merit by less than this fraction.
    pub tolerance: f64,
    /// Keep the data on one side of the fit.
    pub enclose: Option<Enclose>,
    /// Start enclosing fits without their constraints, and add them once an unconstrained
    /// step lowers the objective by less than 10% (or none lowers it). The linearised
    /// constraints hold only at the data points' foot parameters; a first step from far away
    /// (a circle of radius 3 around the ellipse) moved the curve by 2 units, folded it into a
    /// loop between constrained parameters, and the fit never left it. Near the data the steps
    /// that enforce the constraints are small and their linearisation good.
    pub enclose_warmup: bool,
    /// Samples of the fit closer than this to an obstacle get a constraint (`ε_d`).
    pub obstacle_margin: f64,
    /// Curve samples per knot span (per direction for surfaces) for the foot-point search and
    /// the obstacle constraints.
    pub samples_per_span: usize,
    /// Constraint violation tolerated by the step control and the convergence test, relative
    /// to the data's RMS radius about their centroid.
    pub violation_tolerance: f64,
    /// Where curve foot points are computed: the CPU pass, or the GPU stage
    /// (`shaders/fit_foot_points.wgsl`, [`gpu`]; curves only). `Auto` takes a hardware GPU
    /// when there is one, as the registration does. The default is the CPU: the GPU stage has
    /// been measured only on lavapipe, where it is slower than the CPU pass on the same cores
    /// (BENCHMARKS.md, "Curve and surface fitting"), and not yet on a hardware GPU, so there
    /// is no measured case in which it is the faster choice.
    pub backend: crate::BackendChoice,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            method: Method::Sdm,
            smoothing: 0.0,
            smoothing_decay: 1.0,
            max_iterations: 20,
            tolerance: 1e-7,
            enclose: None,
            enclose_warmup: true,
            obstacle_margin: 0.05,
            samples_per_span: 16,
            violation_tolerance: 1e-9,
            backend: crate::BackendChoice::Cpu,
        }
    }
}

crate::options::setters!(FitOptions {
    method: Method,
    smoothing: f64,
    smoothing_decay: f64,
    max_iterations: usize,
    tolerance: f64,
    enclose_warmup: bool,
    obstacle_margin: f64,
    samples_per_span: usize,
    violation_tolerance: f64,
    backend: crate::BackendChoice,
} optional {
    enclose: Enclose,
});

impl FitOptions {
    pub(crate) fn check(&self) -> Result<(), FitError> {
        let bad = |name, value: f64, why| {
            Err(FitError::BadOption {
                name,
                value: value.to_string(),
                why,
            })
        };
        if !(self.smoothing >= 0.0 && self.smoothing.is_finite()) {
            return bad("smoothing", self.smoothing, "must be finite and ≥ 0");
        }
        if !(self.smoothing_decay > 0.0 && self.smoothing_decay <= 1.0) {
            return bad("smoothing_decay", self.smoothing_decay, "must be in (0, 1]");
        }
        if !(self.tolerance >= 0.0 && self.tolerance.is_finite()) {
            return bad("tolerance", self.tolerance, "must be finite and ≥ 0");
        }
        if !(self.obstacle_margin >= 0.0 && self.obstacle_margin.is_finite()) {
            return bad(
                "obstacle_margin",
                self.obstacle_margin,
                "must be finite and ≥ 0",
            );
        }
        if self.samples_per_span < 2 || self.samples_per_span > 1000 {
            return bad(
                "samples_per_span",
                self.samples_per_span as f64,
                "must be in 2..=1000",
            );
        }
        if !(self.violation_tolerance >= 0.0 && self.violation_tolerance.is_finite()) {
            return bad(
                "violation_tolerance",
                self.violation_tolerance,
                "must be finite and ≥ 0",
            );
        }
        Ok(())
    }
}

/// One step of a fit, as the history reports it.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct IterationReport {
    /// Step number (0 is the initial curve, before any step).
    pub iteration: usize,
    /// RMS distance of the data from the fit (true foot points).
    pub rms_distance: f64,
    /// Largest distance of a data point from the fit.
    pub max_distance: f64,
    /// The objective the step control decreases: mean squared distance plus the smoothing
    /// energy times its weight.
    pub merit: f64,
    /// Smoothing weight in force.
    pub smoothing: f64,
    /// Largest distance of a data point on the wrong side (enclosing fits; 0 otherwise).
    pub enclose_violation: f64,
    /// Deepest penetration of a fit sample into an obstacle (0 when none).
    pub obstacle_violation: f64,
    /// Constraints in the step's QP.
    pub constraints: usize,
    /// Of them, active at the solution.
    pub active: usize,
    /// QP iterations (adds plus drops).
    pub qp_iterations: usize,
    /// The proximal weight `μ` of the accepted step, relative to `H`'s mean diagonal.
    pub proximal: f64,
    /// Step solves tried (1 when the first was accepted).
    pub trials: usize,
    /// Largest control-point displacement of the step.
    pub step: f64,
    /// Whether this was a projection step (after the fitting steps, while the constraints are
    /// violated: the least control-point motion that satisfies the linearised constraints).
    pub projection: bool,
}

/// Why a fit stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// A step lowered the merit by less than the tolerance.
    Converged,
    /// No step lowered the merit, even with a large proximal term (a local minimum).
    NoDecrease,
    /// The step limit was reached.
    MaxIterations,
}

/// The tangential weight of the SDM term for `κd` (curvature times the signed distance
/// towards the centre of curvature): `−κd/(1 − κd)` for `κd < 0`, else 0. Equal to
/// [`crate::metric::quadric_lambda`] in f64.
#[inline]
pub fn sdm_weight(kappa_d: f64) -> f64 {
    if kappa_d <= 0.0 {
        let a = -kappa_d;
        a / (1.0 + a)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Vector2, Vector3};

    /// The squared-distance model F(x) ≈ ((x−f)·N)² + λ_signed((x−f)·t)² at p = f + dN, with
    /// the unclamped `λ = d/(d − ρ)`, against the exact squared distance of a circle of radius
    /// ρ: the error is third order in |x − p|, and the wrong sign is off at second order.
    #[test]
    fn sdm_model_matches_the_true_squared_distance_of_a_circle() {
        let rho = 1.5;
        // Circle centred at (0, ρ) through f = 0: t = (1, 0), N = (0, 1) towards the centre.
        let dist2 = |x: Vector2<f64>| ((x - Vector2::new(0.0, rho)).norm() - rho).powi(2);
        for &d in &[-0.6, -0.2, 0.3, 0.9] {
            let p = Vector2::new(0.0, d);
            let lam = d / (d - rho);
            // The same λ through the κd form used by the fits.
            let kd = d / rho;
            if d < 0.0 {
                assert!((sdm_weight(kd) - lam).abs() < 1e-15);
                assert!(
                    (crate::metric::quadric_lambda(d as f32, 1.0 / rho as f32) as f64 - lam).abs()
                        < 1e-6
                );
            } else {
                assert_eq!(sdm_weight(kd), 0.0);
            }
            let model = |x: Vector2<f64>, l: f64| x.y.powi(2) + l * x.x.powi(2);
            let mut prev: Option<(f64, f64)> = None;
            for &h in &[0.04, 0.02, 0.01] {
                let mut worst: f64 = 0.0;
                let mut worst_flipped: f64 = 0.0;
                for k in 0..16 {
                    let a = k as f64 * std::f64::consts::PI / 8.0;
                    let x = p + Vector2::new(a.cos(), a.sin()) * h;
                    worst = worst.max((model(x, lam) - dist2(x)).abs());
                    let flipped = -d / (-d - rho);
                    worst_flipped = worst_flipped.max((model(x, flipped) - dist2(x)).abs());
                }
                // Third-order terms scale with 1/(distance to the centre of curvature).
                let bound = 2.0 * h.powi(3) / rho.min(rho - d);
                assert!(worst < bound, "d={d} h={h}: error {worst} (bound {bound})");
                assert!(
                    worst_flipped > 10.0 * worst,
                    "d={d} h={h}: the flipped sign fits too"
                );
                if let Some((ph, pw)) = prev {
                    assert!(worst < pw * (h / ph).powi(2), "d={d}: not third order");
                }
                prev = Some((h, worst));
            }
        }
    }

    /// The same for a sphere: both principal directions with the radius's weight.
    #[test]
    fn sdm_model_matches_the_true_squared_distance_of_a_sphere() {
        let rho = 0.8;
        let c = Vector3::new(0.0, 0.0, rho);
        let dist2 = |x: Vector3<f64>| ((x - c).norm() - rho).powi(2);
        for &d in &[-0.5, -0.1, 0.2, 0.6] {
            let p = Vector3::new(0.0, 0.0, d);
            // Curvature towards n = +z is +1/ρ; κd with d along n.
            let kd = d / rho;
            let lam = -kd / (1.0 - kd);
            if d < 0.0 {
                assert!((sdm_weight(kd) - lam).abs() < 1e-15);
            }
            let model = |x: Vector3<f64>, l: f64| x.z.powi(2) + l * (x.x.powi(2) + x.y.powi(2));
            let h = 0.01;
            let mut worst: f64 = 0.0;
            let mut flipped: f64 = 0.0;
            for k in 0..26 {
                let (a, b) = (k as f64 * 0.7, k as f64 * 1.3);
                let x = p + Vector3::new(a.cos() * b.sin(), a.sin() * b.sin(), b.cos()) * h;
                worst = worst.max((model(x, lam) - dist2(x)).abs());
                let lf = kd / (1.0 + kd);
                flipped = flipped.max((model(x, lf) - dist2(x)).abs());
            }
            let bound = 2.0 * h.powi(3) / rho.min(rho - d);
            assert!(worst < bound, "d={d}: {worst} (bound {bound})");
            assert!(flipped > 10.0 * worst, "d={d}: the flipped sign fits too");
        }
    }
}
