//! The maximum-likelihood estimator of the cameras' poses: with a depth, every synchronised
//! observation is a 3-D point in each camera's frame, so the poses follow from a bundle
//! adjustment over the cameras and the object's positions.
//!
//! **Unknowns.** `X_c = ᶜT_0` (camera-c-from-camera-0) for cameras `c ≥ 1` (camera 0 is the world
//! frame, the gauge), and the object's position `P_s` in camera 0's frame at every step seen by
//! at least two cameras (a step seen by one camera only fits exactly and says nothing about the
//! poses, so it is left out).
//!
//! **Cost.** `Σ ρ(|e|²)` over every observation, `e = W^½ (h(X_c P_s) − ζ)` with
//! `h(p) = (p_x/p_z, p_y/p_z, |p|)` and `W = diag(σ_image⁻², σ_image⁻², σ_depth⁻²)`: the negative
//! log-likelihood of the noise model of [`super::sensor`] (`ρ` the identity; Huber or Cauchy for
//! outliers, [`Robust`]).
//!
//! **Solver.** Levenberg-Marquardt on SE(3) with the engine's convention ([`crate::se3`]: left
//! increments `X ← Exp(ξ) X`, `ξ = (ω, v)`, so `∂(X P)/∂ξ = [−[p]× I]`). The normal equations
//! have one 3x3 block per step on the points' side: the points are eliminated (Schur
//! complement), the reduced camera system (6 (n−1) unknowns) is solved by Cholesky, and the
//! points are recovered by back-substitution, so an iteration costs O(observations).
//!
//! **Initialisation.** Per pair, weighted Kabsch ([`crate::kabsch`]) of the back-projected points
//! at common steps, with weights `1 / (tr Σ_i + tr Σ_j)` from the anisotropic covariances of
//! [`super::sensor::point_covariance`]; the cameras are chained from camera 0 along the pairs with
//! the most common steps (a maximum spanning tree), and the points start as the
//! inverse-covariance-weighted fusion of every camera's back-projection.
//!
//! **Covariance.** At the solution the inverse of the reduced camera system is the marginal
//! covariance of the camera increments (the points marginalised); a relative pose
//! `ⁱT_j = X_i X_j⁻¹` moves by `ξ_i − Ad(ⁱT_j) ξ_j`, which gives its 6x6 covariance (left
//! increments of `ⁱT_j`, rotation first).

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Matrix6, Point3, Vector3, Vector6};

use super::error::CamerasError;
use super::observations::Observations;
use super::sensor::{back_project, point_covariance, project_jacobian, Noise};
use super::RelativePose;

/// A robust kernel on the whitened squared error of one observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Robust {
    /// None: the Gaussian maximum likelihood.
    None,
    /// Huber with threshold `k` on `|e|` (whitened units).
    Huber(f64),
    /// Cauchy with scale `k`.
    Cauchy(f64),
}

impl Robust {
    /// `(ρ(s), ρ'(s))` at `s = |e|²`.
    fn eval(self, s: f64) -> (f64, f64) {
        match self {
            Robust::None => (s, 1.0),
            Robust::Huber(k) => {
                let r = s.sqrt();
                if r <= k {
                    (s, 1.0)
                } else {
                    (2.0 * k * r - k * k, k / r)
                }
            }
            Robust::Cauchy(k) => {
                let c = k * k;
                (c * (1.0 + s / c).ln(), 1.0 / (1.0 + s / c))
            }
        }
    }
}

/// Options of the maximum-likelihood solve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MlOptions {
    /// The noise model.
    pub noise: Noise,
    /// The robust kernel ([`Robust::None`]: exact maximum likelihood under Gaussian noise).
    pub robust: Robust,
    /// Iteration cap.
    pub max_iterations: usize,
    /// Stop when the relative decrease of the cost falls below this.
    pub tolerance: f64,
}

impl Default for MlOptions {
    fn default() -> Self {
        Self {
            noise: Noise {
                sigma_image: 0.05,
                sigma_depth: 0.2,
            },
            robust: Robust::None,
            max_iterations: 100,
            tolerance: 1e-10,
        }
    }
}

