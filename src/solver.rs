//! The host solve: damped Gauss–Newton (Levenberg–Marquardt) steps on SE(3) from the reduced
//! normal equations, degree-of-freedom masks, and the degeneracy report.

use nalgebra::{DMatrix, DVector, Matrix6, SymmetricEigen, Vector6};
use serde::Serialize;

use crate::stage::LinearSystem;

/// Which of the six degrees of freedom `(ωx, ωy, ωz, vx, vy, vz)` are estimated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct DofMask(pub [bool; 6]);

impl Default for DofMask {
    fn default() -> Self {
        Self::ALL
    }
}

impl DofMask {
    /// All six.
    pub const ALL: DofMask = DofMask([true; 6]);
    /// Planar registration: rotation about z and translation in x, y (θ, tx, ty).
    pub const PLANAR: DofMask = DofMask([false, false, true, true, true, false]);
    /// Translation only.
    pub const TRANSLATION: DofMask = DofMask([false, false, false, true, true, true]);

    fn active(&self) -> Vec<usize> {
        (0..6).filter(|&i| self.0[i]).collect()
    }
}

/// How well the normal equations determine the pose.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Degeneracy {
    /// Eigenvalues of the scaled information matrix over the active degrees of freedom, ascending.
    /// Rotations are scaled by the model's extent so that all six have units of length².
    pub eigenvalues: Vec<f64>,
    /// Largest over smallest eigenvalue (infinite if the smallest is zero).
    pub condition: f64,
    /// Unit directions (in `(ω·extent, v)` coordinates) whose eigenvalue is below
    /// `largest / weak_ratio`: the motions the data barely constrains.
    pub weak_directions: Vec<[f64; 6]>,
}

/// Eigen-analysis of `h` restricted to the active degrees of freedom. `extent` scales the
/// rotation block so that rotation and translation are comparable.
pub fn degeneracy(h: &Matrix6<f64>, mask: &DofMask, extent: f64, weak_ratio: f64) -> Degeneracy {
    let act = mask.active();
    let n = act.len();
    if n == 0 || !h.iter().all(|v| v.is_finite()) {
        return Degeneracy {
            condition: f64::INFINITY,
            ..Default::default()
        };
    }
    let s = |i: usize| if i < 3 { 1.0 / extent.max(1e-12) } else { 1.0 };
    let m = DMatrix::from_fn(n, n, |a, b| h[(act[a], act[b])] * s(act[a]) * s(act[b]));
    let eig = SymmetricEigen::new(m);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let vals: Vec<f64> = order.iter().map(|&i| eig.eigenvalues[i].max(0.0)).collect();
    let max = *vals.last().unwrap_or(&0.0);
    let min = vals[0];
    let condition = if min > 0.0 { max / min } else { f64::INFINITY };
    let weak_directions = order
        .iter()
        .filter(|&&i| eig.eigenvalues[i] * weak_ratio < max || max == 0.0)
        .map(|&i| {
            let mut d = [0.0; 6];
            for (a, &dof) in act.iter().enumerate() {
                d[dof] = eig.eigenvectors[(a, i)];
            }
            d
        })
        .collect();
    Degeneracy {
        eigenvalues: vals,
        condition,
        weak_directions,
    }
}

