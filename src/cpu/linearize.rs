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

use glam::Vec3;
use rayon::prelude::*;

use crate::field::{
    descend, descend_step, lookup, lookup_lanes, ModelPoint, NeighborRow, SquaredDistanceField,
    MAX_DESCENT,
};
use crate::lanes::{Lane, F8, LANES, V3};
use crate::metric::{quadric_lambda, quadric_lambda_lanes, robust_weight_cost_lanes};
// The stage interface lives in `crate::stage` (the backends and the loop share it); re-exported
// here, where it was before 0.2, so that `cpu::linearize::LinearizeParams` keeps working.
pub use crate::stage::{LinearSystem, LinearizeParams, PARTIAL_LEN};

/// Data points per CPU work item. Small enough that a registration's 16k source points make 16
/// work items, so two threads stay balanced when some regions' descents are longer (4096 left
/// them 8% slower per iteration at 2 threads on the LiDAR pair).
pub const CHUNK: usize = 1024;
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
///
/// Takes the metric's `u32` code ([`crate::Metric::code`]), not the enum, because it is the
/// twin of the WGSL function of the same name and runs per point on the code the uniform
/// carries: as in the shader, a code that names no metric gives the quadric's rows. The
/// backends refuse such codes before any point is linearized ([`LinearizeParams::check`]).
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

/// The correspondence of data point `q`: its transform `x`, the model sample nearest to `x`
/// (the cell's sample refined by [`descend`]) and their squared distance, or `None` outside the
/// band or beyond the maximum distance. The first half of `linearize_point` in WGSL.
#[inline(always)]
pub fn correspond(
    p: &LinearizeParams,
    field: &SquaredDistanceField,
    q: Vec3,
) -> Option<(Vec3, u32, f32)> {
    let x = transform(p, q);
    let start = lookup(&field.grid, &field.top, &field.cells, x)?;
    let (idx, dist2) = descend(&field.model, x, start);
    (dist2 <= p.max_dist2).then_some((x, idx, dist2))
}

/// Linearizes one data point and adds it to `acc` (twin of `linearize_point` in WGSL).
/// Returns false if the point has no correspondence.
#[inline]
pub fn linearize_point(
    p: &LinearizeParams,
    field: &SquaredDistanceField,
    q: Vec3,
    acc: &mut [f64; PARTIAL_LEN],
) -> bool {
    let Some((x, idx, dist2)) = correspond(p, field, q) else {
        return false;
    };
    accumulate(p, x, &field.model.points[idx as usize], dist2, acc);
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
    let v = |a: [f32; 3]| V3::new(a[0], a[1], a[2]);
    let c = Corr {
        x: V3::new(x.x, x.y, x.z),
        f: v(m.p),
        n: v(m.n),
        e1: v(m.e1),
        k1: m.k1,
        k2: m.k2,
    };
    let (h, cost) = point_terms(p.metric, p, &c);
    for t in 0..TERMS {
        acc[t] += h[t] as f64;
    }
    acc[27] += cost as f64;
    acc[28] += 1.0;
    acc[29] += dist2 as f64;
}

/// Terms of `H` (upper triangle, 21) and `b` (6) that one correspondence adds.
const TERMS: usize = 27;

/// One correspondence as the per-point arithmetic reads it: the transformed data point and the
/// model sample's position, normal, first principal direction and curvatures.
struct Corr<T> {
    x: V3<T>,
    f: V3<T>,
    n: V3<T>,
    e1: V3<T>,
    k1: T,
    k2: T,
}

/// `l (a aᵀ)` as the upper triangle a00 a01 a02 a11 a12 a22.
#[inline(always)]
fn outer<T: Lane>(a: V3<T>, l: T) -> [T; 6] {
    let (lx, ly) = (l * a.x, l * a.y);
    [
        lx * a.x,
        lx * a.y,
        lx * a.z,
        ly * a.y,
        ly * a.z,
        (l * a.z) * a.z,
    ]
}

