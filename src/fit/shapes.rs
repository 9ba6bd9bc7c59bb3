//! What the fitting loop needs from a curve or a surface: foot points with their error forms,
//! samples at fixed parameters, the smoothing Gram matrix.

use nalgebra::{SMatrix, SVector};
use rayon::prelude::*;

use super::bspline::{thin_plate_gram, BSplineCurve, BSplineSurface, BasisValues, CurvePoint};
use super::obstacle::to_vec3;
use super::{sdm_weight, FitError, Method};
use crate::preprocess::KdTree;

/// Most basis functions non-zero at one parameter (bicubic surfaces: 16).
pub(crate) const MAX_BASIS: usize = 16;

/// The non-zero basis functions at one parameter: control indices and values.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Basis {
    pub n: usize,
    pub index: [u32; MAX_BASIS],
    pub weight: [f64; MAX_BASIS],
}

impl Basis {
    fn from_curve(knots: &super::KnotVector, b: &BasisValues) -> Self {
        let mut out = Basis {
            n: knots.degree() + 1,
            index: [0; MAX_BASIS],
            weight: [0.0; MAX_BASIS],
        };
        for j in 0..out.n {
            out.index[j] = knots.index(b.first + j) as u32;
            out.weight[j] = b.values[0][j];
        }
        out
    }

    fn from_surface(s: &BSplineSurface, bu: &BasisValues, bv: &BasisValues) -> Self {
        let (pu, pv) = (s.knots_u.degree(), s.knots_v.degree());
        let nv = s.knots_v.len();
        let mut out = Basis {
            n: (pu + 1) * (pv + 1),
            index: [0; MAX_BASIS],
            weight: [0.0; MAX_BASIS],
        };
        let mut k = 0;
        for a in 0..=pu {
            let i = s.knots_u.index(bu.first + a);
            for b in 0..=pv {
                let j = s.knots_v.index(bv.first + b);
                out.index[k] = (i * nv + j) as u32;
                out.weight[k] = bu.values[0][a] * bv.values[0][b];
                k += 1;
            }
        }
        out
    }
}

/// One data point's foot point and error form.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Foot<const D: usize> {
    /// Parameter (`[u, 0]` on curves).
    pub param: [f64; 2],
    /// `x(u)`.
    pub x: SVector<f64, D>,
    /// The error form `A` of `(x_c(u) − p)ᵀ A (x_c(u) − p)`.
    pub a: SMatrix<f64, D, D>,
    /// Unit normal for enclosing constraints (outward on closed curves; zero on space curves).
    pub normal: SVector<f64, D>,
}

impl<const D: usize> Default for Foot<D> {
    fn default() -> Self {
        Self {
            param: [0.0; 2],
            x: SVector::zeros(),
            a: SMatrix::zeros(),
            normal: SVector::zeros(),
        }
    }
}

/// A sample of the fit at a fixed parameter (obstacle constraints).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Sample<const D: usize> {
    pub x: SVector<f64, D>,
    pub basis: Basis,
}

/// The basis functions of a shape at any parameter. A foot point keeps only its parameter:
/// its basis (the 16-entry arrays of a bicubic surface, 200 bytes) is formed again where a step
/// needs it, once per step in the assembly, not once per trial in every foot-point pass, and the
/// records the passes write are then 80 bytes a point on planar curves instead of 280.
pub(crate) trait BasisAt: Sync {
    fn basis(&self, param: [f64; 2]) -> Basis;
}

/// A curve or surface the fitting loop can move.
pub(crate) trait Shape<const D: usize>: Clone + Send + Sync {
    /// The shape's basis evaluator (what it shares between parameters built once).
    type At<'a>: BasisAt
    where
        Self: 'a;
    fn basis_at(&self) -> Self::At<'_>;
    fn control(&self) -> &[SVector<f64, D>];
    fn control_mut(&mut self) -> &mut [SVector<f64, D>];
    /// Foot points and error forms of all data points (global search each time).
    fn foot_points(
        &self,
        points: &[SVector<f64, D>],
        method: Method,
        per_span: usize,
    ) -> Vec<Foot<D>>;
    /// The same foot points, started from `previous[k].param` (the foot parameters of the same
    /// data on this shape before a step moved it; nothing else of `previous` is read). The
    /// result is the global search's, or a nearer one: the warm foot point bounds the distance
    /// of the nearest sample, which a short query finds; when it lies next to the warm foot
    /// parameter, the global search's Newton iteration would end at the same foot point,
    /// otherwise the point's foot point is the nearer of the global search's, from that
    /// sample, and the warm one (they differ only where the nearest sample leads Newton to a
    /// farther local minimum, near a hairpin of the curve). The default is the global search.
    /// The result replaces `out`'s contents, in its allocation where it is large enough: the
    /// fitting loop hands back the records of a state it discarded, so that a long fit does
    /// not fault in fresh pages (0.8 MB for 10,000 points on a planar curve) at every step.
    fn foot_points_warm(
        &self,
        points: &[SVector<f64, D>],
        method: Method,
        per_span: usize,
        previous: &[Foot<D>],
        out: &mut Vec<Foot<D>>,
    ) {
        let _ = previous;
        *out = self.foot_points(points, method, per_span);
    }
    /// Samples at fixed, uniform parameters.
    fn samples(&self, per_span: usize) -> Vec<Sample<D>>;
    /// Smoothing Gram matrix over the control points (`n × n`, row-major).
    fn gram(&self) -> Vec<f64>;
    /// Whether data may be enclosed (closed or open planar curves, surfaces).
    fn can_enclose(&self) -> bool;
}

