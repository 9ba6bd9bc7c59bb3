//! A pose graph on SE(3), optimised by Levenberg–Marquardt with a line process on its edges
//! (Choi, Zhou and Koltun 2015, "Robust reconstruction of indoor scenes").
//!
//! **Frames.** Node `k` has the pose `T_world_k`. An edge `(i, j)` measures `Z_ij ≈ T_i⁻¹ T_j`,
//! the `T_target_source` of registering scan `j` (source) to scan `i` (target). Its error is the
//! left discrepancy in frame `i`, `e = Log(T_i⁻¹ T_j Z_ij⁻¹)` (d2reg's `(ω, v)` convention), and
//! its information `Ω` is the registration's `H` for left increments of `T_target_source`
//! about the origin of frame `i` ([`crate::Registration::information_about`] at `[0, 0, 0]`),
//! that is `eᵀ Ω e` is the sum over the edge's `n` inlier points of their squared
//! displacement under the discrepancy.
//!
//! **Robustness.** Every edge carries a weight `l ∈ [0, 1]`; the objective is
//! `Σ l eᵀΩe / τ² + μ Σ n (√l − 1)²`, whose minimiser over `l` is `l = (1 / (1 + d²))²` with
//! `d² = eᵀΩe / (n τ²)`: the squared RMS displacement of the edge's points, in units of the
//! distance scale `τ`. So an edge whose points would move by τ RMS to agree with the graph
//! gets a quarter weight, and the edges under a quarter are switched off at the end (the
//! pruning rule of the paper). The paper holds odometry edges at weight 1: there they come
//! from a tracked camera. Here they are registrations like any other (by the global search
//! when no initial poses are given) and can be wrong, and an edge held at weight 1 is never
//! seen to be: its quadratic cost grows without bound, so one grossly wrong odometry edge
//! outweighs every loop closure that disagrees with it, and the graph bends to it (the loops
//! are switched off instead). So every edge is weighed alike, and where two edges disagree
//! about a scan, the one its points (its `Ω`) support more wins. What the trust in odometry
//! gave, a start in the right basin, comes from the initial poses instead (in
//! [`super::solve`], a spanning tree of the edges the cycle test vouched for). Before that,
//! cycles of three edges that do not close reject loop edges no consistent cycle vouches for
//! ([`cycle_test`]).
//!
//! The normal equations are sparse (a 6x6 block per node and per edge); they are solved by
//! nalgebra-sparse's Cholesky with node 0 fixed (the gauge).

use nalgebra::{Isometry3, Matrix6, Vector6};
use nalgebra_sparse::{factorization::CscCholesky, CooMatrix, CscMatrix};
use serde::Serialize;

use crate::error::Error;
use crate::se3;

/// What an edge is: consecutive scans, or any other pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeKind {
    /// Consecutive scans, which overlap by construction: vouched for in the cycle test (never
    /// rejected by it), and weighed by the line process like any edge.
    Odometry,
    /// Any other pair: judged by the cycle test and the line process.
    Loop,
}

/// One pairwise measurement.
#[derive(Clone, Debug)]
pub struct Edge {
    /// Target scan.
    pub i: usize,
    /// Source scan.
    pub j: usize,
    /// `Z_ij ≈ T_i⁻¹ T_j`.
    pub measurement: Isometry3<f64>,
    /// `Ω` (see the module docs).
    pub information: Matrix6<f64>,
    /// Inlier points behind `Ω` (at least 1).
    pub points: f64,
    /// Odometry or loop.
    pub kind: EdgeKind,
}

/// Options of [`optimize`].
#[derive(Clone, Debug)]
pub struct GraphOptions {
    /// Distance scale `τ` of the line process (world units): an edge whose points would move
    /// by `τ` RMS to agree with the graph gets weight ¼ and is switched off.
    pub tau: f64,
    /// Levenberg–Marquardt iterations at most (per round).
    pub max_iterations: usize,
    /// Fixed node (the gauge).
    pub fixed: usize,
}