/// The terms of `w JᵀJ` and `w Jᵀr` of one correspondence, and its robust cost: the per-point
/// arithmetic of the linearize stage, written once for one point (`T = f32`) and for eight
/// ([`F8`]).
#[inline(always)]
fn point_terms<T: Lane>(metric: u32, p: &LinearizeParams, c: &Corr<T>) -> ([T; TERMS], T) {
    let d = c.x.minus(c.f);
    let (zero, one) = (T::splat(0.0), T::splat(1.0));
    // The point's form as one symmetric 3x3 matrix A = Σ_k λ_k a_k a_kᵀ: its residual norm is
    // e² = dᵀ A d, and with G = [[x]×; I] (so that J_k = √λ_k G a_k) the point adds
    // H = G (wA) Gᵀ and b = G (wA) d. Forming H from the 3x3 blocks [x]×wA[x]×ᵀ, [x]×wA and wA
    // takes about half the arithmetic of summing up to three rank-one 6x6 updates.
    let am: [T; 6] = match metric {
        0 => [one, zero, zero, one, zero, one],
        1 => outer(c.n, one),
        _ => {
            let e2 = c.n.cross(c.e1);
            let dn = d.dot(c.n);
            // λ_k as the square of the row scale √λ_k that the residual rows use
            // (`metric_rows`), so that both give the same form.
            let s1 = quadric_lambda_lanes(dn, c.k1).sqrt();
            let s2 = quadric_lambda_lanes(dn, c.k2).sqrt();
            let (a0, a1, a2) = (outer(c.n, one), outer(c.e1, s1 * s1), outer(e2, s2 * s2));
            std::array::from_fn(|i| a0[i] + a1[i] + a2[i])
        }
    };
    let ad = V3::new(
        am[0] * d.x + am[1] * d.y + am[2] * d.z,
        am[1] * d.x + am[3] * d.y + am[4] * d.z,
        am[2] * d.x + am[4] * d.y + am[5] * d.z,
    );
    let e2 = d.dot(ad).max(zero);
    let (w, cost) = robust_weight_cost_lanes(p.kernel, e2.sqrt(), T::splat(p.scale));
    let aw = am.map(|v| v * w);
    let r0 = V3::new(aw[0], aw[1], aw[2]);
    let r1 = V3::new(aw[1], aw[3], aw[4]);
    let r2 = V3::new(aw[2], aw[4], aw[5]);
    let v = ad.scale(w);
    let x = c.x;
    // B = [x]× wA, row by row; then H_tl = B [x]×ᵀ, whose (i, j) entry is B_i · ([x]× row j).
    let b0 = r2.scale(x.y).minus(r1.scale(x.z));
    let b1 = r0.scale(x.z).minus(r2.scale(x.x));
    let b2 = r1.scale(x.x).minus(r0.scale(x.y));
    let k0 = V3::new(zero, -x.z, x.y);
    let k1 = V3::new(x.z, zero, -x.x);
    let k2 = V3::new(-x.y, x.x, zero);
    let bt = x.cross(v);
    let h = [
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
    (h, cost)
}

/// Correspondences found but not yet accumulated: up to [`LANES`] of them.
struct Pending {
    x: [[f32; LANES]; 3],
    idx: [u32; LANES],
    dist2: [f32; LANES],
    len: usize,
}

/// Per-lane f64 sums of the [`PARTIAL_LEN`] layout's first 30 entries.
type LaneSums = [[f64; LANES]; 30];

/// Accumulates [`LANES`] pending correspondences at once (the same arithmetic as
/// [`accumulate`], lane by lane) under metric `M`: the constant lets the point metric skip the
/// normals and the plane metric the curvature frames.
#[inline(always)]
fn accumulate_lanes<const M: u32>(
    p: &LinearizeParams,
    model: &[ModelPoint],
    b: &Pending,
    sums: &mut LaneSums,
) {
    let m: [&ModelPoint; LANES] = std::array::from_fn(|l| &model[b.idx[l] as usize]);
    let g = |f: &dyn Fn(&ModelPoint) -> f32| F8(std::array::from_fn(|l| f(m[l])));
    let z = F8::splat(0.0);
    let (n, e1, k1, k2) = match M {
        0 => (V3::new(z, z, z), V3::new(z, z, z), z, z),
        1 => (
            V3::new(g(&|m| m.n[0]), g(&|m| m.n[1]), g(&|m| m.n[2])),
            V3::new(z, z, z),
            z,
            z,
        ),
        _ => (
            V3::new(g(&|m| m.n[0]), g(&|m| m.n[1]), g(&|m| m.n[2])),
            V3::new(g(&|m| m.e1[0]), g(&|m| m.e1[1]), g(&|m| m.e1[2])),
            g(&|m| m.k1),
            g(&|m| m.k2),
        ),
    };
    let c = Corr {
        x: V3::new(F8(b.x[0]), F8(b.x[1]), F8(b.x[2])),
        f: V3::new(g(&|m| m.p[0]), g(&|m| m.p[1]), g(&|m| m.p[2])),
        n,
        e1,
        k1,
        k2,
    };
    let (h, cost) = point_terms(M, p, &c);
    for (t, v) in h.iter().enumerate() {
        v.add_to(&mut sums[t]);
    }
    cost.add_to(&mut sums[27]);
    for s in &mut sums[28] {
        *s += 1.0;
    }
    F8(b.dist2).add_to(&mut sums[29]);
}

/// The partial sums of one chunk of data points (the unit of work of both CPU paths).
///
/// Data points are transformed and looked up eight at a time; their descents are walked one by
/// one (their lengths vary); the correspondences they find are accumulated eight at a time, and
/// the last few of a chunk one by one, with the same per-point arithmetic. The chunk's sum is
/// the lanes' sums, in lane order, then the rest. (Advancing the descents of 64 points in
/// rounds instead, one step of every unfinished walk per round with branch-free lists, so that
/// no walk's end is mispredicted, gave the same sums 20% slower.)
fn chunk_partial(
    field: &SquaredDistanceField,
    chunk: &[Vec3],
    p: &LinearizeParams,
) -> [f64; PARTIAL_LEN] {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, the only feature `chunk_partial_avx2` is compiled with.
        return unsafe { chunk_partial_avx2(field, chunk, p) };
    }
    chunk_partial_lanes(field, chunk, p)
}