/// The solution.
#[derive(Clone, Debug)]
pub struct MlSolution {
    /// `⁰T_c` (camera-0-from-camera-c) for every camera, camera 0 the identity.
    pub poses: Vec<Isometry3<f64>>,
    /// The starting poses (`⁰T_c`): the weighted Kabsch chain, or what the caller gave.
    pub initial: Vec<Isometry3<f64>>,
    /// Marginal covariance of the increments of `X_c = ᶜT_0`, `c = 1..n`, `6 (n−1)` square.
    pub covariance: DMatrix<f64>,
    /// Final cost `Σ ρ(|e|²)` (twice the negative log-likelihood up to a constant).
    pub cost: f64,
    /// The initial cost.
    pub initial_cost: f64,
    /// Iterations run.
    pub iterations: usize,
    /// Whether the relative decrease fell below the tolerance before the cap.
    pub converged: bool,
    /// Steps (object positions) in the problem.
    pub points: usize,
    /// Observations in the problem.
    pub observations: usize,
}

impl MlSolution {
    /// `ⁱT_j` with its covariance (left increments of `ⁱT_j`).
    pub fn relative(&self, i: usize, j: usize) -> RelativePose {
        let x = |c: usize| self.poses[c].inverse();
        let t = x(i) * self.poses[j];
        let ad = crate::se3::adjoint(&t);
        // ξ_T = J [ξ_1; …; ξ_{n-1}], J = [… I at i … −Ad at j …].
        let m = self.poses.len() - 1;
        let mut jac = DMatrix::zeros(6, 6 * m);
        if i > 0 {
            jac.view_mut((0, 6 * (i - 1)), (6, 6))
                .copy_from(&Matrix6::identity());
        }
        if j > 0 {
            let cur = jac.view((0, 6 * (j - 1)), (6, 6)).clone_owned();
            jac.view_mut((0, 6 * (j - 1)), (6, 6))
                .copy_from(&(cur - ad));
        }
        let cov = &jac * &self.covariance * jac.transpose();
        let mut c6 = Matrix6::zeros();
        c6.copy_from(&cov);
        RelativePose {
            transform: t,
            covariance: c6,
        }
    }
}

/// Initial poses `⁰T_c` by weighted Kabsch along a maximum spanning tree of common steps.
///
/// # Errors
/// Those of [`Observations::check_connected`], and [`CamerasError::InvalidParameter`] when
/// the common points of a pair are degenerate (all on one line).
pub fn initial_poses(obs: &Observations, noise: &Noise) -> Result<Vec<Isometry3<f64>>, CamerasError> {
    obs.check_connected()?;
    let n = obs.n_cameras;
    let mut poses: Vec<Option<Isometry3<f64>>> = vec![None; n];
    poses[0] = Some(Isometry3::identity());
    // Prim's algorithm on the number of common steps.
    for _ in 1..n {
        let mut best: Option<(usize, usize, usize)> = None;
        for a in (0..n).filter(|&a| poses[a].is_some()) {
            for b in (0..n).filter(|&b| poses[b].is_none()) {
                let k = obs.common(a, b);
                if k >= 3 && best.is_none_or(|(_, _, kb)| k > kb) {
                    best = Some((a, b, k));
                }
            }
        }
        let (a, b, _) = best.expect("check_connected: every camera is reachable");
        let a_t_b = pair_kabsch(obs, noise, a, b)?;
        poses[b] = Some(poses[a].expect("in the tree") * a_t_b);
    }
    Ok(poses.into_iter().map(|p| p.expect("every camera placed")).collect())
}

/// `ᵃT_b` from the common steps of cameras `a` and `b` by weighted Kabsch.
fn pair_kabsch(
    obs: &Observations,
    noise: &Noise,
    a: usize,
    b: usize,
) -> Result<Isometry3<f64>, CamerasError> {
    let mut pa = Vec::new();
    let mut pb = Vec::new();
    let mut w = Vec::new();
    for row in &obs.at {
        if let (Some(za), Some(zb)) = (row[a], row[b]) {
            pa.push(Point3::from(back_project(&za)));
            pb.push(Point3::from(back_project(&zb)));
            let t = point_covariance(&za, noise).trace() + point_covariance(&zb, noise).trace();
            w.push(1.0 / t.max(1e-18));
        }
    }
    crate::kabsch::kabsch(&pb, &pa, Some(&w)).map_err(|e| {
        CamerasError::InvalidParameter(format!(
            "cameras {a} and {b}: their common observations do not fix a pose: {e}"
        ))
    })
}

/// The whole estimate: [`initial_poses`], then [`refine`].
///
/// # Errors
/// Those of [`initial_poses`] and [`refine`].
pub fn estimate(obs: &Observations, opts: &MlOptions) -> Result<MlSolution, CamerasError> {
    opts.noise.check().map_err(CamerasError::InvalidParameter)?;
    let init = initial_poses(obs, &opts.noise)?;
    refine(obs, &init, opts)
}