impl Default for GraphOptions {
    fn default() -> Self {
        Self {
            tau: 0.05,
            max_iterations: 100,
            fixed: 0,
        }
    }
}

/// What [`optimize`] did.
#[derive(Clone, Debug, Serialize)]
pub struct GraphReport {
    /// Final line-process weight of every edge, in the order given.
    pub weights: Vec<f64>,
    /// Edges switched off by the line process (weight under ¼), odometry or loop, indices into
    /// the edges.
    pub switched_off: Vec<usize>,
    /// RMS point displacement `d·τ` of every edge at the result (world units).
    pub residuals: Vec<f64>,
    /// Iterations over both rounds.
    pub iterations: usize,
    /// Final objective (kept edges, weight 1).
    pub cost: f64,
}

/// `e = Log(T_i⁻¹ T_j Z⁻¹)`.
pub fn edge_error(poses: &[Isometry3<f64>], e: &Edge) -> Vector6<f64> {
    se3::log(&(poses[e.i].inverse() * poses[e.j] * e.measurement.inverse()))
}

/// Jacobians of [`edge_error`] with respect to left increments of `T_i` and `T_j` (world
/// frame): with `A = Ad(T_i⁻¹)` and `E` the error's motion, `E ← Exp(A(δ_j − δ_i)) E`, so
/// `∂e/∂δ_j = J_l⁻¹(e) A` and `∂e/∂δ_i = −J_l⁻¹(e) A`, with `J_l⁻¹(e) ≈ I + ½ ad(e)`
/// (first order; exact at `e = 0`, which is where consistent edges sit).
pub fn edge_jacobians(poses: &[Isometry3<f64>], e: &Edge) -> (Matrix6<f64>, Matrix6<f64>) {
    let err = edge_error(poses, e);
    let a = se3::adjoint(&poses[e.i].inverse());
    let jl_inv = Matrix6::identity() - 0.5 * ad(&err);
    let jj = jl_inv * a;
    (-jj, jj)
}

/// The small adjoint `ad(ξ)` of `ξ = (ω, v)`: `[[ω]×, 0], [[v]×, [ω]×]]`.
fn ad(xi: &Vector6<f64>) -> Matrix6<f64> {
    let w = nalgebra::Vector3::new(xi[0], xi[1], xi[2]).cross_matrix();
    let v = nalgebra::Vector3::new(xi[3], xi[4], xi[5]).cross_matrix();
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&w);
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(&v);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(&w);
    m
}

/// `d²` of an edge (see the module docs).
fn d2(poses: &[Isometry3<f64>], e: &Edge, tau: f64) -> f64 {
    let r = edge_error(poses, e);
    (r.transpose() * e.information * r)[0].max(0.0) / (e.points.max(1.0) * tau * tau)
}

