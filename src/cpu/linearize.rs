//! The linearize stage, CPU twin of `shaders/linearize.wgsl`.
//!
//! For every data point `q`: transform `x = R q + t` (field frame), look up the nearest model
//! point `f` in the field, reject it beyond the maximum correspondence distance, form the
//! metric's rows `r_k = √λ_k (x − f)·a_k` with Jacobians `J_k = √λ_k [x × a_k, a_k]` (the
//! left-perturbation convention of [`crate::se3`]), weight the point by the robust kernel of its
//! residual norm, and accumulate `H = Σ w JᵀJ`, `b = Σ w Jᵀr`, the cost, the inlier count and
//! `Σ |x − f|²`.
//!
//! Per-point arithmetic is f32, as on the GPU; sums are f64 over fixed chunks of
//! [`CHUNK`] points, then added in chunk order, so the result depends neither on the thread
//! count nor (beyond f64 rounding) on the order of the points.

use bytemuck::{Pod, Zeroable};
use glam::Vec3;
use nalgebra::{Isometry3, Matrix6, Vector6};
use rayon::prelude::*;

use crate::field::{descend, lookup, GridParams, ModelPoint, SquaredDistanceField};
use crate::metric::{quadric_lambda, robust_weight_cost};

/// Data points per CPU work item.
pub const CHUNK: usize = 4096;
/// Floats in one partial sum (WGSL `PARTIAL_LEN`): 21 (H, upper triangle row-major) + 6 (b) +
/// cost + inliers + Σ|x − f|² + 2 padding.
pub const PARTIAL_LEN: usize = 32;

/// The per-iteration uniform of the linearize stage (80 bytes; WGSL `LinearizeParams`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LinearizeParams {
    /// Rows of `[R | t]`: `x_i = rows[i].xyz · q + rows[i].w`.
    pub rows: [[f32; 4]; 3],
    /// Squared maximum correspondence distance.
    pub max_dist2: f32,
    /// Robust kernel scale.
    pub scale: f32,
    /// [`crate::metric::Metric::code`].
    pub metric: u32,
    /// [`crate::metric::RobustKernel::code`].
    pub kernel: u32,
    /// Number of data points.
    pub n_points: u32,
    /// Padding to 16 bytes.
    pub pad: [u32; 3],
}

impl LinearizeParams {
    /// Parameters for pose `t` (field frame ← data frame).
    pub fn new(
        t: &Isometry3<f64>,
        max_dist: f32,
        metric: u32,
        kernel: u32,
        scale: f32,
        n_points: u32,
    ) -> Self {
        let r = t.rotation.to_rotation_matrix();
        let tr = t.translation.vector;
        let row = |i: usize| {
            [
                r[(i, 0)] as f32,
                r[(i, 1)] as f32,
                r[(i, 2)] as f32,
                tr[i] as f32,
            ]
        };
        Self {
            rows: [row(0), row(1), row(2)],
            max_dist2: max_dist * max_dist,
            scale,
            metric,
            kernel,
            n_points,
            pad: [0; 3],
        }
    }
}

/// The reduced normal equations of one iteration, in f64.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinearSystem {
    /// `Σ w JᵀJ` (symmetric).
    pub h: Matrix6<f64>,
    /// `Σ w Jᵀ r`.
    pub b: Vector6<f64>,
    /// `Σ ρ(e)` over inliers.
    pub cost: f64,
    /// Number of data points with a correspondence within the maximum distance.
    pub inliers: u64,
    /// `Σ |x − f|²` over inliers (for the inlier RMSE).
    pub sq_dist: f64,
}

impl LinearSystem {
    /// Unpacks a reduced partial-sum vector (the layout of [`PARTIAL_LEN`]).
    pub fn from_partial(p: &[f64; PARTIAL_LEN]) -> Self {
        let mut h = Matrix6::zeros();
        let mut k = 0;
        for i in 0..6 {
            for j in i..6 {
                h[(i, j)] = p[k];
                h[(j, i)] = p[k];
                k += 1;
            }
        }
        Self {
            h,
            b: Vector6::from_column_slice(&p[21..27]),
            cost: p[27],
            inliers: p[28].round() as u64,
            sq_dist: p[29],
        }
    }
}

/// Transforms `q` by the pose rows (twin of `transform` in WGSL).
#[inline(always)]
pub fn transform(p: &LinearizeParams, q: Vec3) -> Vec3 {
    let r = &p.rows;
    Vec3::new(
        r[0][0] * q.x + r[0][1] * q.y + r[0][2] * q.z + r[0][3],
        r[1][0] * q.x + r[1][1] * q.y + r[1][2] * q.z + r[1][3],
        r[2][0] * q.x + r[2][1] * q.y + r[2][2] * q.z + r[2][3],
    )
}