/// One observation in the problem: camera, point index, whitened measurement.
struct Obs {
    camera: usize,
    point: usize,
    z: Vector3<f64>,
}

/// The residual of an observation at `p` (camera frame): whitened error, or `None` behind the
/// camera.
fn residual(p: &Vector3<f64>, z: &Vector3<f64>, w: &Vector3<f64>) -> Option<Vector3<f64>> {
    if !(p.z > 1e-9) {
        return None;
    }
    let h = Vector3::new(p.x / p.z, p.y / p.z, p.norm());
    Some((h - z).component_mul(w))
}

/// Refines poses `⁰T_c` (camera 0 the identity; from [`initial_poses`], the particle filter, or
/// elsewhere) to the maximum-likelihood solution.
///
/// # Errors
/// [`CamerasError::InvalidParameter`] when `initial` does not have one pose per camera, when
/// the initial poses put an observed object behind a camera everywhere, or when the reduced
/// system is singular (a camera whose observations do not fix its pose); those of
/// [`Observations::check_connected`].
pub fn refine(
    obs: &Observations,
    initial: &[Isometry3<f64>],
    opts: &MlOptions,
) -> Result<MlSolution, CamerasError> {
    opts.noise.check().map_err(CamerasError::InvalidParameter)?;
    obs.check_connected()?;
    let n = obs.n_cameras;
    if initial.len() != n {
        return Err(CamerasError::InvalidParameter(format!(
            "{} initial poses for {n} cameras",
            initial.len()
        )));
    }
    let w = Vector3::new(
        1.0 / opts.noise.sigma_image,
        1.0 / opts.noise.sigma_image,
        1.0 / opts.noise.sigma_depth,
    );
    // X_c = ᶜT_0, with X_0 pinned to the identity.
    let anchor = initial[0].inverse();
    let mut x: Vec<Isometry3<f64>> = initial.iter().map(|p| p.inverse() * anchor.inverse()).collect();
    x[0] = Isometry3::identity();
    // Points: steps seen by two or more cameras, fused from the initial poses.
    let mut list = Vec::new();
    let mut points = Vec::new();
    for row in &obs.at {
        if row.iter().filter(|m| m.is_some()).count() < 2 {
            continue;
        }
        let mut info = Matrix3::zeros();
        let mut rhs = Vector3::zeros();
        for (c, m) in row.iter().enumerate() {
            let Some(m) = m else { continue };
            let xi = x[c].inverse();
            let r = xi.rotation.to_rotation_matrix().into_inner();
            let cov = r * point_covariance(m, &opts.noise) * r.transpose();
            let inv = cov.try_inverse().unwrap_or_else(Matrix3::identity);
            info += inv;
            rhs += inv * (xi * Point3::from(back_project(m))).coords;
            list.push(Obs {
                camera: c,
                point: points.len(),
                z: Vector3::new(m.x, m.y, m.depth),
            });
        }
        let p = info.try_inverse().map(|i| i * rhs).unwrap_or(rhs);
        points.push(p);
    }
    let m = n - 1;
    let cost_of = |x: &[Isometry3<f64>], pts: &[Vector3<f64>]| -> f64 {
        let mut c = 0.0;
        for o in &list {
            let p = x[o.camera] * Point3::from(pts[o.point]);
            match residual(&p.coords, &o.z, &w) {
                Some(e) => c += opts.robust.eval(e.norm_squared()).0,
                None => return f64::INFINITY,
            }
        }
        c
    };
    let initial_cost = cost_of(&x, &points);
    if !initial_cost.is_finite() {
        return Err(CamerasError::InvalidParameter(
            "the initial poses put an observed object behind a camera".into(),
        ));
    }
    let mut cost = initial_cost;
    let mut lambda = 1e-4;
    let mut iterations = 0;
    let mut converged = false;
    let mut reduced = DMatrix::zeros(6 * m, 6 * m);
    while iterations < opts.max_iterations {
        iterations += 1;
        let (hcc, bc, hpp, bp, hcp) = normal_equations(&list, &x, &points, &w, opts.robust, m);
        let mut improved = false;
        for _ in 0..12 {
            let step = solve(&hcc, &bc, &hpp, &bp, &hcp, &list, m, points.len(), lambda);
            let Some((dc, dp)) = step else {
                lambda *= 10.0;
                continue;
            };
            let mut x2 = x.clone();
            for c in 1..n {
                let xi = Vector6::from_iterator(dc.rows(6 * (c - 1), 6).iter().copied());
                x2[c] = crate::se3::retract(&x[c], &xi);
            }
            let p2: Vec<Vector3<f64>> = points.iter().zip(&dp).map(|(p, d)| p + d).collect();
            let c2 = cost_of(&x2, &p2);
            if c2 < cost {
                let rel = (cost - c2) / cost.max(1e-300);
                x = x2;
                points = p2;
                cost = c2;
                lambda = (lambda * 0.3).max(1e-12);
                improved = true;
                if rel < opts.tolerance {
                    converged = true;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            // No step decreases the cost: a minimum to the precision the cost has.
            converged = true;
        }
        if converged {
            break;
        }
    }
    // Covariance: the reduced system at the solution, undamped.
    let (hcc, _, hpp, _, hcp) = normal_equations(&list, &x, &points, &w, opts.robust, m);
    reduced.copy_from(&schur(&hcc, &hpp, &hcp, &list, m, points.len(), 0.0).ok_or_else(|| {
        CamerasError::InvalidParameter("a point's normal equations are singular".into())
    })?);
    let covariance = reduced.clone().cholesky().map(|c| c.inverse()).ok_or_else(|| {
        CamerasError::InvalidParameter(
            "the reduced camera system is singular: some camera's observations do not fix its pose"
                .into(),
        )
    })?;
    let poses = x.iter().map(|xc| xc.inverse()).collect();
    Ok(MlSolution {
        poses,
        initial: initial.to_vec(),
        covariance,
        cost,
        initial_cost,
        iterations,
        converged,
        points: points.len(),
        observations: list.len(),
    })
}

type Blocks = (
    DMatrix<f64>,
    DVector<f64>,
    Vec<Matrix3<f64>>,
    Vec<Vector3<f64>>,
    Vec<nalgebra::Matrix6x3<f64>>,
);

/// The normal equations: the camera block `H_cc`, `b_c`, the points' 3x3 blocks and `b_p`, and
/// one 6x3 coupling block per observation (zero for camera 0).
fn normal_equations(
    list: &[Obs],
    x: &[Isometry3<f64>],
    points: &[Vector3<f64>],
    w: &Vector3<f64>,
    robust: Robust,
    m: usize,
) -> Blocks {
    let mut hcc = DMatrix::zeros(6 * m, 6 * m);
    let mut bc = DVector::zeros(6 * m);
    let mut hpp = vec![Matrix3::zeros(); points.len()];
    let mut bp = vec![Vector3::zeros(); points.len()];
    let mut hcp = Vec::with_capacity(list.len());
    let wm = Matrix3::from_diagonal(w);
    for o in list {
        let xc = &x[o.camera];
        let p = (xc * Point3::from(points[o.point])).coords;
        let Some(e) = residual(&p, &o.z, w) else {
            hcp.push(nalgebra::Matrix6x3::zeros());
            continue;
        };
        let (_, d) = robust.eval(e.norm_squared());
        let jh = wm * project_jacobian(&p);
        // ∂p/∂P = R_c; ∂p/∂ξ = [−[p]× I].
        let r = xc.rotation.to_rotation_matrix().into_inner();
        let jp = jh * r;
        hpp[o.point] += jp.transpose() * jp * d;
        bp[o.point] += jp.transpose() * e * d;
        if o.camera == 0 {
            hcp.push(nalgebra::Matrix6x3::zeros());
            continue;
        }
        let mut dxi = nalgebra::Matrix3x6::zeros();
        dxi.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-p.cross_matrix()));
        dxi.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
        let jc = jh * dxi;
        let k = 6 * (o.camera - 1);
        let blk = jc.transpose() * jc * d;
        let cur = hcc.fixed_view::<6, 6>(k, k).clone_owned();
        hcc.fixed_view_mut::<6, 6>(k, k).copy_from(&(cur + blk));
        let g = jc.transpose() * e * d;
        let cur = bc.fixed_rows::<6>(k).clone_owned();
        bc.fixed_rows_mut::<6>(k).copy_from(&(cur + g));
        hcp.push(jc.transpose() * jp * d);
    }
    (hcc, bc, hpp, bp, hcp)
}

