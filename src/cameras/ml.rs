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
use rayon::prelude::*;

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
///
/// `#[non_exhaustive]`: outside d2reg start from `MlOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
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

crate::options::setters!(MlOptions {
    noise: Noise,
    robust: Robust,
    max_iterations: usize,
    tolerance: f64,
} optional {
});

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
pub fn initial_poses(
    obs: &Observations,
    noise: &Noise,
) -> Result<Vec<Isometry3<f64>>, CamerasError> {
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
    Ok(poses
        .into_iter()
        .map(|p| p.expect("every camera placed"))
        .collect())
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
    opts.noise.check()?;
    let init = initial_poses(obs, &opts.noise)?;
    refine(obs, &init, opts)
}

/// One observation in the problem: camera, point index, measurement.
struct Obs {
    camera: usize,
    point: usize,
    z: Vector3<f64>,
}

/// Points per chunk of the parallel sums: chunks are summed in order, so the result does not
/// depend on the thread count.
const CHUNK: usize = 64;

/// The residual of an observation at `p` (camera frame): whitened error, or `None` behind the
/// camera.
fn residual(p: &Vector3<f64>, z: &Vector3<f64>, w: &Vector3<f64>) -> Option<Vector3<f64>> {
    if !(p.z > 1e-9) {
        return None;
    }
    let h = Vector3::new(p.x / p.z, p.y / p.z, p.norm());
    Some((h - z).component_mul(w))
}

/// One camera's share of a point's normal equations: the camera (index among the unknowns),
/// its 6x6 block, gradient, and the 6x3 coupling to the point.
type CameraTerms = (usize, Matrix6<f64>, Vector6<f64>, nalgebra::Matrix6x3<f64>);

/// One point's share of the normal equations: its 3x3 block and gradient, and the terms of each
/// observation by a camera `c ≥ 1`.
struct PointBlock {
    hpp: Matrix3<f64>,
    bp: Vector3<f64>,
    cams: Vec<CameraTerms>,
}

/// The reduced camera system, its right-hand side and the points' damped inverses.
type Reduced = (DMatrix<f64>, DVector<f64>, Vec<Matrix3<f64>>);

/// The problem: observations grouped by point.
struct Problem<'a> {
    list: &'a [Obs],
    /// `list[ranges[s]]` are point `s`'s observations.
    ranges: Vec<std::ops::Range<usize>>,
    w: Vector3<f64>,
    robust: Robust,
    /// Cameras with unknowns (`n − 1`).
    m: usize,
}