/// The error form for unit tangent `t` (curves) given the method and `κd`.
fn curve_form<const D: usize>(
    method: Method,
    t: &SVector<f64, D>,
    kappa_d: f64,
) -> SMatrix<f64, D, D> {
    let id = SMatrix::<f64, D, D>::identity();
    match method {
        Method::Pdm => id,
        Method::Tdm => id - t * t.transpose(),
        Method::Sdm => id - t * t.transpose() * (1.0 - sdm_weight(kappa_d)),
    }
}

/// A curve's point and first two derivatives at any parameter, for the foot-point passes:
/// the periodic uniform cubic (the default closed curve) in closed form, without the basis
/// arrays of [`super::KnotVector::eval`] (192 bytes copied per evaluation) and without `fmod`.
pub(crate) struct CurveAt<'a, const D: usize> {
    c: &'a BSplineCurve<D>,
    /// Periodic uniform cubic knots: `(τ₀, 1/h)`.
    uniform: Option<(f64, f64)>,
    /// For those, each span's curve as a cubic in its local coordinate t ∈ [0, 1):
    /// `x = c₀ + c₁ t + c₂ t² + c₃ t³`. Newton evaluates the curve three or four times a point
    /// and waits on each evaluation (every step needs the last); Horner's rule on these
    /// coefficients is a shorter chain than forming the four basis functions and their
    /// derivatives and combining the control points, and it needs no wrapped indices.
    spans: Vec<[SVector<f64, D>; 4]>,
    lo: f64,
    hi: f64,
    closed: bool,
    /// The widest span: the Newton step's bound and the warm start's largest jump.
    max_step: f64,
}

impl<'a, const D: usize> CurveAt<'a, D> {
    fn new(c: &'a BSplineCurve<D>) -> Self {
        let (lo, hi) = c.knots.domain();
        let max_step = c
            .knots
            .spans()
            .iter()
            .map(|s| s.2 - s.1)
            .fold(0.0, f64::max)
            .max(1e-300);
        let uniform = c.knots.uniform_cubic();
        let n = c.control.len();
        let spans = if uniform.is_some() {
            // The uniform cubic basis (1−t)³/6, (3t³ − 6t² + 4)/6, (−3t³ + 3t² + 3t + 1)/6, t³/6
            // of control points k..k+3 (wrapped), collected by powers of t.
            (0..n)
                .map(|k| {
                    let [p0, p1, p2, p3] = [0, 1, 2, 3].map(|j| c.control[(k + j) % n]);
                    [
                        (p0 + p1 * 4.0 + p2) / 6.0,
                        (p2 - p0) * 0.5,
                        (p0 - p1 * 2.0 + p2) * 0.5,
                        (p3 - p0 + (p1 - p2) * 3.0) / 6.0,
                    ]
                })
                .collect()
        } else {
            Vec::new()
        };
        Self {
            c,
            uniform,
            spans,
            lo,
            hi,
            closed: c.is_closed(),
            max_step,
        }
    }

    /// `u` in the domain: wrapped (closed) or clamped (open).
    #[inline(always)]
    fn wrap(&self, u: f64) -> f64 {
        if self.closed {
            let t = self.hi - self.lo;
            let w = if u < self.lo {
                u + t
            } else if u >= self.hi {
                u - t
            } else {
                u
            };
            if w >= self.lo && w < self.hi {
                w
            } else {
                self.c.knots.normalize(u)
            }
        } else {
            u.clamp(self.lo, self.hi)
        }
    }

    /// The parameter distance between `a` and `b` (the shorter way round on closed curves).
    #[inline]
    fn param_distance(&self, a: f64, b: f64) -> f64 {
        let d = (a - b).abs();
        if self.closed {
            d.min(self.hi - self.lo - d)
        } else {
            d
        }
    }