/// One damped Gauss–Newton step: solves `(H + λ diag(H) + ε I) δ = −b` over the active
/// degrees of freedom (inactive ones stay 0). Marquardt's scaling by `diag(H)` makes the damping
/// independent of units; the tiny `ε` keeps a rank-deficient `H` (a plane, a corridor) solvable,
/// so that weak directions get a zero step instead of noise. Never returns NaN: a system that
/// cannot be solved gives a zero step.
///
/// # Example
/// The registration loop driven by hand with the stage API (`examples/stage_loop.rs` runs it
/// on real scans, with a coarse-to-fine schedule): a model and its field, the data points on a
/// backend, then linearize, solve and retract until the pose settles.
/// ```
/// use std::sync::Arc;
/// use d2reg::cpu::CpuBackend;
/// use d2reg::field::{FieldOptions, Model};
/// use d2reg::solver::{solve_step, DofMask};
/// use d2reg::nalgebra::{Isometry3, Translation3, Vector6};
/// use d2reg::{se3, synthetic, Backend, LinearizeParams, Metric, RobustKernel};
///
/// let target = synthetic::model(60);
/// let motion = se3::exp(&Vector6::new(0.03, 0.0, 0.02, 0.02, 0.0, 0.0));
/// let source = synthetic::scan(2000, -0.5, 0.0, &motion, 2);
/// // The field frame: the model's points are stored relative to `c`; the data goes in the
/// // same frame, so the pose maps data-frame points into the field frame.
/// let model = Arc::new(Model::from_cloud(&target)?);
/// let c = target.origin() + model.center.as_dvec3();
/// let points: Vec<d2reg::glam::Vec3> =
///     (0..source.len()).map(|i| (source.world(i) - c).as_vec3()).collect();
/// let mut backend = CpuBackend::new(None)?;
/// backend.set_data(&points)?;
/// let max_distance = 0.1;
/// let opts = FieldOptions {
///     cell: 2.0 * model.spacing().unwrap(),
///     band: max_distance,
///     max_bytes: 1 << 28,
/// };
/// let field = backend.build_field(model.clone(), &opts)?;
/// let mut pose = Isometry3::identity();
/// for _ in 0..30 {
///     let n = points.len() as u32;
///     let params =
///         LinearizeParams::new(&pose, max_distance, Metric::Plane, RobustKernel::None, 1.0, n);
///     let system = backend.linearize(&field, &params)?;
///     pose = se3::retract(&pose, &solve_step(&system, &DofMask::ALL, 1e-6));
/// }
/// // Back to world coordinates: T_target_source = Trans(c) · pose · Trans(−c).
/// let shift = Translation3::new(c.x, c.y, c.z);
/// let found = shift * pose * shift.inverse();
/// let (rot, trans) = se3::distance(&found, &motion.inverse());
/// assert!(rot < 1e-4 && trans < 1e-4, "{rot} rad, {trans}");
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn solve_step(sys: &LinearSystem, mask: &DofMask, lambda: f64) -> Vector6<f64> {
    let act = mask.active();
    let n = act.len();
    let mut out = Vector6::zeros();
    if n == 0 {
        return out;
    }
    let hmax = act.iter().map(|&i| sys.h[(i, i)]).fold(0.0f64, f64::max);
    let eps = hmax * 1e-12 + 1e-300;
    let a = DMatrix::from_fn(n, n, |r, c| {
        let v = sys.h[(act[r], act[c])];
        if r == c {
            v + lambda * v + eps
        } else {
            v
        }
    });
    let rhs = DVector::from_fn(n, |r, _| -sys.b[act[r]]);
    let sol = match a.clone().cholesky() {
        Some(ch) => ch.solve(&rhs),
        None => match a.lu().solve(&rhs) {
            Some(s) => s,
            None => return out,
        },
    };
    if sol.iter().all(|v| v.is_finite()) {
        for (k, &i) in act.iter().enumerate() {
            out[i] = sol[k];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sys_from(h: Matrix6<f64>, b: Vector6<f64>) -> LinearSystem {
        LinearSystem {
            h,
            b,
            cost: 0.0,
            inliers: 10,
            sq_dist: 0.0,
        }
    }

    #[test]
    fn undamped_step_solves_the_normal_equations() {
        let a =
            Matrix6::from_fn(|i, j| ((i * 7 + j * 3) % 5) as f64 + if i == j { 6.0 } else { 0.0 });
        let h = a.transpose() * a;
        let b = Vector6::new(1.0, -2.0, 0.5, 3.0, 0.0, -1.0);
        let d = solve_step(&sys_from(h, b), &DofMask::ALL, 0.0);
        assert!((h * d + b).norm() < 1e-9 * b.norm());
    }

    #[test]
    fn masked_and_degenerate_systems_give_finite_steps() {
        // A plane z = 0 observed by point-to-plane: only ωx, ωy, vz are constrained.
        let mut h = Matrix6::zeros();
        for &(i, v) in &[(0usize, 2.0), (1, 3.0), (5, 10.0)] {
            h[(i, i)] = v;
        }
        let b = Vector6::new(0.1, 0.2, 0.0, 0.0, 0.0, -1.0);
        let d = solve_step(&sys_from(h, b), &DofMask::ALL, 1e-3);
        assert!(d.iter().all(|v| v.is_finite()));
        assert!(
            d[2].abs() + d[3].abs() + d[4].abs() < 1e-12,
            "weak directions must not move: {d}"
        );
        let rep = degeneracy(&h, &DofMask::ALL, 1.0, 1e6);
        assert_eq!(rep.weak_directions.len(), 3);
        assert!(rep.condition.is_infinite());
        // The planar mask leaves only θ, tx, ty; the other entries are zero.
        let d = solve_step(
            &sys_from(Matrix6::identity(), Vector6::repeat(1.0)),
            &DofMask::PLANAR,
            0.0,
        );
        assert_eq!([d[0], d[1], d[5]], [0.0; 3]);
        assert!((d[2] + 1.0).abs() < 1e-9);
    }

    #[test]
    fn nan_systems_give_zero_steps() {
        let mut h = Matrix6::identity();
        h[(0, 0)] = f64::NAN;
        let d = solve_step(&sys_from(h, Vector6::repeat(1.0)), &DofMask::ALL, 0.0);
        assert!(d.iter().all(|v| v.is_finite()));
    }
}