/// `S = H_cc − Σ_s H_cs H_ss⁻¹ H_sc` with the points' blocks damped by `λ` (Marquardt's
/// diagonal scaling); `None` when a point block is singular.
fn schur(
    hcc: &DMatrix<f64>,
    hpp: &[Matrix3<f64>],
    hcp: &[nalgebra::Matrix6x3<f64>],
    list: &[Obs],
    m: usize,
    n_points: usize,
    lambda: f64,
) -> Option<DMatrix<f64>> {
    let inv = damped_inverses(hpp, lambda)?;
    let mut s = hcc.clone();
    // Observations of one point are contiguous in `list`: gather them per point.
    let mut start = 0;
    while start < list.len() {
        let pt = list[start].point;
        let mut end = start;
        while end < list.len() && list[end].point == pt {
            end += 1;
        }
        for a in start..end {
            if list[a].camera == 0 {
                continue;
            }
            let ka = 6 * (list[a].camera - 1);
            let left = hcp[a] * inv[pt];
            for b in start..end {
                if list[b].camera == 0 {
                    continue;
                }
                let kb = 6 * (list[b].camera - 1);
                let blk = left * hcp[b].transpose();
                let cur = s.fixed_view::<6, 6>(ka, kb).clone_owned();
                s.fixed_view_mut::<6, 6>(ka, kb).copy_from(&(cur - blk));
            }
        }
        start = end;
    }
    let _ = (m, n_points);
    Some(s)
}