/// [`chunk_partial_lanes`] compiled with AVX2, so that an [`F8`] operation is one 8-wide
/// instruction rather than two 4-wide ones. (IEEE arithmetic: the result is bit-identical to the
/// baseline build; Rust does not contract multiplies and adds into FMAs.)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn chunk_partial_avx2(
    field: &SquaredDistanceField,
    chunk: &[Vec3],
    p: &LinearizeParams,
) -> [f64; PARTIAL_LEN] {
    chunk_partial_lanes(field, chunk, p)
}

/// [`chunk_metric`] for the parameters' metric.
#[inline(always)]
fn chunk_partial_lanes(
    field: &SquaredDistanceField,
    chunk: &[Vec3],
    p: &LinearizeParams,
) -> [f64; PARTIAL_LEN] {
    match p.metric {
        0 => chunk_metric::<0>(field, chunk, p),
        1 => chunk_metric::<1>(field, chunk, p),
        _ => chunk_metric::<2>(field, chunk, p),
    }
}

/// The partial sums of one chunk under metric `M` (`p.metric`).
#[inline(always)]
fn chunk_metric<const M: u32>(
    field: &SquaredDistanceField,
    chunk: &[Vec3],
    p: &LinearizeParams,
) -> [f64; PARTIAL_LEN] {
    let model = &field.model.points[..];
    let mut sums: LaneSums = [[0.0; LANES]; 30];
    let mut b = Pending {
        x: [[0.0; LANES]; 3],
        idx: [0; LANES],
        dist2: [0.0; LANES],
        len: 0,
    };
    for group in chunk.chunks(LANES) {
        // Transform and look up the group eight lanes at a time, then walk each descent and
        // queue the correspondences within the maximum distance. (Looking up a whole group
        // before walking overlaps the group's scattered loads.)
        let n = group.len();
        let q = |k: usize| {
            F8(std::array::from_fn(
                |l| if l < n { group[l][k] } else { 0.0 },
            ))
        };
        let (qx, qy, qz) = (q(0), q(1), q(2));
        let r = &p.rows;
        let xs: [F8; 3] = std::array::from_fn(|i| {
            let s = |j: usize| F8::splat(r[i][j]);
            s(0) * qx + s(1) * qy + s(2) * qz + s(3)
        });
        let mut best = [0u32; LANES];
        let found = lookup_lanes(&field.grid, &field.top, &field.cells, xs, n, &mut best);
        let x: [Vec3; LANES] =
            std::array::from_fn(|l| Vec3::new(xs[0].0[l], xs[1].0[l], xs[2].0[l]));
        let mut bd: [f32; LANES] =
            std::array::from_fn(|l| Vec3::from(model[best[l] as usize].p).distance_squared(x[l]));
        prefetch_rows(&field.model.rows, &best, found);
        let mut m = found;
        while m != 0 {
            let l = m.trailing_zeros() as usize;
            m &= m - 1;
            for _ in 0..MAX_DESCENT {
                if !descend_step(&field.model, x[l], &mut best[l], &mut bd[l]) {
                    break;
                }
            }
            if bd[l] > p.max_dist2 {
                continue;
            }
            let k = b.len;
            b.x[0][k] = x[l].x;
            b.x[1][k] = x[l].y;
            b.x[2][k] = x[l].z;
            b.idx[k] = best[l];
            b.dist2[k] = bd[l];
            b.len += 1;
            if b.len == LANES {
                accumulate_lanes::<M>(p, model, &b, &mut sums);
                b.len = 0;
            }
        }
    }
    let mut acc = [0.0f64; PARTIAL_LEN];
    for (a, s) in acc.iter_mut().zip(&sums) {
        *a = s.iter().sum();
    }
    for l in 0..b.len {
        let x = Vec3::new(b.x[0][l], b.x[1][l], b.x[2][l]);
        accumulate(p, x, &model[b.idx[l] as usize], b.dist2[l], &mut acc);
    }
    acc
}