/// The residual rows of one correspondence: up to three `(a_k, √λ_k)` pairs and the point's
/// residual norm. Returns the number of rows used.
#[inline(always)]
pub fn metric_rows(metric: u32, m: &ModelPoint, d: Vec3, rows: &mut [(Vec3, f32); 3]) -> usize {
    let n = Vec3::from(m.n);
    match metric {
        0 => {
            rows[0] = (Vec3::X, 1.0);
            rows[1] = (Vec3::Y, 1.0);
            rows[2] = (Vec3::Z, 1.0);
            3
        }
        1 => {
            rows[0] = (n, 1.0);
            1
        }
        _ => {
            let e1 = Vec3::from(m.e1);
            let e2 = n.cross(e1);
            let dn = d.dot(n);
            rows[0] = (n, 1.0);
            rows[1] = (e1, quadric_lambda(dn, m.k1).sqrt());
            rows[2] = (e2, quadric_lambda(dn, m.k2).sqrt());
            3
        }
    }
}

/// Linearizes one data point and adds it to `acc` (twin of `linearize_point` in WGSL).
/// Returns false if the point has no correspondence.
#[inline(always)]
pub fn linearize_point(
    p: &LinearizeParams,
    grid: &GridParams,
    top: &[u32],
    cells: &[u32],
    model: &[ModelPoint],
    neighbors: &[u32],
    q: Vec3,
    acc: &mut [f64; PARTIAL_LEN],
) -> bool {
    let x = transform(p, q);
    let Some(start) = lookup(grid, top, cells, x) else {
        return false;
    };
    let (idx, dist2) = descend(model, neighbors, x, start);
    if dist2 > p.max_dist2 {
        return false;
    }
    accumulate(p, x, &model[idx as usize], dist2, acc);
    true
}

/// Adds one correspondence (transformed data point `x`, model point `m` at squared distance
/// `dist2`) to `acc`: the metric's rows, the robust weight, and `w JᵀJ`, `w Jᵀr`, cost, inlier
/// count, `|x − f|²`. Twin of `accumulate` in WGSL; classic ICP uses it too.
#[inline(always)]
pub fn accumulate(
    p: &LinearizeParams,
    x: Vec3,
    m: &ModelPoint,
    dist2: f32,
    acc: &mut [f64; PARTIAL_LEN],
) {
    let d = x - Vec3::from(m.p);
    let mut rows = [(Vec3::ZERO, 0.0f32); 3];
    let nrows = metric_rows(p.metric, m, d, &mut rows);
    // The point's form as one symmetric 3x3 matrix A = Σ_k λ_k a_k a_kᵀ: its residual norm is
    // e² = dᵀ A d, and with G = [[x]×; I] (so that J_k = √λ_k G a_k) the point adds
    // H = G (wA) Gᵀ and b = G (wA) d. Forming H from the 3x3 blocks [x]×wA[x]×ᵀ, [x]×wA and wA
    // takes about half the arithmetic of summing up to three rank-one 6x6 updates.
    let mut am = [0.0f32; 6]; // a00 a01 a02 a11 a12 a22
    for &(a, sk) in &rows[..nrows] {
        let l = sk * sk;
        am[0] += l * a.x * a.x;
        am[1] += l * a.x * a.y;
        am[2] += l * a.x * a.z;
        am[3] += l * a.y * a.y;
        am[4] += l * a.y * a.z;
        am[5] += l * a.z * a.z;
    }
    let ad = Vec3::new(
        am[0] * d.x + am[1] * d.y + am[2] * d.z,
        am[1] * d.x + am[3] * d.y + am[4] * d.z,
        am[2] * d.x + am[4] * d.y + am[5] * d.z,
    );
    let e2 = d.dot(ad).max(0.0);
    let (w, cost) = robust_weight_cost(p.kernel, e2.sqrt(), p.scale);
    let aw = am.map(|v| v * w);
    let r0 = Vec3::new(aw[0], aw[1], aw[2]);
    let r1 = Vec3::new(aw[1], aw[3], aw[4]);
    let r2 = Vec3::new(aw[2], aw[4], aw[5]);
    let v = ad * w;
    // B = [x]× wA, row by row; then H_tl = B [x]×ᵀ, whose (i, j) entry is B_i · ([x]× row j).
    let b0 = r2 * x.y - r1 * x.z;
    let b1 = r0 * x.z - r2 * x.x;
    let b2 = r1 * x.x - r0 * x.y;
    let k0 = Vec3::new(0.0, -x.z, x.y);
    let k1 = Vec3::new(x.z, 0.0, -x.x);
    let k2 = Vec3::new(-x.y, x.x, 0.0);
    let bt = x.cross(v);
    let h: [f32; 27] = [
        b0.dot(k0),
        b0.dot(k1),
        b0.dot(k2),
        b0.x,
        b0.y,
        b0.z,
        b1.dot(k1),
        b1.dot(k2),
        b1.x,
        b1.y,
        b1.z,
        b2.dot(k2),
        b2.x,
        b2.y,
        b2.z,
        aw[0],
        aw[1],
        aw[2],
        aw[3],
        aw[4],
        aw[5],
        bt.x,
        bt.y,
        bt.z,
        v.x,
        v.y,
        v.z,
    ];
    for t in 0..27 {
        acc[t] += h[t] as f64;
    }
    acc[27] += cost as f64;
    acc[28] += 1.0;
    acc[29] += dist2 as f64;
}