impl Problem<'_> {
    /// `Σ ρ(|e|²)`, infinite when a point is behind a camera.
    fn cost(&self, x: &[Isometry3<f64>], pts: &[Vector3<f64>]) -> f64 {
        let parts: Vec<f64> = self
            .ranges
            .par_chunks(CHUNK)
            .map(|chunk| {
                let mut c = 0.0;
                for r in chunk {
                    for o in &self.list[r.clone()] {
                        let p = x[o.camera] * Point3::from(pts[o.point]);
                        match residual(&p.coords, &o.z, &self.w) {
                            Some(e) => c += self.robust.eval(e.norm_squared()).0,
                            None => return f64::INFINITY,
                        }
                    }
                }
                c
            })
            .collect();
        parts.iter().sum()
    }

    /// Every point's block at `(x, pts)`, in parallel.
    fn linearize(&self, x: &[Isometry3<f64>], pts: &[Vector3<f64>]) -> Vec<PointBlock> {
        let wm = Matrix3::from_diagonal(&self.w);
        self.ranges
            .par_iter()
            .with_min_len(CHUNK)
            .map(|r| {
                let mut b = PointBlock {
                    hpp: Matrix3::zeros(),
                    bp: Vector3::zeros(),
                    cams: Vec::with_capacity(r.len()),
                };
                for o in &self.list[r.clone()] {
                    let xc = &x[o.camera];
                    let p = (xc * Point3::from(pts[o.point])).coords;
                    let Some(e) = residual(&p, &o.z, &self.w) else {
                        continue;
                    };
                    let (_, d) = self.robust.eval(e.norm_squared());
                    let jh = wm * project_jacobian(&p);
                    // ∂p/∂P = R_c; ∂p/∂ξ = [−[p]× I].
                    let jp = jh * xc.rotation.to_rotation_matrix().into_inner();
                    b.hpp += jp.transpose() * jp * d;
                    b.bp += jp.transpose() * e * d;
                    if o.camera == 0 {
                        continue;
                    }
                    let mut dxi = nalgebra::Matrix3x6::zeros();
                    dxi.fixed_view_mut::<3, 3>(0, 0)
                        .copy_from(&(-p.cross_matrix()));
                    dxi.fixed_view_mut::<3, 3>(0, 3)
                        .copy_from(&Matrix3::identity());
                    let jc = jh * dxi;
                    b.cams.push((
                        o.camera - 1,
                        jc.transpose() * jc * d,
                        jc.transpose() * e * d,
                        jc.transpose() * jp * d,
                    ));
                }
                b
            })
            .collect()
    }

    /// The reduced camera system `S δc = −rhs` with Marquardt's damping `λ` on every diagonal
    /// (cameras and points): `S = H_cc − Σ_s H_cs H_ss⁻¹ H_sc`, `rhs = b_c − Σ_s H_cs H_ss⁻¹ b_s`,
    /// and the points' damped inverses; `None` when a point's block is singular.
    fn reduced(&self, blocks: &[PointBlock], lambda: f64) -> Option<Reduced> {
        let m6 = 6 * self.m;
        let inv: Vec<Matrix3<f64>> = blocks
            .par_iter()
            .with_min_len(CHUNK)
            .map(|b| {
                let mut d = b.hpp;
                for k in 0..3 {
                    d[(k, k)] *= 1.0 + lambda;
                }
                d.try_inverse()
            })
            .collect::<Option<_>>()?;
        type Part = (DMatrix<f64>, DMatrix<f64>, DVector<f64>);
        let parts: Vec<Part> = blocks
            .par_chunks(CHUNK)
            .zip(inv.par_chunks(CHUNK))
            .map(|(bs, is)| {
                let mut hcc = DMatrix::zeros(m6, m6);
                let mut sub = DMatrix::zeros(m6, m6);
                let mut rhs = DVector::zeros(m6);
                for (b, i) in bs.iter().zip(is) {
                    let ibp = i * b.bp;
                    for (ca, ha, ga, wa) in &b.cams {
                        let ka = 6 * ca;
                        let mut v = hcc.fixed_view_mut::<6, 6>(ka, ka);
                        v += ha;
                        let mut r = rhs.fixed_rows_mut::<6>(ka);
                        r += ga - wa * ibp;
                        let left = wa * i;
                        for (cb, _, _, wb) in &b.cams {
                            let mut v = sub.fixed_view_mut::<6, 6>(ka, 6 * cb);
                            v += left * wb.transpose();
                        }
                    }
                }
                (hcc, sub, rhs)
            })
            .collect();
        let mut hcc = DMatrix::zeros(m6, m6);
        let mut s = DMatrix::zeros(m6, m6);
        let mut rhs = DVector::zeros(m6);
        for (h, sub, r) in parts {
            hcc += h;
            s -= sub;
            rhs += r;
        }
        for k in 0..m6 {
            hcc[(k, k)] *= 1.0 + lambda;
        }
        Some((s + hcc, rhs, inv))
    }

    /// One damped step: `(δ cameras, δ points)`, or `None` when the system is singular.
    fn step(
        &self,
        blocks: &[PointBlock],
        lambda: f64,
    ) -> Option<(DVector<f64>, Vec<Vector3<f64>>)> {
        let (s, rhs, inv) = self.reduced(blocks, lambda)?;
        let dc = -s.cholesky()?.solve(&rhs);
        // δP_s = −H_ss⁻¹ (b_s + H_sc δc).
        let dp = blocks
            .par_iter()
            .zip(&inv)
            .with_min_len(CHUNK)
            .map(|(b, i)| {
                let mut a = b.bp;
                for (c, _, _, wc) in &b.cams {
                    a += wc.transpose() * dc.fixed_rows::<6>(6 * c);
                }
                -(i * a)
            })
            .collect();
        Some((dc, dp))
    }
}