/// Asks the cache for the neighbour rows that the found lanes' walks start from. The walks run
/// one after another, each a chain of dependent loads, so that without this a walk's first row
/// is only requested once the previous walk has ended. (Looking up the next group before
/// walking this one, to put its loads in flight too, gained less than this alone.)
#[inline(always)]
fn prefetch_rows(rows: &[NeighborRow], best: &[u32; LANES], found: u32) {
    #[cfg(target_arch = "x86_64")]
    {
        let mut m = found;
        while m != 0 {
            let l = m.trailing_zeros() as usize;
            m &= m - 1;
            let r: *const NeighborRow = &rows[best[l] as usize];
            // SAFETY: `r` points into `rows`, and a row is 128 bytes, so both lines are in
            // bounds (a prefetch has no architectural effect anyway).
            unsafe {
                use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
                _mm_prefetch::<_MM_HINT_T0>(r.cast());
                _mm_prefetch::<_MM_HINT_T0>(r.cast::<i8>().add(64));
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (rows, best, found);
}

const _: () = assert!(std::mem::size_of::<NeighborRow>() == 128);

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

/// The first `p.n_points` of `data` (all of it if `p` asks for more): the points a stage source
/// that holds the data itself (classic ICP, the funnel's shared fields) evaluates, the coarse
/// subset leading.
pub(crate) fn leading<'a, T>(data: &'a [T], p: &LinearizeParams) -> &'a [T] {
    &data[..(p.n_points as usize).min(data.len())]
}

/// Linearizes every data point (rayon over fixed chunks) and reduces to one [`LinearSystem`].
///
/// The stage twin itself: it does not call [`LinearizeParams::check`] (the backends do), so
/// that it stays the shader's arithmetic and nothing else.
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
            let Some((x, idx, _)) = correspond(p, field, q) else {
                return -1.0;
            };
            let m = &field.model.points[idx as usize];
            let d = x - Vec3::from(m.p);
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
pub(crate) mod tests {
    use super::*;
    use crate::field::{FieldOptions, Model};
    use crate::metric::robust_weight_cost;
    use crate::metric::{Metric, RobustKernel};
    use crate::se3;
    use crate::PointCloud;
    use glam::DVec3;
    use nalgebra::{Isometry3, Vector6};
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
        metric: Metric,
        t0: &Isometry3<f64>,
        t: &Isometry3<f64>,
    ) -> f64 {
        let p0 = LinearizeParams::new(
            t0,
            0.1,
            metric,
            crate::metric::RobustKernel::None,
            1.0,
            pts.len() as u32,
        );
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
            let n = metric_rows(metric.code(), m, d0, &mut rows);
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
            let p = LinearizeParams::new(
                &t0,
                0.1,
                metric,
                crate::metric::RobustKernel::None,
                1.0,
                pts.len() as u32,
            );
            let sys = linearize(&f, &pts, &p);
            assert!(sys.inliers > 1000, "{metric}: {} inliers", sys.inliers);
            // d cost / dξ = 2 b, from central differences of the frozen-correspondence cost.
            let h = 1e-5;
            for k in 0..6 {
                let mut e = Vector6::zeros();
                e[k] = h;
                let cp = frozen_cost(&f, &pts, metric, &t0, &se3::retract(&t0, &e));
                let cm = frozen_cost(&f, &pts, metric, &t0, &se3::retract(&t0, &(-e)));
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
            for kernel in [
                RobustKernel::None,
                RobustKernel::Huber,
                RobustKernel::GemanMcClure,
            ] {
                let p = LinearizeParams::new(&t0, 0.1, metric, kernel, 0.01, pts.len() as u32);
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
        let p = LinearizeParams::new(
            &t0,
            0.1,
            Metric::Quadric,
            crate::metric::RobustKernel::Huber,
            0.01,
            pts.len() as u32,
        );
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
        let p = LinearizeParams::new(
            &t0,
            0.02,
            Metric::Point,
            crate::metric::RobustKernel::None,
            1.0,
            pts.len() as u32,
        );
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

    #[test]
    fn eight_lane_terms_equal_one_point_terms_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut v = || {
            let a = Vec3::new(
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
            );
            a.normalize_or(Vec3::Z)
        };
        for round in 0..50 {
            // Eight correspondences with both signs of d·κ and residuals on both sides of the
            // kernel scale.
            let lanes: Vec<Corr<f32>> = (0..LANES)
                .map(|l| {
                    let n = v();
                    let e1 = n.any_orthonormal_vector();
                    let f = v() * 2.0;
                    let x = f + v() * (0.002 + 0.01 * l as f32);
                    let k = |s: f32| s * (1.0 + round as f32);
                    Corr {
                        x: V3::new(x.x, x.y, x.z),
                        f: V3::new(f.x, f.y, f.z),
                        n: V3::new(n.x, n.y, n.z),
                        e1: V3::new(e1.x, e1.y, e1.z),
                        k1: k(if l % 2 == 0 { 3.0 } else { -2.0 }),
                        k2: k(if l % 3 == 0 { -5.0 } else { 0.5 }),
                    }
                })
                .collect();
            let g = |f: &dyn Fn(&Corr<f32>) -> f32| F8(std::array::from_fn(|l| f(&lanes[l])));
            let c8 = Corr {
                x: V3::new(g(&|c| c.x.x), g(&|c| c.x.y), g(&|c| c.x.z)),
                f: V3::new(g(&|c| c.f.x), g(&|c| c.f.y), g(&|c| c.f.z)),
                n: V3::new(g(&|c| c.n.x), g(&|c| c.n.y), g(&|c| c.n.z)),
                e1: V3::new(g(&|c| c.e1.x), g(&|c| c.e1.y), g(&|c| c.e1.z)),
                k1: g(&|c| c.k1),
                k2: g(&|c| c.k2),
            };
            for metric in Metric::ALL {
                for kernel in RobustKernel::ALL {
                    let p =
                        LinearizeParams::new(&Isometry3::identity(), 1.0, metric, kernel, 0.01, 8);
                    let (h8, c8v) = point_terms(metric.code(), &p, &c8);
                    for (l, c) in lanes.iter().enumerate() {
                        let (h, cost) = point_terms(metric.code(), &p, c);
                        for t in 0..TERMS {
                            assert_eq!(
                                h8[t].0[l].to_bits(),
                                h[t].to_bits(),
                                "metric {metric} kernel {kernel} lane {l} term {t}"
                            );
                        }
                        assert_eq!(c8v.0[l].to_bits(), cost.to_bits());
                    }
                }
            }
        }
    }

    #[test]
    fn chunk_sums_equal_the_per_point_sums() {
        // The eight-lane accumulation against linearize_point (one point at a time, one f64
        // sum), on a count that leaves a remainder in both the chunks and the lanes.
        let f = field();
        let pts: Vec<Vec3> = (f.model.points.iter())
            .map(|m| Vec3::from(m.p) + Vec3::new(0.004, -0.003, 0.006))
            .take(3 * CHUNK + 1237)
            .collect();
        let t0 = se3::exp(&Vector6::new(0.01, -0.02, 0.015, 0.003, 0.002, -0.004));
        for metric in Metric::ALL {
            let p = LinearizeParams::new(
                &t0,
                0.1,
                metric,
                crate::metric::RobustKernel::Huber,
                0.01,
                pts.len() as u32,
            );
            let sys = linearize(&f, &pts, &p);
            let mut acc = [0.0f64; PARTIAL_LEN];
            let mut matched = 0;
            for &q in &pts {
                matched += linearize_point(&p, &f, q, &mut acc) as u64;
            }
            let want = LinearSystem::from_partial(&acc);
            assert_eq!(sys.inliers, matched);
            assert!(matched as usize > pts.len() / 2, "{metric}: {matched}");
            assert!((sys.h - want.h).abs().max() <= 1e-12 * want.h.abs().max());
            assert!((sys.b - want.b).abs().max() <= 1e-12 * want.b.abs().max());
            assert!((sys.cost - want.cost).abs() <= 1e-12 * want.cost);
            assert!((sys.sq_dist - want.sq_dist).abs() <= 1e-12 * want.sq_dist);
        }
    }
}
