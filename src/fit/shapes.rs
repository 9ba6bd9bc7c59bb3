//! What the fitting loop needs from a curve or a surface: foot points with their error forms,
//! samples at fixed parameters, the smoothing Gram matrix.

use nalgebra::{SMatrix, SVector};
use rayon::prelude::*;

use super::bspline::{thin_plate_gram, BSplineCurve, BSplineSurface, BasisValues};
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
    /// Basis at `param`.
    pub basis: Basis,
}

/// A sample of the fit at a fixed parameter (obstacle constraints).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Sample<const D: usize> {
    pub x: SVector<f64, D>,
    pub basis: Basis,
}

/// A curve or surface the fitting loop can move.
pub(crate) trait Shape<const D: usize>: Clone + Send + Sync {
    fn control(&self) -> &[SVector<f64, D>];
    fn control_mut(&mut self) -> &mut [SVector<f64, D>];
    /// Foot points and error forms of all data points (global search each time).
    fn foot_points(
        &self,
        points: &[SVector<f64, D>],
        method: Method,
        per_span: usize,
    ) -> Vec<Foot<D>>;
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

/// Foot point parameter by Newton on `½|x(u) − p|²` from `u0`, clamped (open) or wrapped
/// (closed); the step is limited to `max_step`.
fn curve_newton<const D: usize>(
    c: &BSplineCurve<D>,
    p: &SVector<f64, D>,
    u0: f64,
    max_step: f64,
) -> (f64, BasisValues) {
    let (lo, hi) = c.knots.domain();
    let closed = c.is_closed();
    let mut u = u0;
    let mut b = c.knots.eval(u, 2);
    for _ in 0..12 {
        let cp = c.combine(&b);
        let r = cp.x - p;
        let g = r.dot(&cp.d1);
        let s2 = cp.d1.norm_squared();
        let mut h = s2 + r.dot(&cp.d2);
        if !(h > 1e-3 * s2) {
            h = s2; // Gauss–Newton where the full Hessian is not positive
        }
        if !(h > 0.0) {
            break;
        }
        let du = (-g / h).clamp(-max_step, max_step);
        let un = if closed {
            c.knots.normalize(u + du)
        } else {
            (u + du).clamp(lo, hi)
        };
        let moved = (un - u).abs();
        u = un;
        b = c.knots.eval(u, 2);
        // Newton converges quadratically from the nearest sample: a step of 1e-10 of a span
        // moves the foot point by about 1e-10 of the span's length, far below any tolerance
        // here. (A bound of 1e-14 of the domain, below f64 resolution for many curves, made
        // most points run all 12 iterations: 4x the foot-point time.)
        if moved <= 1e-10 * max_step {
            break;
        }
    }
    (u, b)
}

/// The samples the foot-point search starts from, and what every foot point of one pass shares.
pub(crate) struct SearchSamples<const D: usize> {
    /// Sample parameters: `per_span` uniform ones per knot span (and the end of open curves).
    pub params: Vec<f64>,
    /// The curve at those parameters.
    pub x: Vec<SVector<f64, D>>,
    /// Newton's step limit: the longest span.
    pub max_step: f64,
    /// Planar curves: `+1` when the left normal is the one reported (`-1`: the right normal,
    /// outward on a counter-clockwise closed curve); `1` otherwise.
    pub normal_sign: f64,
}

impl<const D: usize> BSplineCurve<D> {
    /// The foot-point search's samples (shared by the CPU pass and the GPU stage).
    pub(crate) fn search_samples(&self, per_span: usize) -> SearchSamples<D> {
        let spans = self.knots.spans();
        let mut params = Vec::with_capacity(spans.len() * per_span + 1);
        for &(_, a, b) in &spans {
            for s in 0..per_span {
                params.push(a + (b - a) * s as f64 / per_span as f64);
            }
        }
        if !self.is_closed() {
            params.push(self.knots.domain().1);
        }
        let x: Vec<SVector<f64, D>> = params.iter().map(|&u| self.eval(u).x).collect();
        let max_step = spans
            .iter()
            .map(|s| s.2 - s.1)
            .fold(0.0, f64::max)
            .max(1e-300);
        // Orientation of a closed planar curve: counter-clockwise when the signed area of the
        // sample polygon is positive; the outward normal is then the right normal.
        let ccw = D == 2 && self.is_closed() && {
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
            max_step,
            normal_sign: if ccw { -1.0 } else { 1.0 },
        }
    }

    /// The foot point of `p` by Newton from `u0`, and its error form.
    pub(crate) fn foot_from(
        &self,
        p: &SVector<f64, D>,
        u0: f64,
        method: Method,
        search: &SearchSamples<D>,
    ) -> Foot<D> {
        let (u, b) = curve_newton(self, p, u0, search.max_step);
        let cp = self.combine(&b);
        let s2 = cp.d1.norm_squared();
        let t = cp.d1 / s2.sqrt();
        // κd = (p − f)·x''/|x'|² (see the module docs).
        let kappa_d = (p - cp.x).dot(&cp.d2) / s2;
        let mut normal = SVector::<f64, D>::zeros();
        if D == 2 {
            // Left normal (−t_y, t_x), or the right one (outward on a ccw closed curve).
            normal[0] = -t[1] * search.normal_sign;
            normal[1] = t[0] * search.normal_sign;
        }
        Foot {
            param: [u, 0.0],
            x: cp.x,
            a: curve_form(method, &t, kappa_d),
            normal,
            basis: Basis::from_curve(&self.knots, &b),
        }
    }
}

impl<const D: usize> Shape<D> for BSplineCurve<D> {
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
        let search = self.search_samples(per_span);
        let pos: Vec<glam::Vec3> = search.x.iter().map(to_vec3).collect();
        let tree = KdTree::new(&pos);
        points
            .par_iter()
            .map(|p| {
                let u0 = tree
                    .nearest(to_vec3(p))
                    .map_or(search.params[0], |nb| search.params[nb.index]);
                self.foot_from(p, u0, method, &search)
            })
            .collect()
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
                    basis: Basis::from_surface(self, &bu, &bv),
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
) -> Result<(), FitError> {
    let mut support = vec![0.0f64; n_control];
    for f in feet {
        for k in 0..f.basis.n {
            support[f.basis.index[k] as usize] += f.basis.weight[k];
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