/// Optimises `poses` (initial values in, result out) over `edges`: a first round with the line
/// process on every edge, then a second with the edges it switched off left out and every
/// other edge at weight 1. The line process finds the optimum near the initial poses: give
/// poses the credible edges agree with.
///
/// # Errors
/// [`Error::InvalidInput`] for an edge naming a node that does not exist, a non-positive `tau`,
/// or a fixed node out of range; [`Error::Degenerate`] when the graph is not connected (solve
/// each of [`super::components`] on its own) or its normal equations cannot be factored.
pub fn optimize(
    poses: &mut [Isometry3<f64>],
    edges: &[Edge],
    opts: &GraphOptions,
) -> Result<GraphReport, Error> {
    let n = poses.len();
    if !(opts.tau > 0.0 && opts.tau.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "the pose graph's distance scale must be positive, got {}",
            opts.tau
        )));
    }
    if opts.fixed >= n {
        return Err(Error::InvalidInput(format!(
            "fixed node {} of a graph of {n} nodes",
            opts.fixed
        )));
    }
    if let Some(e) = edges.iter().find(|e| e.i >= n || e.j >= n || e.i == e.j) {
        return Err(Error::InvalidInput(format!(
            "edge ({}, {}) in a graph of {n} nodes",
            e.i, e.j
        )));
    }
    let reached = super::components(n, edges.iter().map(|e| (e.i, e.j)));
    if let Some(c) = reached.iter().find(|c| !c.contains(&opts.fixed)) {
        return Err(Error::Degenerate(format!(
            "the pose graph is not connected: nodes {c:?} are not linked to node {} by any \
             edge (solve each component on its own: multiway::components)",
            opts.fixed
        )));
    }
    let mut weights: Vec<f64> = vec![1.0; edges.len()];
    let mut iterations = lm(poses, edges, &mut weights, opts, true)?;
    let switched_off: Vec<usize> = (0..edges.len()).filter(|&k| weights[k] < 0.25).collect();
    for w in weights.iter_mut() {
        *w = if *w < 0.25 { 0.0 } else { 1.0 };
    }
    iterations += lm(poses, edges, &mut weights, opts, false)?;
    let final_weights = {
        // The line-process weights the kept edges would have at the result (diagnostic).
        let mut w: Vec<f64> = edges
            .iter()
            .map(|e| (1.0 / (1.0 + d2(poses, e, opts.tau))).powi(2))
            .collect();
        for &k in &switched_off {
            w[k] = w[k].min(0.25 - f64::EPSILON);
        }
        w
    };
    let residuals = edges
        .iter()
        .map(|e| d2(poses, e, opts.tau).sqrt() * opts.tau)
        .collect();
    let cost = objective(poses, edges, &weights, opts.tau);
    Ok(GraphReport {
        weights: final_weights,
        switched_off,
        residuals,
        iterations,
        cost,
    })
}

/// `Σ w eᵀΩe / τ²`.
fn objective(poses: &[Isometry3<f64>], edges: &[Edge], w: &[f64], tau: f64) -> f64 {
    edges
        .iter()
        .zip(w)
        .map(|(e, &l)| {
            let r = edge_error(poses, e);
            l * (r.transpose() * e.information * r)[0] / (tau * tau)
        })
        .sum()
}

/// The line process's penalty `Σ n (√l − 1)²`.
fn penalty(edges: &[Edge], w: &[f64]) -> f64 {
    edges
        .iter()
        .zip(w)
        .map(|(e, &l)| e.points.max(1.0) * (l.sqrt() - 1.0).powi(2))
        .sum()
}