fn damped_inverses(hpp: &[Matrix3<f64>], lambda: f64) -> Option<Vec<Matrix3<f64>>> {
    hpp.iter()
        .map(|h| {
            let mut d = *h;
            for k in 0..3 {
                d[(k, k)] *= 1.0 + lambda;
            }
            d.try_inverse()
        })
        .collect()
}

/// One damped step: `(δ cameras, δ points)`, or `None` when the system is singular.
fn solve(
    hcc: &DMatrix<f64>,
    bc: &DVector<f64>,
    hpp: &[Matrix3<f64>],
    bp: &[Vector3<f64>],
    hcp: &[nalgebra::Matrix6x3<f64>],
    list: &[Obs],
    m: usize,
    n_points: usize,
    lambda: f64,
) -> Option<(DVector<f64>, Vec<Vector3<f64>>)> {
    let mut hd = hcc.clone();
    for k in 0..6 * m {
        hd[(k, k)] *= 1.0 + lambda;
    }
    let s = schur(&hd, hpp, hcp, list, m, n_points, lambda)?;
    let inv = damped_inverses(hpp, lambda)?;
    // rhs = b_c − Σ H_cs H_ss⁻¹ b_s.
    let mut rhs = bc.clone();
    for (a, o) in list.iter().enumerate() {
        if o.camera == 0 {
            continue;
        }
        let k = 6 * (o.camera - 1);
        let v = hcp[a] * (inv[o.point] * bp[o.point]);
        let cur = rhs.fixed_rows::<6>(k).clone_owned();
        rhs.fixed_rows_mut::<6>(k).copy_from(&(cur - v));
    }
    let dc = -s.cholesky()?.solve(&rhs);
    // δP_s = −H_ss⁻¹ (b_s + H_sc δc).
    let mut acc = bp.to_vec();
    for (a, o) in list.iter().enumerate() {
        if o.camera == 0 {
            continue;
        }
        let k = 6 * (o.camera - 1);
        let d = dc.fixed_rows::<6>(k).clone_owned();
        acc[o.point] += hcp[a].transpose() * d;
    }
    let dp = acc.iter().zip(&inv).map(|(a, i)| -(i * a)).collect();
    Some((dc, dp))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cameras::sim::{simulate, SimOptions};

    #[test]
    fn the_solver_reaches_the_truth_from_noise_free_observations_and_its_gradient_is_right() {
        let (obs, truth) = simulate(&SimOptions {
            steps: 60,
            noise: Noise {
                sigma_image: 1e-7,
                sigma_depth: 1e-7,
            },
            seed: 2,
        })
        .unwrap();
        let opts = MlOptions {
            noise: Noise {
                sigma_image: 0.01,
                sigma_depth: 0.05,
            },
            ..Default::default()
        };
        // Start off the truth by a few degrees and centimetres.
        let init: Vec<Isometry3<f64>> = (0..4)
            .map(|c| {
                let t = truth.relative(0, c);
                if c == 0 {
                    t
                } else {
                    crate::se3::exp(&Vector6::new(0.03, -0.02, 0.04, 0.05, 0.02, -0.04)) * t
                }
            })
            .collect();
        let sol = refine(&obs, &init, &opts).unwrap();
        assert!(sol.converged);
        for c in 1..4 {
            let (dr, dt) = crate::se3::distance(&sol.poses[c], &truth.relative(0, c));
            assert!(dr < 1e-6 && dt < 1e-6, "camera {c}: {dr} rad, {dt} m");
        }
        assert!(sol.cost < 1e-6, "{}", sol.cost);
    }
}