/// The partial sums of one chunk of data points (the unit of work of both CPU paths).
fn chunk_partial(
    field: &SquaredDistanceField,
    chunk: &[Vec3],
    p: &LinearizeParams,
) -> [f64; PARTIAL_LEN] {
    let mut acc = [0.0f64; PARTIAL_LEN];
    for &q in chunk {
        linearize_point(
            p,
            &field.grid,
            &field.top,
            &field.cells,
            &field.model.points,
            &field.model.neighbors,
            q,
            &mut acc,
        );
    }
    acc
}

/// Adds partial sums in the order given (fixed chunk order: the result does not depend on the
/// thread count).
pub fn sum_partials<'a>(
    parts: impl IntoIterator<Item = &'a [f64; PARTIAL_LEN]>,
) -> [f64; PARTIAL_LEN] {
    let mut total = [0.0f64; PARTIAL_LEN];
    for part in parts {
        for (t, v) in total.iter_mut().zip(part) {
            *t += v;
        }
    }
    total
}

/// Linearizes every data point (rayon over fixed chunks) and reduces to one [`LinearSystem`].
pub fn linearize(
    field: &SquaredDistanceField,
    points: &[Vec3],
    p: &LinearizeParams,
) -> LinearSystem {
    let partials: Vec<[f64; PARTIAL_LEN]> = points
        .par_chunks(CHUNK)
        .map(|c| chunk_partial(field, c, p))
        .collect();
    LinearSystem::from_partial(&sum_partials(&partials))
}

/// [`linearize`] on the calling thread only, with the same chunked summation (so the result is
/// bit-identical to the parallel version).
pub fn linearize_serial(
    field: &SquaredDistanceField,
    points: &[Vec3],
    p: &LinearizeParams,
) -> LinearSystem {
    let partials: Vec<[f64; PARTIAL_LEN]> = points
        .chunks(CHUNK)
        .map(|c| chunk_partial(field, c, p))
        .collect();
    LinearSystem::from_partial(&sum_partials(&partials))
}