/// Levenberg–Marquardt on the weighted graph; with `line`, the weights are updated to their
/// closed-form optimum after every accepted step. Returns the iterations run.
fn lm(
    poses: &mut [Isometry3<f64>],
    edges: &[Edge],
    w: &mut [f64],
    opts: &GraphOptions,
    line: bool,
) -> Result<usize, Error> {
    let update_weights = |poses: &[Isometry3<f64>], w: &mut [f64]| {
        if line {
            for (k, e) in edges.iter().enumerate() {
                w[k] = (1.0 / (1.0 + d2(poses, e, opts.tau))).powi(2);
            }
        }
    };
    update_weights(poses, w);
    let total = |poses: &[Isometry3<f64>], w: &[f64]| {
        objective(poses, edges, w, opts.tau) + if line { penalty(edges, w) } else { 0.0 }
    };
    let mut cost = total(poses, w);
    let mut lambda = 1e-6;
    let mut iters = 0;
    while iters < opts.max_iterations {
        iters += 1;
        let (h, b) = normal_equations(poses, edges, w, opts);
        let step = match solve(&h, &b, lambda, poses.len(), opts.fixed) {
            Some(s) => s,
            None if lambda < 1e8 => {
                lambda *= 10.0;
                continue;
            }
            None => {
                return Err(Error::Degenerate(
                    "the pose graph's normal equations are singular (a node no edge \
                     reaches?)"
                        .into(),
                ))
            }
        };
        let trial: Vec<Isometry3<f64>> = poses
            .iter()
            .enumerate()
            .map(|(k, p)| se3::retract(p, &step.fixed_rows::<6>(6 * k).into_owned()))
            .collect();
        let mut trial_w = w.to_vec();
        update_weights(&trial, &mut trial_w);
        let trial_cost = total(&trial, &trial_w);
        if trial_cost < cost {
            let small = step.amax() < 1e-10;
            let rel = (cost - trial_cost) / cost.max(1e-300);
            poses.copy_from_slice(&trial);
            w.copy_from_slice(&trial_w);
            cost = trial_cost;
            lambda = (lambda / 10.0).max(1e-12);
            if small || rel < 1e-12 {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    Ok(iters)
}

/// A 6x6 block of the normal equations at (block row, block column).
type Block = (usize, usize, Matrix6<f64>);

/// The dense per-block normal equations as (block row, block column, 6x6) triplets and the
/// gradient, over 6 unknowns per node.
fn normal_equations(
    poses: &[Isometry3<f64>],
    edges: &[Edge],
    w: &[f64],
    opts: &GraphOptions,
) -> (Vec<Block>, nalgebra::DVector<f64>) {
    let mut blocks = Vec::with_capacity(edges.len() * 4);
    let mut b = nalgebra::DVector::zeros(6 * poses.len());
    let s = 1.0 / (opts.tau * opts.tau);
    for (e, &l) in edges.iter().zip(w) {
        if l == 0.0 {
            continue;
        }
        let r = edge_error(poses, e);
        let (ji, jj) = edge_jacobians(poses, e);
        let om = e.information * (l * s);
        let (i, j) = (e.i, e.j);
        blocks.push((i, i, ji.transpose() * om * ji));
        blocks.push((i, j, ji.transpose() * om * jj));
        blocks.push((j, i, jj.transpose() * om * ji));
        blocks.push((j, j, jj.transpose() * om * jj));
        let gi = ji.transpose() * om * r;
        let gj = jj.transpose() * om * r;
        for a in 0..6 {
            b[6 * i + a] += gi[a];
            b[6 * j + a] += gj[a];
        }
    }
    (blocks, b)
}

/// Solves `(H + λ diag H) δ = −b` with node `fixed` held at 0, by sparse Cholesky. `None` when
/// the matrix is not positive definite.
fn solve(
    blocks: &[Block],
    b: &nalgebra::DVector<f64>,
    lambda: f64,
    nodes: usize,
    fixed: usize,
) -> Option<nalgebra::DVector<f64>> {
    // Unknowns: every node but the fixed one, in order.
    let col = |k: usize| -> Option<usize> {
        match k.cmp(&fixed) {
            std::cmp::Ordering::Less => Some(6 * k),
            std::cmp::Ordering::Equal => None,
            std::cmp::Ordering::Greater => Some(6 * (k - 1)),
        }
    };
    let dim = 6 * (nodes - 1);
    if dim == 0 {
        return Some(nalgebra::DVector::zeros(6 * nodes));
    }
    let mut diag = vec![0.0f64; dim];
    let mut coo = CooMatrix::new(dim, dim);
    for (bi, bj, m) in blocks {
        let (Some(ri), Some(cj)) = (col(*bi), col(*bj)) else {
            continue;
        };
        for a in 0..6 {
            for c in 0..6 {
                let v = m[(a, c)];
                if v != 0.0 {
                    coo.push(ri + a, cj + c, v);
                }
                if ri == cj && a == c {
                    diag[ri + a] += v;
                }
            }
        }
    }
    for (k, d) in diag.iter().enumerate() {
        // Damping, with a floor so that a block with a zero diagonal still factors.
        coo.push(k, k, lambda * d.max(1e-12) + 1e-12);
    }
    let csc = CscMatrix::from(&coo);
    let chol = CscCholesky::factor(&csc).ok()?;
    let mut rhs = nalgebra::DMatrix::zeros(dim, 1);
    for k in 0..nodes {
        if let Some(c) = col(k) {
            for a in 0..6 {
                rhs[(c + a, 0)] = -b[6 * k + a];
            }
        }
    }
    let x = chol.solve(&rhs);
    if x.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut out = nalgebra::DVector::zeros(6 * nodes);
    for k in 0..nodes {
        if let Some(c) = col(k) {
            for a in 0..6 {
                out[6 * k + a] = x[(c + a, 0)];
            }
        }
    }
    Some(out)
}

/// Rejects loop edges by cycles of three: a triangle `(i, j, k)` whose three edges compose to
/// nearly the identity (`Z_ij Z_jk Z_ki`, its points moved by at most `3 τ` at `radius`)
/// vouches for its edges, unless exactly one of them is an odometry edge (then its two loops
/// join one scan to two consecutive, overlapping scans, and are wrong together when that
/// scan matches repeated structure: on 3DMatch's home_at, loops 10-40 and 10-41 closed such
/// a triangle 1-3 m off the truth); in a triangle that does not close, an edge nothing
/// vouches for is rejected when the other two are vouched for. Returns the rejected edges'
/// indices, ascending; edges in no triangle are left to the line process.
///
/// An odometry edge counts as vouched for: consecutive scans overlap by construction, so its
/// prior is at least as good as the word of one closing triangle, and a triangle that does not
/// close is no evidence against it. Blaming the one unvouched edge of a failed triangle is
/// right for loop closures, which are wrong about as often as not at low fitness; for odometry
/// it is not: one closing triangle of three wrong edges (scans misregistered the same way to
/// a repeated structure) vouches for a wrong edge next to a scan's only right one, and the
/// rule then rejects that right odometry edge and keeps the wrong one. Odometry edges are
/// judged by [`optimize`] instead, against every cycle at once.
pub fn reject_by_cycles(edges: &[Edge], tau: f64, radius: f64) -> Vec<usize> {
    cycle_test(edges, tau, radius).rejected
}

/// What [`cycle_test`] found.
#[derive(Clone, Debug)]
pub struct CycleTest {
    /// The rejected edges' indices, ascending ([`reject_by_cycles`]).
    pub rejected: Vec<usize>,
    /// Per edge: vouched for (an odometry edge, or an edge of a closing triangle that does not
    /// hold exactly one odometry edge). After the test, vouched loop edges are mostly right
    /// and the others mostly wrong (on two 3DMatch scenes of 60 fragments, at fitness 0.3,
    /// when every closing triangle vouched: 130 right and 21 wrong vouched loops against 2
    /// right and 127 wrong unvouched ones, and 549 and 37 against 1 and 35).
    pub vouched: Vec<bool>,
    /// Per edge: the closing triangles that vouch for it (those that do not hold exactly one
    /// odometry edge). A wrong loop seldom has two: on home_at's 60 fragments, 11 of 293
    /// wrong loops against 75 of 152 right ones.
    pub closings: Vec<usize>,
}

/// [`reject_by_cycles`], and which edges are vouched for.
pub fn cycle_test(edges: &[Edge], tau: f64, radius: f64) -> CycleTest {
    use std::collections::HashMap;
    // Z between two nodes in either direction, by the first edge joining them.
    let mut by_pair: HashMap<(usize, usize), usize> = HashMap::new();
    for (k, e) in edges.iter().enumerate() {
        by_pair.entry((e.i.min(e.j), e.i.max(e.j))).or_insert(k);
    }
    let z = |a: usize, b: usize| -> Option<(usize, Isometry3<f64>)> {
        let &k = by_pair.get(&(a.min(b), a.max(b)))?;
        let e = &edges[k];
        // Z_ab maps b into a.
        Some(if e.i == a {
            (k, e.measurement)
        } else {
            (k, e.measurement.inverse())
        })
    };
    let mut neighbours: HashMap<usize, Vec<usize>> = HashMap::new();
    for &(a, b) in by_pair.keys() {
        neighbours.entry(a).or_default().push(b);
        neighbours.entry(b).or_default().push(a);
    }
    let mut triangles: Vec<([usize; 3], bool)> = Vec::new();
    let mut keys: Vec<(usize, usize)> = by_pair.keys().copied().collect();
    keys.sort_unstable();
    for (a, b) in keys {
        let mut common: Vec<usize> = neighbours[&a]
            .iter()
            .copied()
            .filter(|&c| c > b && neighbours[&b].contains(&c))
            .collect();
        common.sort_unstable();
        for c in common {
            let (Some((kab, zab)), Some((kbc, zbc)), Some((kca, zca))) =
                (z(a, b), z(b, c), z(c, a))
            else {
                continue;
            };
            let (rot, trans) = se3::magnitude(&(zab * zbc * zca));
            triangles.push(([kab, kbc, kca], trans + radius * rot <= 3.0 * tau));
        }
    }
    let mut vouched: Vec<bool> = edges.iter().map(|e| e.kind == EdgeKind::Odometry).collect();
    let mut closings = vec![0usize; edges.len()];
    for (t, closes) in &triangles {
        let odometry = t
            .iter()
            .filter(|&&k| edges[k].kind == EdgeKind::Odometry)
            .count();
        // One odometry edge and two loops: the loops join one scan to two consecutive ones,
        // which overlap by construction, so a wrong alignment of that scan to repeated
        // structure makes both loops wrong in the same way and the triangle closes anyway.
        // Its closing is one piece of evidence seen twice, not a check.
        if *closes && odometry != 1 {
            for &k in t {
                vouched[k] = true;
                closings[k] += 1;
            }
        }
    }
    let mut rejected = vec![false; edges.len()];
    for (t, closes) in &triangles {
        if *closes {
            continue;
        }
        let unvouched: Vec<usize> = t.iter().copied().filter(|&k| !vouched[k]).collect();
        if let [k] = unvouched[..] {
            rejected[k] = true;
        }
    }
    CycleTest {
        rejected: (0..edges.len()).filter(|&k| rejected[k]).collect(),
        vouched,
        closings,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

    fn random_pose(seed: u64, r: f64, t: f64) -> Isometry3<f64> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v = Vector6::from_fn(|k, _| rng.random_range(-1.0..1.0) * if k < 3 { r } else { t });
        se3::exp(&v)
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let poses = vec![random_pose(1, 0.8, 2.0), random_pose(2, 0.8, 2.0)];
        // A measurement near, but not at, the poses' relative motion.
        let z = poses[0].inverse() * poses[1] * random_pose(3, 0.05, 0.05);
        let e = Edge {
            i: 0,
            j: 1,
            measurement: z,
            information: Matrix6::identity(),
            points: 1.0,
            kind: EdgeKind::Loop,
        };
        let (ji, jj) = edge_jacobians(&poses, &e);
        let h = 1e-6;
        for (node, j) in [(0, ji), (1, jj)] {
            for a in 0..6 {
                let mut d = Vector6::zeros();
                d[a] = h;
                let mut p = poses.clone();
                p[node] = se3::retract(&p[node], &d);
                let mut m = poses.clone();
                m[node] = se3::retract(&m[node], &(-d));
                let fd = (edge_error(&p, &e) - edge_error(&m, &e)) / (2.0 * h);
                let diff = (fd - j.column(a)).amax();
                // First-order J_l⁻¹: exact up to O(|e|²) ~ 1e-3 at this error.
                assert!(
                    diff < 5e-3,
                    "node {node} column {a}: {diff}\n{fd}\n{}",
                    j.column(a)
                );
            }
        }
    }

    #[test]
    fn a_consistent_chain_with_a_loop_is_solved_exactly() {
        let truth: Vec<Isometry3<f64>> = (0..6).map(|k| random_pose(10 + k, 0.5, 1.0)).collect();
        let mut edges = Vec::new();
        for (i, j, kind) in [
            (0, 1, EdgeKind::Odometry),
            (1, 2, EdgeKind::Odometry),
            (2, 3, EdgeKind::Odometry),
            (3, 4, EdgeKind::Odometry),
            (4, 5, EdgeKind::Odometry),
            (5, 0, EdgeKind::Loop),
            (1, 4, EdgeKind::Loop),
        ] {
            edges.push(Edge {
                i,
                j,
                measurement: truth[i].inverse() * truth[j],
                information: Matrix6::identity() * 100.0,
                points: 100.0,
                kind,
            });
        }
        // Start from perturbed poses, node 0 at its truth.
        let mut poses: Vec<Isometry3<f64>> = truth
            .iter()
            .enumerate()
            .map(|(k, t)| {
                if k == 0 {
                    *t
                } else {
                    random_pose(30 + k as u64, 0.1, 0.1) * t
                }
            })
            .collect();
        let r = optimize(&mut poses, &edges, &GraphOptions::default()).unwrap();
        assert!(r.switched_off.is_empty(), "{r:?}");
        for (p, t) in poses.iter().zip(&truth) {
            let (rot, trans) = se3::distance(p, t);
            assert!(rot < 1e-9 && trans < 1e-9, "{rot} {trans}");
        }
    }

    #[test]
    fn bad_graphs_are_errors() {
        let mut poses = vec![Isometry3::identity(); 3];
        let e = Edge {
            i: 0,
            j: 3,
            measurement: Isometry3::identity(),
            information: Matrix6::identity(),
            points: 1.0,
            kind: EdgeKind::Odometry,
        };
        assert!(matches!(
            optimize(
                &mut poses,
                std::slice::from_ref(&e),
                &GraphOptions::default()
            ),
            Err(Error::InvalidInput(_))
        ));
        // Node 2 reached by no edge.
        let e = Edge { j: 1, ..e };
        let err = optimize(&mut poses, &[e], &GraphOptions::default()).unwrap_err();
        assert!(
            matches!(&err, Error::Degenerate(m) if m.contains("[2]")),
            "{err}"
        );
    }

    fn edge(i: usize, j: usize, z: Isometry3<f64>, kind: EdgeKind) -> Edge {
        Edge {
            i,
            j,
            measurement: z,
            information: Matrix6::identity() * 100.0,
            points: 100.0,
            kind,
        }
    }

    #[test]
    fn a_consistent_wrong_triangle_does_not_reject_a_right_odometry_edge() {
        // Scans 0..4; scan 1 registered wrongly, and consistently, to 0 and to 3 (where a
        // repeated structure puts it): the triangle (0, 1, 3) closes with two wrong edges.
        // Scan 1's one right edge is the odometry edge (1, 2).
        let truth: Vec<Isometry3<f64>> = (0..4).map(|k| random_pose(40 + k, 0.3, 1.0)).collect();
        let misplaced = truth[1] * se3::exp(&Vector6::new(0.2, -0.3, 0.4, 0.5, 0.2, -0.1));
        let rel = |i: usize, j: usize| truth[i].inverse() * truth[j];
        let edges = |kind_12: EdgeKind| {
            vec![
                edge(0, 1, truth[0].inverse() * misplaced, EdgeKind::Odometry),
                edge(1, 2, rel(1, 2), kind_12),
                edge(2, 3, rel(2, 3), EdgeKind::Odometry),
                edge(0, 2, rel(0, 2), EdgeKind::Loop),
                edge(0, 3, rel(0, 3), EdgeKind::Loop),
                edge(1, 3, misplaced.inverse() * truth[3], EdgeKind::Loop),
            ]
        };
        // The closing triangles (0, 1, 3) and (0, 2, 3) hold one odometry edge each, so they
        // vouch for nothing. As a loop edge, (1, 2) shares each failing triangle, (0, 1, 2)
        // and (1, 2, 3), with another unvouched loop, so nothing is rejected by cycles (the
        // line process weighs them).
        let loop_12 = edges(EdgeKind::Loop);
        assert!(reject_by_cycles(&loop_12, 0.01, 1.0).is_empty());
        // As the odometry edge, (1, 2) is kept whatever the triangles say; (0, 1, 2) fails with
        // the loop (0, 2) as its one unvouched edge and (1, 2, 3) with (1, 3), so both loops
        // are rejected: the wrong one and, next to the wrong odometry edge (0, 1), a right one.
        let odometry = edges(EdgeKind::Odometry);
        assert_eq!(reject_by_cycles(&odometry, 0.01, 1.0), vec![3, 5]);
        let t = cycle_test(&odometry, 0.01, 1.0);
        assert_eq!(t.vouched, vec![true, true, true, false, false, false]);
    }

    #[test]
    fn two_wrong_loops_from_one_scan_to_consecutive_scans_do_not_vouch_for_each_other() {
        // A chain 0-1-2-3-4 of right odometry edges; scan 0 matched wrongly, and consistently,
        // to the overlapping scans 3 and 4 (repeated structure): the triangle (0, 3, 4)
        // closes. Right loops (0, 2) and (2, 4) close triangles with two odometry edges.
        let truth: Vec<Isometry3<f64>> = (0..5).map(|k| random_pose(70 + k, 0.3, 1.0)).collect();
        let misplaced = truth[0] * se3::exp(&Vector6::new(0.3, 0.2, -0.4, 0.6, -0.3, 0.2));
        let rel = |i: usize, j: usize| truth[i].inverse() * truth[j];
        let mut edges: Vec<Edge> = (0..4)
            .map(|k| edge(k, k + 1, rel(k, k + 1), EdgeKind::Odometry))
            .collect();
        edges.push(edge(0, 2, rel(0, 2), EdgeKind::Loop));
        edges.push(edge(2, 4, rel(2, 4), EdgeKind::Loop));
        edges.push(edge(0, 3, misplaced.inverse() * truth[3], EdgeKind::Loop));
        edges.push(edge(0, 4, misplaced.inverse() * truth[4], EdgeKind::Loop));
        let t = cycle_test(&edges, 0.01, 1.0);
        // (0, 3, 4) closes but vouches for neither wrong loop; (0, 2, 3) and (0, 2, 4) fail
        // with a vouched right loop, so each wrong loop is the one unvouched edge and goes.
        assert_eq!(
            t.vouched,
            vec![true, true, true, true, true, true, false, false]
        );
        assert_eq!(t.rejected, vec![6, 7]);
    }

    #[test]
    fn a_grossly_wrong_odometry_edge_is_switched_off() {
        // A ring of 8 scans with loops to the scans two ahead; the odometry edge (3, 4) is
        // wrong by 30 degrees and 0.4 m. Held at weight 1 it would outweigh every loop around
        // it (its quadratic cost has no bound) and bend the ring.
        let n = 8;
        let truth: Vec<Isometry3<f64>> = (0..n)
            .map(|k| random_pose(60 + k as u64, 0.5, 1.0))
            .collect();
        let rel = |i: usize, j: usize| truth[i].inverse() * truth[j];
        let mut edges = Vec::new();
        for k in 0..n {
            let j = (k + 1) % n;
            let z = if k == 3 {
                rel(3, 4) * se3::exp(&Vector6::new(0.5, 0.1, -0.1, 0.4, 0.0, 0.1))
            } else {
                rel(k, j)
            };
            let kind = if j == k + 1 {
                EdgeKind::Odometry
            } else {
                EdgeKind::Loop
            };
            edges.push(edge(k, j, z, kind));
            edges.push(edge(k, (k + 2) % n, rel(k, (k + 2) % n), EdgeKind::Loop));
        }
        let mut poses: Vec<Isometry3<f64>> = truth.iter().map(|t| truth[0].inverse() * t).collect();
        let r = optimize(&mut poses, &edges, &GraphOptions::default()).unwrap();
        assert_eq!(r.switched_off, vec![6], "{r:?}");
        for (k, p) in poses.iter().enumerate() {
            let (rot, trans) = se3::distance(p, &(truth[0].inverse() * truth[k]));
            assert!(rot < 1e-9 && trans < 1e-9, "scan {k}: {rot} {trans}");
        }
    }
}