/// Refines poses `⁰T_c` (camera 0 the identity; from [`initial_poses`], the particle filter, or
/// elsewhere) to the maximum-likelihood solution.
///
/// # Errors
/// [`CamerasError::InvalidParameter`] when `initial` does not have one pose per camera, when
/// the initial poses put an observed object behind a camera, or when the reduced system is
/// singular (a camera whose observations do not fix its pose); those of
/// [`Observations::check_connected`].
pub fn refine(
    obs: &Observations,
    initial: &[Isometry3<f64>],
    opts: &MlOptions,
) -> Result<MlSolution, CamerasError> {
    opts.noise.check()?;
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
    // X_c = ᶜT_0 = (⁰T_c)⁻¹ ⁰T_0, so that camera 0 is the identity whatever `initial[0]` is.
    let mut x: Vec<Isometry3<f64>> = initial.iter().map(|p| p.inverse() * initial[0]).collect();
    x[0] = Isometry3::identity();
    // Points: steps seen by two or more cameras, fused from the initial poses.
    let mut list = Vec::new();
    let mut ranges = Vec::new();
    let mut points = Vec::new();
    for row in &obs.at {
        if row.iter().filter(|m| m.is_some()).count() < 2 {
            continue;
        }
        let first = list.len();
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
        ranges.push(first..list.len());
        points.push(info.try_inverse().map(|i| i * rhs).unwrap_or(rhs));
    }
    let problem = Problem {
        list: &list,
        ranges,
        w,
        robust: opts.robust,
        m: n - 1,
    };
    let initial_cost = problem.cost(&x, &points);
    if !initial_cost.is_finite() {
        return Err(CamerasError::InvalidParameter(
            "the initial poses put an observed object behind a camera".into(),
        ));
    }
    let mut cost = initial_cost;
    let mut lambda = 1e-4;
    let mut iterations = 0;
    let mut converged = false;
    while iterations < opts.max_iterations {
        iterations += 1;
        let blocks = problem.linearize(&x, &points);
        let mut improved = false;
        for _ in 0..12 {
            let Some((dc, dp)) = problem.step(&blocks, lambda) else {
                lambda *= 10.0;
                continue;
            };
            let mut x2 = x.clone();
            for c in 1..n {
                let xi = Vector6::from_iterator(dc.rows(6 * (c - 1), 6).iter().copied());
                x2[c] = crate::se3::retract(&x[c], &xi);
            }
            let p2: Vec<Vector3<f64>> = points.iter().zip(&dp).map(|(p, d)| p + d).collect();
            let c2 = problem.cost(&x2, &p2);
            if c2 < cost {
                let rel = (cost - c2) / cost.max(1e-300);
                x = x2;
                points = p2;
                cost = c2;
                lambda = (lambda * 0.3).max(1e-12);
                improved = true;
                converged = rel < opts.tolerance;
                break;
            }
            lambda *= 10.0;
        }
        // No step decreases the cost: a minimum to the precision the cost has.
        if !improved || converged {
            converged = true;
            break;
        }
    }
    // Covariance: the inverse of the undamped reduced system at the solution.
    let blocks = problem.linearize(&x, &points);
    let (reduced, _, _) = problem.reduced(&blocks, 0.0).ok_or_else(|| {
        CamerasError::InvalidParameter("a point's normal equations are singular".into())
    })?;
    let covariance = reduced.cholesky().map(|c| c.inverse()).ok_or_else(|| {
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