/// Per data point residual norm `e` (before the robust kernel), or a negative value for points
/// without a correspondence within the maximum distance. Used to estimate the robust scale.
pub fn residual_norms(
    field: &SquaredDistanceField,
    points: &[Vec3],
    p: &LinearizeParams,
) -> Vec<f32> {
    points
        .par_iter()
        .map(|&q| {
            let x = transform(p, q);
            let Some(idx) = field.nearest(x) else {
                return -1.0;
            };
            let m = &field.model.points[idx as usize];
            let d = x - Vec3::from(m.p);
            if d.length_squared() > p.max_dist2 {
                return -1.0;
            }
            let mut rows = [(Vec3::ZERO, 0.0f32); 3];
            let n = metric_rows(p.metric, m, d, &mut rows);
            rows[..n]
                .iter()
                .map(|(a, s)| (s * d.dot(*a)).powi(2))
                .sum::<f32>()
                .sqrt()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::{FieldOptions, Model};
    use crate::metric::Metric;
    use crate::se3;
    use crate::PointCloud;
    use glam::DVec3;
    use std::sync::Arc;

    /// A wavy surface z = 0.1 sin(3x) cos(2y) with exact normals and curvature frames.
    pub(crate) fn wavy_model() -> Arc<Model> {
        let mut pts = Vec::new();
        let mut normals = Vec::new();
        let mut curv = Vec::new();
        for i in 0..80 {
            for j in 0..80 {
                let (x, y) = (-1.0 + i as f32 * 0.025, -1.0 + j as f32 * 0.025);
                let z = 0.1 * (3.0 * x).sin() * (2.0 * y).cos();
                let zx = 0.3 * (3.0 * x).cos() * (2.0 * y).cos();
                let zy = -0.2 * (3.0 * x).sin() * (2.0 * y).sin();
                let n = Vec3::new(-zx, -zy, 1.0).normalize();
                pts.push(Vec3::new(x, y, z));
                normals.push(n);
                let t = n.any_orthonormal_vector();
                curv.push(crate::Curvature {
                    k1: 2.0,
                    k2: -1.0,
                    e1: t.to_array(),
                    e2: n.cross(t).to_array(),
                });
            }
        }
        let mut c = PointCloud::new(DVec3::ZERO, pts).unwrap();
        c.set_normals(Some(normals)).unwrap();
        c.set_curvatures(Some(curv)).unwrap();
        Arc::new(Model::from_cloud(&c).unwrap())
    }

    fn field() -> SquaredDistanceField {
        SquaredDistanceField::build(
            wavy_model(),
            &FieldOptions {
                cell: 0.02,
                band: 0.12,
                max_bytes: 1 << 30,
            },
        )
        .unwrap()
    }

    fn data(model: &Model) -> Vec<Vec3> {
        model
            .points
            .iter()
            .step_by(3)
            .map(|m| Vec3::from(m.p) + Vec3::new(0.01, -0.02, 0.015))
            .collect()
    }

    /// Total cost as a function of the pose, in f64, with correspondences frozen at `t0`.
    fn frozen_cost(
        f: &SquaredDistanceField,
        pts: &[Vec3],
        metric: u32,
        t0: &Isometry3<f64>,
        t: &Isometry3<f64>,
    ) -> f64 {
        let p0 = LinearizeParams::new(t0, 0.1, metric, 0, 1.0, pts.len() as u32);
        let mut total = 0.0;
        for &q in pts {
            let x0 = transform(&p0, q);
            let Some(idx) = f.nearest(x0) else { continue };
            let m = &f.model.points[idx as usize];
            let d0 = x0 - Vec3::from(m.p);
            if d0.length_squared() > p0.max_dist2 {
                continue;
            }
            let mut rows = [(Vec3::ZERO, 0.0f32); 3];
            let n = metric_rows(metric, m, d0, &mut rows);
            let x = t * nalgebra::Point3::new(q.x as f64, q.y as f64, q.z as f64);
            for (a, s) in &rows[..n] {
                let d = [
                    x.x - m.p[0] as f64,
                    x.y - m.p[1] as f64,
                    x.z - m.p[2] as f64,
                ];
                let r = *s as f64 * (d[0] * a.x as f64 + d[1] * a.y as f64 + d[2] * a.z as f64);
                total += r * r;
            }
        }
        total
    }

    #[test]
    fn gradient_matches_finite_differences_for_every_metric() {
        let f = field();
        let pts = data(&f.model);
        let t0 = se3::exp(&Vector6::new(0.01, -0.02, 0.015, 0.003, 0.002, -0.004));
        for metric in Metric::ALL {
            let p = LinearizeParams::new(&t0, 0.1, metric.code(), 0, 1.0, pts.len() as u32);
            let sys = linearize(&f, &pts, &p);
            assert!(sys.inliers > 1000, "{metric}: {} inliers", sys.inliers);
            // d cost / dξ = 2 b, from central differences of the frozen-correspondence cost.
            let h = 1e-5;
            for k in 0..6 {
                let mut e = Vector6::zeros();
                e[k] = h;
                let cp = frozen_cost(&f, &pts, metric.code(), &t0, &se3::retract(&t0, &e));
                let cm = frozen_cost(&f, &pts, metric.code(), &t0, &se3::retract(&t0, &(-e)));
                let num = (cp - cm) / (2.0 * h);
                let ana = 2.0 * sys.b[k];
                assert!(
                    (num - ana).abs() <= 1e-3 * (ana.abs() + 1e-3 * sys.cost + 1e-6),
                    "{metric} k={k}: fd {num} vs 2b {ana}"
                );
            }
            // H is symmetric positive semi-definite.
            assert!((sys.h - sys.h.transpose()).abs().max() < 1e-12);
            assert!(sys.h.symmetric_eigenvalues().min() > -1e-6 * sys.h.norm());
        }
    }

    #[test]
    fn h_equals_the_sum_of_numeric_jacobian_outer_products() {
        let f = field();
        let pts: Vec<Vec3> = data(&f.model).into_iter().step_by(97).collect();
        let t0 = se3::exp(&Vector6::new(0.02, -0.01, 0.03, 0.004, 0.002, -0.003));
        for metric in Metric::ALL {
            for kernel in [0u32, 1, 4] {
                let p =
                    LinearizeParams::new(&t0, 0.1, metric.code(), kernel, 0.01, pts.len() as u32);
                let sys = linearize(&f, &pts, &p);
                // Reference: every row's Jacobian by central differences (rows frozen at t0),
                // weighted by the kernel of the point's residual norm, summed in f64.
                let mut h = nalgebra::Matrix6::<f64>::zeros();
                let mut b = Vector6::<f64>::zeros();
                for &q in &pts {
                    let x0 = transform(&p, q);
                    let Some(idx) = f.nearest(x0) else { continue };
                    let m = f.model.points[idx as usize];
                    let d0 = x0 - Vec3::from(m.p);
                    if d0.length_squared() > p.max_dist2 {
                        continue;
                    }
                    let mut rows = [(Vec3::ZERO, 0.0f32); 3];
                    let n = metric_rows(metric.code(), &m, d0, &mut rows);
                    let res = |t: &Isometry3<f64>, k: usize| {
                        let x = t * nalgebra::Point3::new(q.x as f64, q.y as f64, q.z as f64);
                        let (a, s) = rows[k];
                        s as f64
                            * ((x.x - m.p[0] as f64) * a.x as f64
                                + (x.y - m.p[1] as f64) * a.y as f64
                                + (x.z - m.p[2] as f64) * a.z as f64)
                    };
                    let e = (0..n).map(|k| res(&t0, k).powi(2)).sum::<f64>().sqrt();
                    let (w, _) = robust_weight_cost(kernel, e as f32, 0.01);
                    for k in 0..n {
                        let mut j = Vector6::zeros();
                        for c in 0..6 {
                            let mut dx = Vector6::zeros();
                            dx[c] = 1e-6;
                            j[c] = (res(&se3::retract(&t0, &dx), k)
                                - res(&se3::retract(&t0, &(-dx)), k))
                                / 2e-6;
                        }
                        h += j * j.transpose() * w as f64;
                        b += j * res(&t0, k) * w as f64;
                    }
                }
                let scale = h.abs().max();
                assert!(
                    (sys.h - h).abs().max() < 1e-4 * scale,
                    "{metric} kernel {kernel}: H differs by {}",
                    (sys.h - h).abs().max() / scale
                );
                assert!(
                    (sys.b - b).abs().max() < 1e-4 * b.abs().max() + 1e-12,
                    "{metric} kernel {kernel}: b"
                );
            }
        }
    }

    #[test]
    fn point_order_changes_sums_by_less_than_1e9_relative() {
        let f = field();
        let mut pts = data(&f.model);
        let t0 = se3::exp(&Vector6::new(0.01, 0.0, 0.0, 0.0, 0.01, 0.0));
        let p = LinearizeParams::new(&t0, 0.1, Metric::Quadric.code(), 1, 0.01, pts.len() as u32);
        let a = linearize(&f, &pts, &p);
        pts.reverse();
        pts.rotate_left(777);
        let b = linearize(&f, &pts, &p);
        assert_eq!(a.inliers, b.inliers);
        assert!((a.h - b.h).abs().max() <= 1e-9 * a.h.abs().max());
        assert!((a.b - b.b).abs().max() <= 1e-9 * a.b.abs().max());
        assert!((a.cost - b.cost).abs() <= 1e-9 * a.cost);
    }

    #[test]
    fn rejection_and_residuals_agree() {
        let f = field();
        let pts = data(&f.model);
        let t0 = Isometry3::identity();
        let p = LinearizeParams::new(&t0, 0.02, Metric::Point.code(), 0, 1.0, pts.len() as u32);
        let sys = linearize(&f, &pts, &p);
        let e = residual_norms(&f, &pts, &p);
        let inl = e.iter().filter(|&&v| v >= 0.0).count() as u64;
        assert_eq!(inl, sys.inliers);
        // Point-to-point residual norm squared is |x − f|².
        let s: f64 = e
            .iter()
            .filter(|&&v| v >= 0.0)
            .map(|&v| (v as f64).powi(2))
            .sum();
        assert!((s - sys.sq_dist).abs() < 1e-5 * sys.sq_dist);
        assert!((s - sys.cost).abs() < 1e-5 * sys.cost);
    }
}