    /// The uniform cubic's span and its four basis functions at `u` in the domain.
    #[inline(always)]
    fn uniform_basis(&self, lo: f64, s: f64, u: f64) -> (usize, [f64; 4]) {
        let n = self.c.control.len();
        let x = (u - lo) * s;
        // x ≥ 0 in the domain: truncation is the floor.
        let k = (x.max(0.0) as usize).min(n - 1);
        let t = x - k as f64;
        let (t2, t3) = (t * t, t * t * t);
        let w = 1.0 - t;
        (
            k,
            [
                w * w * w / 6.0,
                (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
                (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
                t3 / 6.0,
            ],
        )
    }

    /// `x(u)`, `x'(u)`, `x''(u)` for `u` in the domain.
    #[inline(always)]
    fn point(&self, u: f64) -> CurvePoint<D> {
        if let Some((lo, s)) = self.uniform {
            let x = (u - lo) * s;
            // x ≥ 0 in the domain: truncation is the floor.
            let k = (x.max(0.0) as usize).min(self.spans.len() - 1);
            let t = x - k as f64;
            let [c0, c1, c2, c3] = &self.spans[k];
            CurvePoint {
                x: c0 + (c1 + (c2 + c3 * t) * t) * t,
                d1: (c1 + (c2 * 2.0 + c3 * (3.0 * t)) * t) * s,
                d2: (c2 * 2.0 + c3 * (6.0 * t)) * (s * s),
            }
        } else {
            self.c.combine(&self.c.knots.eval(u, 2))
        }
    }

    /// The non-zero basis functions at `u` (in the domain).
    #[inline]
    fn basis(&self, u: f64) -> Basis {
        if let Some((lo, s)) = self.uniform {
            let n = self.c.control.len();
            let (k, v) = self.uniform_basis(lo, s, u);
            let mut out = Basis {
                n: 4,
                index: [0; MAX_BASIS],
                weight: [0.0; MAX_BASIS],
            };
            for j in 0..4 {
                out.index[j] = (if k + j >= n { k + j - n } else { k + j }) as u32;
                out.weight[j] = v[j];
            }
            out
        } else {
            Basis::from_curve(&self.c.knots, &self.c.knots.eval(u, 0))
        }
    }

    /// Foot point parameter by Newton on `½|x(u) − p|²` from `u0`, clamped (open) or wrapped
    /// (closed), each step limited to the widest span; at most `iterations` steps. Returns the
    /// parameter, the curve point there, and whether the last step was below the tolerance.
    #[inline]
    fn newton(
        &self,
        p: &SVector<f64, D>,
        u0: f64,
        iterations: usize,
    ) -> (f64, CurvePoint<D>, bool) {
        let [out] = self.newton_lanes([p], [u0], iterations);
        out
    }

    /// [`Self::newton`] for `L` points side by side, each with its own result. A point's
    /// iterations wait on one another (each step needs the curve where the last one ended);
    /// the points' chains are independent, so the processor overlaps them.
    #[inline(always)]
    fn newton_lanes<const L: usize>(
        &self,
        p: [&SVector<f64, D>; L],
        u0: [f64; L],
        iterations: usize,
    ) -> [(f64, CurvePoint<D>, bool); L] {
        // Per lane: still iterating, converged, or stopped without converging.
        #[derive(Clone, Copy, PartialEq)]
        enum State {
            Running,
            Converged,
            Failed,
        }
        let max_step = self.max_step;
        let mut u = u0.map(|u| self.wrap(u));
        let mut cp = u.map(|u| self.point(u));
        let mut state = [State::Running; L];
        for _ in 0..iterations {
            let mut running = false;
            for l in 0..L {
                if state[l] != State::Running {
                    continue;
                }
                let c = &cp[l];
                let r = c.x - p[l];
                let g = r.dot(&c.d1);
                let s2 = c.d1.norm_squared();
                let mut h = s2 + r.dot(&c.d2);
                if !(h > 1e-3 * s2) {
                    h = s2; // Gauss–Newton where the full Hessian is not positive
                }
                if !(h > 0.0) {
                    state[l] = State::Failed;
                    continue;
                }
                let du = (-g / h).clamp(-max_step, max_step);
                // Newton converges quadratically from the nearest sample: a step of 1e-10 of a
                // span moves the foot point by about 1e-10 of the span's length, far below any
                // tolerance here, so the iteration ends without taking it (and without
                // evaluating the curve there). (A bound of 1e-14 of the domain, below f64
                // resolution for many curves, made most points run all 12 iterations: 4x the
                // foot-point time.)
                if du.abs() <= 1e-10 * max_step {
                    state[l] = State::Converged;
                    continue;
                }
                u[l] = self.wrap(u[l] + du);
                cp[l] = self.point(u[l]);
                running = true;
            }
            if !running {
                break;
            }
        }
        std::array::from_fn(|l| (u[l], cp[l], state[l] == State::Converged))
    }
}

/// The samples the foot-point search starts from, and what every foot point of one pass shares
/// (the CPU pass and the GPU stage, `fit::gpu`, use the same).
pub(crate) struct SearchSamples<const D: usize> {
    /// Sample parameters: `per_span` uniform ones per knot span (and the end of open curves).
    pub params: Vec<f64>,
    /// The curve at those parameters.
    pub x: Vec<SVector<f64, D>>,
    /// Newton's step limit: the widest span (the GPU stage's uniform; the CPU pass reads it
    /// from its `CurveAt`).
    #[cfg_attr(not(feature = "gpu"), allow(dead_code))]
    pub max_step: f64,
    /// Planar curves: `+1` when the left normal is the one reported, `-1` for the right one
    /// (outward on a counter-clockwise closed curve); `1` otherwise.
    pub normal_sign: f64,
}

fn search_samples<const D: usize>(at: &CurveAt<'_, D>, per_span: usize) -> SearchSamples<D> {
    let spans = at.c.knots.spans();
    let mut params = Vec::with_capacity(spans.len() * per_span + 1);
    for &(_, a, b) in &spans {
        for s in 0..per_span {
            params.push(a + (b - a) * s as f64 / per_span as f64);
        }
    }
    if !at.closed {
        params.push(at.hi);
    }
    let x: Vec<SVector<f64, D>> = params.iter().map(|&u| at.point(at.wrap(u)).x).collect();
    // Orientation of a closed planar curve: counter-clockwise when the signed area of the
    // sample polygon is positive; the outward normal is then the right normal.
    let ccw = D == 2 && at.closed && {
        let n = x.len();
        let a: f64 = (0..n)
            .map(|i| {
                let (p, q) = (&x[i], &x[(i + 1) % n]);
                p[0] * q[1] - p[1] * q[0]
            })
            .sum();
        a >= 0.0
    };
    SearchSamples {
        params,
        x,
        max_step: at.max_step,
        normal_sign: if ccw { -1.0 } else { 1.0 },
    }
}

/// The foot point at parameter `u` (curve point `cp` there) of `p`, with its error form.
fn make_foot<const D: usize>(
    p: &SVector<f64, D>,
    u: f64,
    cp: &CurvePoint<D>,
    method: Method,
    normal_sign: f64,
) -> Foot<D> {
    let s2 = cp.d1.norm_squared();
    let t = cp.d1 / s2.sqrt();
    // κd = (p − f)·x''/|x'|² (see the module docs).
    let kappa_d = (p - cp.x).dot(&cp.d2) / s2;
    let mut normal = SVector::<f64, D>::zeros();
    if D == 2 {
        // Left normal (−t_y, t_x), or the right one (outward on a ccw closed curve).
        normal[0] = -t[1] * normal_sign;
        normal[1] = t[0] * normal_sign;
    }
    Foot {
        param: [u, 0.0],
        x: cp.x,
        a: curve_form(method, &t, kappa_d),
        normal,
    }
}

/// A uniform grid over the samples of a foot-point search, for nearest-sample queries within a
/// known radius: on a warm start the warm foot point bounds the nearest sample's distance, so
/// a query visits a few cells instead of descending a k-d tree.
pub(crate) struct SampleGrid {
    lo: [f32; 3],
    inv: f32,
    dims: [usize; 3],
    /// Cell `c`'s samples are `order[start[c]..start[c + 1]]`.
    start: Vec<u32>,
    /// Sample indices, by cell.
    order: Vec<u32>,
    /// Their positions, in the same order.
    pos: Vec<[f32; 3]>,
}

impl SampleGrid {
    /// A grid of cells of about `cell` (larger if that would make more than about eight cells
    /// per sample).
    pub(crate) fn new(samples: &[glam::Vec3], cell: f32) -> Self {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in samples {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let mut cell = if cell > 0.0 && cell.is_finite() {
            cell
        } else {
            1.0
        };
        let cap = 8 * samples.len() + 64;
        let dims = loop {
            let d = [0, 1, 2].map(|a| (((hi[a] - lo[a]) / cell).max(0.0) as usize) + 1);
            if d[0].saturating_mul(d[1]).saturating_mul(d[2]) <= cap {
                break d;
            }
            cell *= 1.5;
        };
        let inv = 1.0 / cell;
        let cell_of = |p: &glam::Vec3| {
            let c = [0, 1, 2].map(|a| (((p[a] - lo[a]) * inv) as usize).min(dims[a] - 1));
            (c[0] * dims[1] + c[1]) * dims[2] + c[2]
        };
        let n_cells = dims[0] * dims[1] * dims[2];
        let mut start = vec![0u32; n_cells + 1];
        for p in samples {
            start[cell_of(p) + 1] += 1;
        }
        for c in 0..n_cells {
            start[c + 1] += start[c];
        }
        let mut fill = start.clone();
        let mut order = vec![0u32; samples.len()];
        for (i, p) in samples.iter().enumerate() {
            let c = cell_of(p);
            order[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        let pos = order
            .iter()
            .map(|&i| samples[i as usize].to_array())
            .collect();
        Self {
            lo,
            inv,
            dims,
            start,
            order,
            pos,
        }
    }

    /// The nearest sample within distance `r` of `q` (ties to the lower index), with its
    /// squared distance.
    #[inline]
    pub(crate) fn nearest_within(&self, q: glam::Vec3, r: f32) -> Option<(usize, f32)> {
        let q = q.to_array();
        let mut range = [(0usize, 0usize); 3];
        for a in 0..3 {
            let (x0, x1) = (
                (q[a] - r - self.lo[a]) * self.inv,
                (q[a] + r - self.lo[a]) * self.inv,
            );
            if !(x1 >= 0.0 && x0 < self.dims[a] as f32) {
                return None;
            }
            range[a] = (
                (x0.max(0.0) as usize).min(self.dims[a] - 1),
                (x1 as usize).min(self.dims[a] - 1),
            );
        }
        let mut best = usize::MAX;
        let mut bound = r * r;
        let (d1, d2) = (self.dims[1], self.dims[2]);
        // Cells (i, j, z) are stored z fastest: a full z range makes the j run contiguous.
        let full_z = range[2] == (0, d2 - 1);
        let mut scan = |s: usize, e: usize| {
            for (k, p) in self.pos[s..e].iter().enumerate() {
                let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                let d = dx * dx + dy * dy + dz * dz;
                if d <= bound {
                    let idx = self.order[s + k] as usize;
                    if d < bound || idx < best {
                        best = idx;
                        bound = d;
                    }
                }
            }
        };
        for i in range[0].0..=range[0].1 {
            if full_z {
                let (a, b) = ((i * d1 + range[1].0) * d2, (i * d1 + range[1].1 + 1) * d2);
                scan(self.start[a] as usize, self.start[b] as usize);
            } else {
                for j in range[1].0..=range[1].1 {
                    let row = (i * d1 + j) * d2;
                    scan(
                        self.start[row + range[2].0] as usize,
                        self.start[row + range[2].1 + 1] as usize,
                    );
                }
            }
        }
        (best != usize::MAX).then_some((best, bound))
    }
}

/// Newton steps a warm start may take before the point takes the global path.
const WARM_ITERATIONS: usize = 8;

/// Points the foot-point passes (warm and global) run through Newton side by side
/// ([`CurveAt::newton_lanes`]).
const LANES: usize = 4;

impl<const D: usize> BSplineCurve<D> {
    /// The foot-point pass: global (nearest sample, then Newton) for every point, or warm
    /// started from `previous` (see [`Shape::foot_points_warm`]).
    fn curve_feet(
        &self,
        points: &[SVector<f64, D>],
        method: Method,
        per_span: usize,
        previous: Option<&[Foot<D>]>,
        out: &mut Vec<Foot<D>>,
    ) {
        let at = CurveAt::new(self);
        let search = search_samples(&at, per_span);
        let params = &search.params;
        let pos: Vec<glam::Vec3> = search.x.iter().map(to_vec3).collect();
        let foot = |p: &SVector<f64, D>, u: f64, cp: &CurvePoint<D>| {
            make_foot(p, u, cp, method, search.normal_sign)
        };
        let tree = std::sync::OnceLock::new();
        // The global path: Newton from the nearest sample.
        let from_sample = |p: &SVector<f64, D>, u0: f64| {
            let (u, cp, _) = at.newton(p, u0, 12);
            foot(p, u, &cp)
        };
        let nearest_sample = |p: &SVector<f64, D>| {
            let tree: &KdTree = tree.get_or_init(|| KdTree::new(&pos));
            tree.nearest(to_vec3(p))
                .map_or(params[0], |nb| params[nb.index])
        };
        let global = |p: &SVector<f64, D>| from_sample(p, nearest_sample(p));
        // Into `out`'s records (the loop's spare set, already of this length: nothing to
        // write first), `LANES` points at a time through the lane Newton. A fresh set is
        // filled in parallel, so that its page faults are taken on every thread.
        if out.len() != points.len() {
            out.clear();
            out.par_extend((0..points.len()).into_par_iter().map(|_| Foot::default()));
        }
        let Some(prev) = previous.filter(|prev| prev.len() == points.len()) else {
            out.par_chunks_mut(LANES)
                .zip(points.par_chunks(LANES))
                .with_min_len(64)
                .for_each(|(o, ps)| {
                    let u0: [f64; LANES] =
                        std::array::from_fn(|l| ps.get(l).map_or(0.0, nearest_sample));
                    if let Ok(p4) = <&[SVector<f64, D>; LANES]>::try_from(ps) {
                        let res = at.newton_lanes(std::array::from_fn(|l| &p4[l]), u0, 12);
                        for ((slot, p), (u, cp, _)) in o.iter_mut().zip(p4).zip(res) {
                            *slot = foot(p, u, &cp);
                        }
                    } else {
                        for ((slot, p), u0) in o.iter_mut().zip(ps).zip(u0) {
                            *slot = from_sample(p, u0);
                        }
                    }
                });
            return;
        };
        // Warm start. Every curve point lies within half an arc between samples of a
        // sample, so the nearest sample is within `r + chord` of `p` when the curve passes
        // at `r` (arcs up to twice their chord): a small query finds the sample the global
        // path starts from. When it lies within one sample spacing of the warm foot
        // parameter, the global path's Newton would converge to the same foot point: keep
        // it; otherwise run the global path from that sample, and keep the nearer of the two.
        let chord = (0..pos.len().saturating_sub(1))
            .map(|i| (pos[i + 1] - pos[i]).length())
            .chain(at.closed.then(|| (pos[0] - pos[pos.len() - 1]).length()))
            .fold(0.0f32, f32::max);
        let n = points.len().max(1) as f64;
        let rms_prev = (prev
            .iter()
            .zip(points)
            .map(|(f, p)| (f.x - p).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt() as f32;
        let grid = SampleGrid::new(&pos, 2.0 * (rms_prev + chord));
        let spacing = at.max_step / per_span as f64;
        // Where the sample search leads elsewhere, the global path's foot point is not always
        // the nearer one: near a hairpin of the curve (speed 0.16 against 21 elsewhere,
        // curvature 10⁴, as SDM's and TDM's long unsmoothed runs on the noisy ellipse reach)
        // the nearest sample can lie on the other branch, and Newton from it ends in a local
        // minimum farther than the warm foot point (0.0050 against 0.0009). That overstated
        // the moved curve's distance at every trial step, so the step control rejected all
        // but ever smaller steps and the fit stopped with `NoDecrease` above the minimum.
        // Both are stationary points of the distance: keep the nearer.
        let nearer =
            |p: &SVector<f64, D>, g: Foot<D>, warm: Option<(f64, &CurvePoint<D>)>| match warm {
                Some((u, cp)) if (cp.x - p).norm_squared() < (g.x - p).norm_squared() => {
                    foot(p, u, cp)
                }
                _ => g,
            };
        let settle = |p: &SVector<f64, D>, (u, cp, converged): (f64, CurvePoint<D>, bool)| {
            let warm = converged.then_some((u, &cp));
            let r = (cp.x - p).norm() as f32;
            let q = to_vec3(p);
            match grid.nearest_within(q, r * (1.0 + 1e-5) + chord * 1.001) {
                Some((i, _)) if converged && at.param_distance(params[i], u) <= spacing => {
                    foot(p, u, &cp)
                }
                Some((i, _)) => nearer(p, from_sample(p, params[i]), warm),
                None => nearer(p, global(p), warm),
            }
        };
        out.par_chunks_mut(LANES)
            .zip(points.par_chunks(LANES))
            .zip(prev.par_chunks(LANES))
            .with_min_len(64)
            .for_each(|((o, ps), fs)| {
                if let (Ok(p4), Ok(f4)) = (
                    <&[SVector<f64, D>; LANES]>::try_from(ps),
                    <&[Foot<D>; LANES]>::try_from(fs),
                ) {
                    let res = at.newton_lanes(
                        std::array::from_fn(|l| &p4[l]),
                        f4.map(|f| f.param[0]),
                        WARM_ITERATIONS,
                    );
                    for ((slot, p), r) in o.iter_mut().zip(p4).zip(res) {
                        *slot = settle(p, r);
                    }
                } else {
                    for ((slot, p), f) in o.iter_mut().zip(ps).zip(fs) {
                        *slot = settle(p, at.newton(p, f.param[0], WARM_ITERATIONS));
                    }
                }
            });
    }
}

#[cfg(feature = "gpu")]
impl<const D: usize> BSplineCurve<D> {
    /// The foot-point search's samples (what the GPU stage uploads).
    pub(crate) fn search_samples(&self, per_span: usize) -> SearchSamples<D> {
        search_samples(&CurveAt::new(self), per_span)
    }

    /// Foot points by Newton from given parameters (the GPU stage's f32 results, polished in
    /// f64), with the error forms of `method`.
    pub(crate) fn feet_from(
        &self,
        points: &[SVector<f64, D>],
        starts: &[f64],
        method: Method,
        search: &SearchSamples<D>,
    ) -> Vec<Foot<D>> {
        let at = CurveAt::new(self);
        points
            .par_iter()
            .zip(starts.par_iter())
            .map(|(p, &u0)| {
                let (u, cp, _) = at.newton(p, u0, 12);
                make_foot(p, u, &cp, method, search.normal_sign)
            })
            .collect()
    }
}

impl<const D: usize> BasisAt for CurveAt<'_, D> {
    #[inline]
    fn basis(&self, param: [f64; 2]) -> Basis {
        CurveAt::basis(self, param[0])
    }
}

impl BasisAt for &BSplineSurface {
    fn basis(&self, [u, v]: [f64; 2]) -> Basis {
        Basis::from_surface(self, &self.knots_u.eval(u, 0), &self.knots_v.eval(v, 0))
    }
}

impl<const D: usize> Shape<D> for BSplineCurve<D> {
    type At<'a> = CurveAt<'a, D>;
    fn basis_at(&self) -> CurveAt<'_, D> {
        CurveAt::new(self)
    }
    fn control(&self) -> &[SVector<f64, D>] {
        &self.control
    }
    fn control_mut(&mut self) -> &mut [SVector<f64, D>] {
        &mut self.control
    }

    fn foot_points(
        &self,
        points: &[SVector<f64, D>],
        method: Method,
        per_span: usize,
    ) -> Vec<Foot<D>> {
        let mut out = Vec::new();
        self.curve_feet(points, method, per_span, None, &mut out);
        out
    }

    fn foot_points_warm(
        &self,
        points: &[SVector<f64, D>],
        method: Method,
        per_span: usize,
        previous: &[Foot<D>],
        out: &mut Vec<Foot<D>>,
    ) {
        self.curve_feet(points, method, per_span, Some(previous), out)
    }

    fn samples(&self, per_span: usize) -> Vec<Sample<D>> {
        let mut out = Vec::new();
        for (k, a, b) in self.knots.spans() {
            for s in 0..per_span {
                let u = a + (b - a) * s as f64 / per_span as f64;
                let bv = self.knots.eval_span(k, u, 0);
                let x = (0..=self.knots.degree()).fold(SVector::<f64, D>::zeros(), |acc, j| {
                    acc + self.control[self.knots.index(bv.first + j)] * bv.values[0][j]
                });
                out.push(Sample {
                    x,
                    basis: Basis::from_curve(&self.knots, &bv),
                });
            }
        }
        if !self.is_closed() {
            let u = self.knots.domain().1;
            let bv = self.knots.eval(u, 0);
            out.push(Sample {
                x: self.eval(u).x,
                basis: Basis::from_curve(&self.knots, &bv),
            });
        }
        out
    }

    fn gram(&self) -> Vec<f64> {
        self.knots.gram(2)
    }

    fn can_enclose(&self) -> bool {
        D == 2
    }
}

/// Foot point parameters on a surface by Newton on `½|x(u, v) − p|²` (Gauss–Newton where the
/// Hessian is not positive definite), clamped to the domain.
fn surface_newton(
    s: &BSplineSurface,
    p: &SVector<f64, 3>,
    start: [f64; 2],
    max_step: [f64; 2],
) -> ([f64; 2], BasisValues, BasisValues) {
    let (ul, uh) = s.knots_u.domain();
    let (vl, vh) = s.knots_v.domain();
    let [mut u, mut v] = start;
    let mut bu = s.knots_u.eval(u, 2);
    let mut bv = s.knots_v.eval(v, 2);
    for _ in 0..15 {
        let sp = s.combine(&bu, &bv);
        let r = sp.x - p;
        let (gu, gv) = (r.dot(&sp.du), r.dot(&sp.dv));
        let (e, f, g) = (sp.du.dot(&sp.du), sp.du.dot(&sp.dv), sp.dv.dot(&sp.dv));
        let (mut a, mut b, mut c) = (e + r.dot(&sp.duu), f + r.dot(&sp.duv), g + r.dot(&sp.dvv));
        if !(a > 0.0 && a * c - b * b > 1e-6 * (e * g - f * f)) {
            (a, b, c) = (e, f, g);
        }
        let det = a * c - b * b;
        if !(det > 0.0) {
            break;
        }
        let du = (-(c * gu - b * gv) / det).clamp(-max_step[0], max_step[0]);
        let dv = (-(a * gv - b * gu) / det).clamp(-max_step[1], max_step[1]);
        let (un, vn) = ((u + du).clamp(ul, uh), (v + dv).clamp(vl, vh));
        let moved = ((un - u) / max_step[0]).abs() + ((vn - v) / max_step[1]).abs();
        (u, v) = (un, vn);
        bu = s.knots_u.eval(u, 2);
        bv = s.knots_v.eval(v, 2);
        if moved <= 1e-10 {
            break;
        }
    }
    ([u, v], bu, bv)
}

/// Parameters of `per_span` samples per non-empty span, plus the domain's end.
fn span_params(k: &super::KnotVector, per_span: usize) -> Vec<f64> {
    let mut out = Vec::new();
    for (_, a, b) in k.spans() {
        for s in 0..per_span {
            out.push(a + (b - a) * s as f64 / per_span as f64);
        }
    }
    out.push(k.domain().1);
    out
}

impl Shape<3> for BSplineSurface {
    type At<'a> = &'a BSplineSurface;
    fn basis_at(&self) -> &BSplineSurface {
        self
    }
    fn control(&self) -> &[SVector<f64, 3>] {
        &self.control
    }
    fn control_mut(&mut self) -> &mut [SVector<f64, 3>] {
        &mut self.control
    }

    fn foot_points(
        &self,
        points: &[SVector<f64, 3>],
        method: Method,
        per_span: usize,
    ) -> Vec<Foot<3>> {
        let (us, vs) = (
            span_params(&self.knots_u, per_span),
            span_params(&self.knots_v, per_span),
        );
        let mut params = Vec::with_capacity(us.len() * vs.len());
        let mut pos = Vec::with_capacity(us.len() * vs.len());
        for &u in &us {
            for &v in &vs {
                params.push([u, v]);
                pos.push(to_vec3(&self.eval(u, v).x));
            }
        }
        let tree = KdTree::new(&pos);
        let step = |k: &super::KnotVector| k.spans().iter().map(|s| s.2 - s.1).fold(0.0, f64::max);
        let max_step = [step(&self.knots_u), step(&self.knots_v)];
        points
            .par_iter()
            .map(|p| {
                let start = tree
                    .nearest(to_vec3(p))
                    .map_or(params[0], |nb| params[nb.index]);
                let (param, bu, bv) = surface_newton(self, p, start, max_step);
                let sp = self.combine(&bu, &bv);
                let fr = sp.principal_frame();
                let d = (p - sp.x).dot(&fr.n);
                let nn = fr.n * fr.n.transpose();
                let a = match method {
                    Method::Pdm => SMatrix::<f64, 3, 3>::identity(),
                    Method::Tdm => nn,
                    Method::Sdm => {
                        nn + fr.e1 * fr.e1.transpose() * sdm_weight(fr.k1 * d)
                            + fr.e2 * fr.e2.transpose() * sdm_weight(fr.k2 * d)
                    }
                };
                Foot {
                    param,
                    x: sp.x,
                    a,
                    normal: fr.n,
                }
            })
            .collect()
    }

    fn samples(&self, per_span: usize) -> Vec<Sample<3>> {
        let (us, vs) = (
            span_params(&self.knots_u, per_span),
            span_params(&self.knots_v, per_span),
        );
        let mut out = Vec::with_capacity(us.len() * vs.len());
        for &u in &us {
            let bu = self.knots_u.eval(u, 0);
            for &v in &vs {
                let bv = self.knots_v.eval(v, 0);
                out.push(Sample {
                    x: self.combine(&bu, &bv).x,
                    basis: Basis::from_surface(self, &bu, &bv),
                });
            }
        }
        out
    }

    fn gram(&self) -> Vec<f64> {
        thin_plate_gram(&self.knots_u, &self.knots_v)
    }

    fn can_enclose(&self) -> bool {
        true
    }
}

/// Checks that every control point has data (or smoothing) in its support.
pub(crate) fn check_support<const D: usize>(
    n_control: usize,
    feet: &[Foot<D>],
    at: &impl BasisAt,
) -> Result<(), FitError> {
    let mut support = vec![0.0f64; n_control];
    for f in feet {
        let b = at.basis(f.param);
        for k in 0..b.n {
            support[b.index[k] as usize] += b.weight[k];
        }
    }
    let unsupported: Vec<usize> = (0..n_control).filter(|&i| !(support[i] > 1e-9)).collect();
    if let Some(&first) = unsupported.first() {
        return Err(FitError::Unsupported {
            control: first,
            others: unsupported.len() - 1,
            points: feet.len(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::{fit_curve, init, FitOptions};
    use nalgebra::Vector2;

    fn ellipse_points(count: usize, noise: f64) -> Vec<Vector2<f64>> {
        (0..count)
            .map(|i| {
                let t = i as f64 * 2.399963; // golden angle: no structure in the order
                let n = Vector2::new(t.cos(), 2.0 * t.sin()).normalize();
                let s = ((i * 7919) % 101) as f64 / 50.0 - 1.0;
                Vector2::new(2.0 * t.cos(), t.sin()) + n * (noise * s)
            })
            .collect()
    }

    fn assert_same(warm: &[Foot<2>], global: &[Foot<2>], period: f64) {
        assert_eq!(warm.len(), global.len());
        for (k, (w, g)) in warm.iter().zip(global).enumerate() {
            let du = (w.param[0] - g.param[0]).abs();
            let du = du.min(period - du);
            assert!(du <= 1e-9, "point {k}: u {} vs {}", w.param[0], g.param[0]);
            assert!(
                (w.x - g.x).norm() <= 1e-9,
                "point {k}: foot {} vs {}",
                w.x,
                g.x
            );
            assert!((w.a - g.a).amax() <= 1e-9, "point {k}: forms differ");
        }
    }

    /// The periodic uniform cubic's closed forms (each span as a cubic in t for the curve and
    /// its derivatives, the four basis functions) against the general Cox–de Boor evaluation,
    /// at parameters across every span, its ends and the wrap; and the lane Newton against the
    /// one-point iteration, lane by lane, bit for bit.
    #[test]
    fn closed_forms_and_lane_newton_match_the_general_evaluation() {
        let mut c = init::circle(Vector2::zeros(), 1.5, 11, 3).unwrap();
        for (i, p) in c.control.iter_mut().enumerate() {
            *p += Vector2::new((i as f64 * 1.7).sin(), (i as f64 * 0.9).cos()) * 0.3;
        }
        let at = CurveAt::new(&c);
        assert!(at.uniform.is_some(), "the default closed cubic is uniform");
        let (lo, hi) = c.knots.domain();
        let scale = c.control.iter().map(|p| p.norm()).fold(0.0, f64::max);
        for k in 0..=400 {
            let u = lo + (hi - lo) * k as f64 / 400.0;
            let u = at.wrap(u.min(hi - 1e-12));
            let fast = at.point(u);
            let slow = c.combine(&c.knots.eval(u, 2));
            let s = at.uniform.unwrap().1;
            for (a, b, tol) in [
                (fast.x, slow.x, 1e-13 * scale),
                (fast.d1, slow.d1, 1e-13 * scale * s),
                (fast.d2, slow.d2, 1e-12 * scale * s * s),
            ] {
                assert!((a - b).norm() <= tol, "u = {u}: {a} vs {b}");
            }
            let fb = at.basis(u);
            let sb = Basis::from_curve(&c.knots, &c.knots.eval(u, 0));
            assert_eq!(fb.n, sb.n);
            for j in 0..fb.n {
                assert_eq!(fb.index[j], sb.index[j], "u = {u}");
                assert!((fb.weight[j] - sb.weight[j]).abs() <= 1e-14, "u = {u}");
            }
        }
        let pts = ellipse_points(37, 0.05);
        for (n, chunk) in pts.chunks(4).enumerate() {
            let Ok(p4) = <&[Vector2<f64>; 4]>::try_from(chunk) else {
                continue;
            };
            let u0: [f64; 4] =
                std::array::from_fn(|l| lo + (hi - lo) * ((n * 4 + l) % 9) as f64 / 9.0);
            let lanes = at.newton_lanes(std::array::from_fn(|l| &p4[l]), u0, 12);
            for l in 0..4 {
                let (u, cp, ok) = at.newton(&p4[l], u0[l], 12);
                assert_eq!(lanes[l].0.to_bits(), u.to_bits());
                assert_eq!(lanes[l].1.x, cp.x);
                assert_eq!(lanes[l].2, ok);
            }
        }
    }

    /// Warm-started foot points (from the previous state's) equal the global search's, on a
    /// converged curve after a small step, after a large one (most points fall back), and on
    /// an open curve.
    #[test]
    fn warm_started_foot_points_equal_the_global_search() {
        let pts = ellipse_points(3000, 0.05);
        let start = init::circle(Vector2::zeros(), 3.0, 32, 3).unwrap();
        let fit = fit_curve(&pts, &start, &[], &FitOptions::default().max_iterations(8)).unwrap();
        let curve = fit.curve;
        let before = curve.foot_points(&pts, Method::Sdm, 16);
        for scale in [0.0, 1e-3, 0.05, 0.5] {
            let mut moved = curve.clone();
            for (i, c) in moved.control.iter_mut().enumerate() {
                let a = i as f64 * 0.7;
                *c += Vector2::new(a.cos(), a.sin()) * scale;
            }
            let global = moved.foot_points(&pts, Method::Sdm, 16);
            // Into a buffer that holds other records (more of them than needed): replaced.
            let mut warm = before.iter().chain(&before).cloned().collect();
            moved.foot_points_warm(&pts, Method::Sdm, 16, &before, &mut warm);
            assert_same(&warm, &global, 1.0);
        }
        // An open clamped curve through half the ellipse.
        let half: Vec<_> = pts.iter().filter(|p| p.y > 0.2).copied().collect();
        let knots = crate::fit::KnotVector::clamped_uniform(12, 3).unwrap();
        let control = (0..12)
            .map(|i| {
                let t = 0.15 + 2.85 * i as f64 / 11.0;
                Vector2::new(2.0 * t.cos(), t.sin())
            })
            .collect();
        let open = BSplineCurve::new(knots, control).unwrap();
        let before = open.foot_points(&half, Method::Sdm, 16);
        let mut moved = open.clone();
        moved.control.iter_mut().for_each(|c| c.y += 0.01);
        let global = moved.foot_points(&half, Method::Sdm, 16);
        let mut warm = Vec::new();
        moved.foot_points_warm(&half, Method::Sdm, 16, &before, &mut warm);
        assert_same(&warm, &global, f64::INFINITY);
    }
}
