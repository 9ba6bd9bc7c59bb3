//! The fitting loop shared by curves and surfaces (see the module docs of [`crate::fit`]).

use nalgebra::{DMatrix, DVector, SMatrix, SVector};
use rayon::prelude::*;
use serde::Serialize;

use super::obstacle::{Obstacle, ObstacleFoot};
use super::shapes::{check_support, Basis, BasisAt, Foot, Sample, Shape, MAX_BASIS};
use super::{
    BSplineCurve, BSplineSurface, Enclose, FitError, FitOptions, IterationReport, StopReason,
};
use crate::error::Error;
use crate::qp::{self, Qp, QpOptions};
use crate::BackendReport;

/// A fitted curve and how the fit went.
#[derive(Clone, Debug)]
pub struct CurveFit<const D: usize> {
    /// The fitted curve.
    pub curve: BSplineCurve<D>,
    /// One entry per state: the initial curve (iteration 0), then each accepted step.
    pub history: Vec<IterationReport>,
    /// Why it stopped.
    pub stop: StopReason,
    /// What computed the foot points ([`FitOptions::backend`]).
    pub backend: BackendReport,
}

/// A fitted surface and how the fit went.
#[derive(Clone, Debug)]
pub struct SurfaceFit {
    /// The fitted surface.
    pub surface: BSplineSurface,
    /// One entry per state: the initial surface (iteration 0), then each accepted step.
    pub history: Vec<IterationReport>,
    /// Why it stopped.
    pub stop: StopReason,
    /// What computed the foot points (the CPU: the GPU stage takes curves only).
    pub backend: BackendReport,
}

/// Fits `initial` to `points` (2D or 3D curves, open or closed).
///
/// # Errors
/// [`FitError`]s (wrapped in [`Error::Fit`]) for too few or non-finite points, collinear data
/// for a closed curve, a control net the data do not support (without smoothing), bad options,
/// enclosing a space curve, and infeasible constraints.
///
/// # Example
/// ```
/// use d2reg::fit::{fit_curve, init, FitOptions};
/// use nalgebra::Vector2;
/// // 200 points on an ellipse, a closed cubic with 24 control points from a circle.
/// let pts: Vec<_> = (0..200)
///     .map(|i| {
///         let a = i as f64 * std::f64::consts::TAU / 200.0;
///         Vector2::new(2.0 * a.cos(), a.sin())
///     })
///     .collect();
/// let start = init::circle(Vector2::zeros(), 3.0, 24, 3).unwrap();
/// let fit = fit_curve(&pts, &start, &[], &FitOptions::default()).unwrap();
/// let rms = fit.history.last().unwrap().rms_distance;
/// assert!(rms < 1e-3, "{rms}");
/// ```
pub fn fit_curve<const D: usize>(
    points: &[SVector<f64, D>],
    initial: &BSplineCurve<D>,
    obstacles: &[&dyn Obstacle<D>],
    options: &FitOptions,
) -> Result<CurveFit<D>, Error> {
    check_points(points, initial.control.len())?;
    if initial.is_closed() {
        check_spread(points, "closed curve")?;
    }
    // Without the `gpu` feature the stage's `Ok` is uninhabited and only `Err` remains.
    #[cfg_attr(not(feature = "gpu"), allow(clippy::infallible_destructuring_match))]
    let fallback = match gpu_stage(options.backend, points)? {
        #[cfg(feature = "gpu")]
        Ok(gpu) => {
            let (shape, history, stop) = run(
                super::gpu::GpuCurve::new(initial.clone(), gpu),
                points,
                obstacles,
                options,
            )?;
            if let Some(e) = shape.take_fatal() {
                return Err(e.into());
            }
            let backend = shape.report();
            return Ok(CurveFit {
                curve: shape.curve,
                history,
                stop,
                backend,
            });
        }
        Err(why) => why,
    };
    let (curve, history, stop) = run(initial.clone(), points, obstacles, options)?;
    Ok(CurveFit {
        curve,
        history,
        stop,
        backend: cpu_report(fallback),
    })
}

/// The GPU foot-point stage for `choice`, or why the CPU pass runs instead (`None`: it was
/// asked for).
#[cfg(feature = "gpu")]
type GpuStage<const D: usize> = Result<super::gpu::GpuFootPoints<D>, Option<String>>;
/// Without the `gpu` feature there is no stage: `Ok` cannot occur.
#[cfg(not(feature = "gpu"))]
type GpuStage<const D: usize> = Result<std::convert::Infallible, Option<String>>;

fn gpu_stage<const D: usize>(
    choice: crate::BackendChoice,
    points: &[SVector<f64, D>],
) -> Result<GpuStage<D>, Error> {
    use crate::BackendChoice;
    #[cfg(feature = "gpu")]
    {
        use crate::gpu::GpuContext;
        let ctx = match choice {
            BackendChoice::Cpu => return Ok(Err(None)),
            BackendChoice::Gpu => GpuContext::shared()?,
            BackendChoice::Auto => match GpuContext::shared_hardware() {
                Ok(_) if !(2..=3).contains(&D) => {
                    return Ok(Err(Some(
                        "the GPU foot-point stage takes 2D and 3D curves only".into(),
                    )))
                }
                Ok(ctx) => ctx,
                Err(e) => return Ok(Err(Some(e.to_string()))),
            },
        };
        Ok(Ok(super::gpu::GpuFootPoints::new(ctx, points)?))
    }
    #[cfg(not(feature = "gpu"))]
    {
        let _ = points;
        match choice {
            BackendChoice::Gpu => Err(crate::gpu::GpuError::NotBuilt.into()),
            _ => Ok(Err(None)),
        }
    }
}

/// The report of a fit whose foot points ran on the CPU, with why the GPU did not run where
/// the options allowed it.
fn cpu_report(fallback: Option<String>) -> BackendReport {
    BackendReport {
        kind: "cpu".into(),
        threads: Some(rayon::current_num_threads()),
        fallback,
        ..BackendReport::default()
    }
}

/// Fits the surface `initial` to `points` (see [`fit_curve`]).
///
/// # Errors
/// As [`fit_curve`]; collinear data are refused.
pub fn fit_surface(
    points: &[SVector<f64, 3>],
    initial: &BSplineSurface,
    obstacles: &[&dyn Obstacle<3>],
    options: &FitOptions,
) -> Result<SurfaceFit, Error> {
    for k in [&initial.knots_u, &initial.knots_v] {
        if k.degree() > 3 {
            return Err(FitError::BadDegree { degree: k.degree() }.into());
        }
    }
    check_points(points, initial.control.len())?;
    check_spread(points, "surface")?;
    if options.backend == crate::BackendChoice::Gpu {
        return Err(FitError::BadOption {
            name: "backend",
            value: "gpu".into(),
            why: "the GPU foot-point stage takes curves only; surfaces run on the CPU",
        }
        .into());
    }
    let (surface, history, stop) = run(initial.clone(), points, obstacles, options)?;
    Ok(SurfaceFit {
        surface,
        history,
        stop,
        backend: cpu_report(
            (options.backend == crate::BackendChoice::Auto)
                .then(|| "the GPU foot-point stage takes curves only".to_string()),
        ),
    })
}

/// A data point's foot point on a curve or surface.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct FootPoint<const D: usize> {
    /// Parameter (`[u, 0]` on curves).
    pub param: [f64; 2],
    /// The foot point `x(u)`.
    #[serde(skip)]
    pub point: SVector<f64, D>,
    /// Distance of the data point from it.
    pub distance: f64,
}

/// The foot points of `points` on `curve`: the nearest of `samples_per_span` samples per knot
/// span, then Newton (as each fitting step computes them).
pub fn curve_foot_points<const D: usize>(
    curve: &BSplineCurve<D>,
    points: &[SVector<f64, D>],
    samples_per_span: usize,
) -> Vec<FootPoint<D>> {
    curve
        .foot_points(points, super::Method::Pdm, samples_per_span.max(2))
        .iter()
        .zip(points)
        .map(|(f, p)| FootPoint {
            param: f.param,
            point: f.x,
            distance: (p - f.x).norm(),
        })
        .collect()
}

/// A data point's foot point with its error form: the point contributes
/// `(x_c(u) − p)ᵀ form (x_c(u) − p)` to a fitting step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FootForm<const D: usize> {
    /// Parameter (`[u, 0]` on curves).
    pub param: [f64; 2],
    /// The foot point `x(u)`.
    pub point: SVector<f64, D>,
    /// The error form of the method (symmetric, positive semidefinite).
    pub form: nalgebra::SMatrix<f64, D, D>,
    /// Unit normal used by enclosing constraints (outward on closed planar curves; zero on
    /// space curves).
    pub normal: SVector<f64, D>,
}

impl<const D: usize> From<&Foot<D>> for FootForm<D> {
    fn from(f: &Foot<D>) -> Self {
        Self {
            param: f.param,
            point: f.x,
            form: f.a,
            normal: f.normal,
        }
    }
}

/// The foot points of `points` on `curve` with the error forms of `method` (what a fitting
/// step assembles), on the CPU.
pub fn curve_foot_forms<const D: usize>(
    curve: &BSplineCurve<D>,
    points: &[SVector<f64, D>],
    method: super::Method,
    samples_per_span: usize,
) -> Vec<FootForm<D>> {
    curve
        .foot_points(points, method, samples_per_span.max(2))
        .iter()
        .map(FootForm::from)
        .collect()
}

/// The foot points of `points` on `surface` (see [`curve_foot_points`]).
pub fn surface_foot_points(
    surface: &BSplineSurface,
    points: &[SVector<f64, 3>],
    samples_per_span: usize,
) -> Vec<FootPoint<3>> {
    surface
        .foot_points(points, super::Method::Pdm, samples_per_span.max(2))
        .iter()
        .zip(points)
        .map(|(f, p)| FootPoint {
            param: f.param,
            point: f.x,
            distance: (p - f.x).norm(),
        })
        .collect()
}

fn check_points<const D: usize>(points: &[SVector<f64, D>], needed: usize) -> Result<(), FitError> {
    if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(FitError::NonFinite {
            what: "data point",
            index: i,
        });
    }
    if points.len() < needed {
        return Err(FitError::TooFewPoints {
            points: points.len(),
            needed,
        });
    }
    Ok(())
}

/// Refuses data that lie on a line: the two largest principal spreads must differ by less
/// than a factor 10⁶.
pub(crate) fn check_spread<const D: usize>(
    points: &[SVector<f64, D>],
    shape: &'static str,
) -> Result<(), FitError> {
    let (_, axes, sd) = principal_axes(points);
    let _ = axes;
    if !(sd[1] > 1e-6 * sd[0]) {
        return Err(FitError::Collinear {
            points: points.len(),
            spread: sd[1],
            length: sd[0],
            shape,
        });
    }
    Ok(())
}

/// Centroid, principal axes (columns, by decreasing spread) and standard deviations.
pub(crate) fn principal_axes<const D: usize>(
    points: &[SVector<f64, D>],
) -> (
    SVector<f64, D>,
    nalgebra::SMatrix<f64, D, D>,
    SVector<f64, D>,
) {
    let n = points.len().max(1) as f64;
    let c = points.iter().fold(SVector::<f64, D>::zeros(), |a, p| a + p) / n;
    let mut cov = nalgebra::SMatrix::<f64, D, D>::zeros();
    for p in points {
        let v = p - c;
        cov += v * v.transpose();
    }
    cov /= n;
    let eig = nalgebra::SymmetricEigen::new(DMatrix::from_fn(D, D, |r, c| cov[(r, c)]));
    let mut order: Vec<usize> = (0..D).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = nalgebra::SMatrix::<f64, D, D>::zeros();
    let mut sd = SVector::<f64, D>::zeros();
    for (k, &i) in order.iter().enumerate() {
        axes.set_column(k, &eig.eigenvectors.column(i));
        sd[k] = eig.eigenvalues[i].max(0.0).sqrt();
    }
    (c, axes, sd)
}

/// The state of a fit: foot points, samples near obstacles, and the measures of the merit.
struct Eval<const D: usize> {
    feet: Vec<Foot<D>>,
    /// (sample index, sample, obstacle index, its foot) for samples within the margin of an
    /// obstacle.
    near: Vec<(usize, Sample<D>, usize, ObstacleFoot<D>)>,
    /// Every sample (when there are obstacles).
    samples: Vec<Sample<D>>,
    mean_d2: f64,
    max_d: f64,
    enclose_max: f64,
    enclose_sum: f64,
    obstacle_max: f64,
    obstacle_sum: f64,
    /// Number of data points (the penalty's normalisation, as the objective's).
    k: f64,
    energy: f64,
}

impl<const D: usize> Eval<D> {
    /// The objective: mean squared distance plus the smoothing energy.
    fn objective(&self, smoothing: f64) -> f64 {
        self.mean_d2 + smoothing * self.energy
    }

    /// The constraint violation: the farthest data point on the wrong side plus the deepest
    /// sample inside an obstacle (true geometry, not the linearisation).
    fn violation(&self) -> f64 {
        self.enclose_max + self.obstacle_max
    }

    /// The exact ℓ1 penalty merit `f + ν/K Σ violations` (Han 1977; Powell 1978): with `ν`
    /// above twice the largest QP multiplier times `K`, a constrained minimiser of `f` is an
    /// unconstrained minimiser of the merit, and a small enough QP step decreases it.
    fn merit(&self, smoothing: f64, nu: f64) -> f64 {
        self.objective(smoothing) + nu * (self.enclose_sum + self.obstacle_sum) / self.k
    }
}

fn quad_form(g: &[f64], ctrl: &[f64], n: usize, d: usize) -> f64 {
    let mut e = 0.0;
    for i in 0..n {
        for j in 0..n {
            let gij = g[i * n + j];
            if gij != 0.0 {
                for a in 0..d {
                    e += gij * ctrl[i * d + a] * ctrl[j * d + a];
                }
            }
        }
    }
    e
}

fn flat<const D: usize>(ctrl: &[SVector<f64, D>]) -> Vec<f64> {
    ctrl.iter().flat_map(|c| c.iter().copied()).collect()
}

fn evaluate<const D: usize, S: Shape<D>>(
    shape: &S,
    points: &[SVector<f64, D>],
    obstacles: &[&dyn Obstacle<D>],
    options: &FitOptions,
    gram: &[f64],
    warm: Option<&[Foot<D>]>,
    spare: Vec<Foot<D>>,
) -> Eval<D> {
    let feet = match warm {
        None => shape.foot_points(points, options.method, options.samples_per_span),
        Some(previous) => {
            let mut feet = spare;
            shape.foot_points_warm(
                points,
                options.method,
                options.samples_per_span,
                previous,
                &mut feet,
            );
            feet
        }
    };
    let k = points.len().max(1) as f64;
    let (mut sum_d2, mut max_d, mut emax, mut esum) = (0.0, 0.0f64, 0.0f64, 0.0);
    for (f, p) in feet.iter().zip(points) {
        let r = p - f.x;
        let d2 = r.norm_squared();
        sum_d2 += d2;
        max_d = max_d.max(d2.sqrt());
        if let Some(side) = options.enclose {
            let s = r.dot(&f.normal);
            let v = match side {
                Enclose::Outer => s,
                Enclose::Inner => -s,
            }
            .max(0.0);
            emax = emax.max(v);
            esum += v;
        }
    }
    let mut near = Vec::new();
    let (mut omax, mut osum) = (0.0f64, 0.0);
    let mut samples = Vec::new();
    if !obstacles.is_empty() {
        samples = shape.samples(options.samples_per_span);
        type Hit<const D: usize> = (usize, Sample<D>, usize, ObstacleFoot<D>);
        let hits: Vec<Vec<Hit<D>>> = samples
            .par_iter()
            .enumerate()
            .map(|(i, s)| {
                obstacles
                    .iter()
                    .enumerate()
                    .filter_map(|(o, ob)| {
                        let f = ob.closest(&s.x);
                        (f.distance < options.obstacle_margin).then_some((i, *s, o, f))
                    })
                    .collect()
            })
            .collect();
        for hit in hits.into_iter().flatten() {
            omax = omax.max(-hit.3.distance);
            osum += (-hit.3.distance).max(0.0);
            near.push(hit);
        }
    }
    let n = shape.control().len();
    let energy = if gram.is_empty() {
        0.0
    } else {
        quad_form(gram, &flat(shape.control()), n, D)
    };
    Eval {
        feet,
        near,
        samples,
        mean_d2: sum_d2 / k,
        max_d,
        enclose_max: emax,
        enclose_sum: esum,
        obstacle_max: omax,
        obstacle_sum: osum,
        k,
        energy,
    }
}

/// [`evaluate`] of `shape` with foot points warm from `cur`'s, into the records in `spare`
/// (left empty; the caller hands back the records of whichever state it discards).
fn evaluate_from<const D: usize, S: Shape<D>>(
    shape: &S,
    points: &[SVector<f64, D>],
    obstacles: &[&dyn Obstacle<D>],
    options: &FitOptions,
    gram: &[f64],
    cur: &Eval<D>,
    spare: &mut Vec<Foot<D>>,
) -> Eval<D> {
    let buf = std::mem::take(spare);
    evaluate(
        shape,
        points,
        obstacles,
        options,
        gram,
        Some(&cur.feet),
        buf,
    )
}

/// `cur` evaluated again on `shape` under `options` ([`evaluate_from`]), its old records left
/// in `spare` for the next evaluation to fill.
fn reevaluate<const D: usize, S: Shape<D>>(
    shape: &S,
    points: &[SVector<f64, D>],
    obstacles: &[&dyn Obstacle<D>],
    options: &FitOptions,
    gram: &[f64],
    cur: &mut Eval<D>,
    spare: &mut Vec<Foot<D>>,
) {
    let e = evaluate_from(shape, points, obstacles, options, gram, cur, spare);
    *spare = std::mem::replace(cur, e).feet;
}

/// `H` (row-major, `nD × nD`) and `g` of the data terms, `1/K Σ` over the foot points, summed
/// in fixed chunks in order (the result does not depend on the thread count). Each point's
/// basis is formed from its parameter by `at`.
///
/// A point with basis weights w adds `(w wᵀ) ⊗ A` to H: blocks that are symmetric (A is) and
/// come in transposed pairs. Only one block of each pair is accumulated (diagonal blocks at half
/// weight) into M, and H = M + Mᵀ at the end: about half the multiply-adds, whichever way round
/// a periodic curve's wrapped indices put a pair.
fn assemble<const D: usize>(
    feet: &[Foot<D>],
    points: &[SVector<f64, D>],
    n_ctrl: usize,
    at: &impl BasisAt,
) -> (Vec<f64>, Vec<f64>) {
    let nv = n_ctrl * D;
    let k = feet.len().max(1) as f64;
    // At most 4 chunks of at least 2048 points (set by the point count, not the thread count),
    // and at most 32 MB of partial sums (a 768 x 768 H is 4.7 MB: 16 partials were 75 MB to
    // allocate, fault in and add up; each partial of a 64-point curve is 131 KB to fault in).
    let max_parts = (32 << 20) / (nv * nv * 8).max(1);
    let parts_n = feet
        .len()
        .div_ceil(2048)
        .min(4)
        .min(max_parts.max(2))
        .max(1);
    let chunk = feet.len().div_ceil(parts_n).max(1);
    let parts: Vec<(Vec<f64>, Vec<f64>)> = feet
        .par_chunks(chunk)
        .zip(points.par_chunks(chunk))
        .map(|(fs, ps)| {
            let mut h = vec![0.0; nv * nv];
            let mut g = vec![0.0; nv];
            for (f, p) in fs.iter().zip(ps) {
                let b = at.basis(f.param);
                let ak = f.a / k;
                let ar = ak * (f.x - p);
                // Cubic curves (4 functions) with the loops unrolled; anything else as is.
                if b.n == 4 {
                    add_point::<D, 4>(&mut h, &mut g, nv, &b, &ak, &ar);
                } else {
                    add_point::<D, MAX_BASIS>(&mut h, &mut g, nv, &b, &ak, &ar);
                }
            }
            (h, g)
        })
        .collect();
    let mut m = vec![0.0; nv * nv];
    let mut g = vec![0.0; nv];
    for (ph, pg) in parts {
        m.iter_mut().zip(&ph).for_each(|(a, b)| *a += b);
        g.iter_mut().zip(&pg).for_each(|(a, b)| *a += b);
    }
    let mut h = vec![0.0; nv * nv];
    for r in 0..nv {
        for c in r..nv {
            let v = m[r * nv + c] + m[c * nv + r];
            h[r * nv + c] = v;
            h[c * nv + r] = v;
        }
    }
    (h, g)
}

/// One point's terms of [`assemble`]: `g += Σᵢ wᵢ A r` and the blocks `(i, j ≥ i)` of
/// `(w wᵀ) ⊗ A` into `h` (diagonal ones at half weight), over the first `min(b.n, NB)`
/// functions of `b`; `ak` is the point's form over K and `ar` that times its residual.
#[inline(always)]
fn add_point<const D: usize, const NB: usize>(
    h: &mut [f64],
    g: &mut [f64],
    nv: usize,
    b: &Basis,
    ak: &SMatrix<f64, D, D>,
    ar: &SVector<f64, D>,
) {
    let nb = b.n.min(NB);
    for i in 0..nb {
        let ci = b.index[i] as usize * D;
        let wi = b.weight[i];
        for a in 0..D {
            g[ci + a] += wi * ar[a];
        }
        let wa = ak * wi;
        for j in i..nb {
            let cj = b.index[j] as usize * D;
            let w = if j == i { 0.5 * wi } else { b.weight[j] };
            for a in 0..D {
                let row = (ci + a) * nv + cj;
                for (bb, slot) in h[row..row + D].iter_mut().enumerate() {
                    *slot += w * wa[(a, bb)];
                }
            }
        }
    }
}

/// Systems of at least this many unknowns are factored sparse when sparse enough.
const SPARSE_MIN: usize = 64;

/// `H x = −g` for the symmetric positive definite `H` (row-major, `n × n`), or `None` when
/// it has no Cholesky factor. Small or dense systems: nalgebra's dense Cholesky, in place.
/// Sparse ones (64 curve control points: 128 unknowns, each coupled with 7 control points,
/// 11% of the entries; a 16 x 16 surface net: 768 unknowns, each coupled with at most 7 x 7
/// control points, 6%): the sparse Cholesky of `nalgebra-sparse` in the given order. The net's `u`-major numbering makes `H`
/// banded (half bandwidth `(p_v + 1 + p_u n_v) D`), so the factor fills in only within the
/// band; a dense factorisation was 95% of a surface step.
fn solve_spd(n: usize, h: Vec<f64>, g: &[f64]) -> Option<Vec<f64>> {
    let nnz = if n >= SPARSE_MIN {
        h.iter().filter(|v| **v != 0.0).count()
    } else {
        n * n
    };
    let x = if nnz * 5 > n * n {
        // H is symmetric: its row-major storage is its column-major storage.
        let chol = DMatrix::from_vec(n, n, h).cholesky()?;
        chol.solve(&(-DVector::from_column_slice(g)))
            .as_slice()
            .to_vec()
    } else {
        let (mut offsets, mut rows, mut values) = (
            Vec::with_capacity(n + 1),
            Vec::with_capacity(nnz),
            Vec::with_capacity(nnz),
        );
        offsets.push(0);
        // Column j of the symmetric H is its row j.
        for j in 0..n {
            for (i, &v) in h[j * n..(j + 1) * n].iter().enumerate() {
                if v != 0.0 {
                    rows.push(i);
                    values.push(v);
                }
            }
            offsets.push(rows.len());
        }
        let csc =
            nalgebra_sparse::CscMatrix::try_from_csc_data(n, n, offsets, rows, values).ok()?;
        let chol = nalgebra_sparse::factorization::CscCholesky::factor(&csc).ok()?;
        let x = chol.solve(&(-DVector::from_column_slice(g)));
        x.as_slice().to_vec()
    };
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Constraint rows `a·c ≤ b` with stable ids (enclosing: the data point's index; obstacles:
/// `K + sample · #obstacles + obstacle`).
fn constraints<const D: usize>(
    eval: &Eval<D>,
    points: &[SVector<f64, D>],
    n_obstacles: usize,
    options: &FitOptions,
    nv: usize,
    at: &impl BasisAt,
) -> (Vec<f64>, Vec<f64>, Vec<usize>) {
    let (mut a, mut b, mut ids) = (Vec::new(), Vec::new(), Vec::new());
    let mut row = vec![0.0; nv];
    if let Some(side) = options.enclose {
        // Outer: (p − x_c(u))·n ≤ 0  ⇔  −Σ Nᵢ n·cᵢ ≤ (f − p)·n. Inner: the opposite.
        let sign = match side {
            Enclose::Outer => 1.0,
            Enclose::Inner => -1.0,
        };
        for (k, (f, p)) in eval.feet.iter().zip(points).enumerate() {
            row.iter_mut().for_each(|v| *v = 0.0);
            let basis = at.basis(f.param);
            for i in 0..basis.n {
                let ci = basis.index[i] as usize * D;
                for d in 0..D {
                    row[ci + d] -= sign * basis.weight[i] * f.normal[d];
                }
            }
            a.extend_from_slice(&row);
            b.push(sign * (f.x - p).dot(&f.normal));
            ids.push(k);
        }
    }
    for &(s_idx, ref s, o, ref f) in &eval.near {
        push_obstacle_row(&mut a, &mut b, s, f, nv);
        ids.push(points.len() + s_idx * n_obstacles + o);
    }
    (a, b, ids)
}

/// The obstacle constraint of one sample: `(f^O − x_c(u))·n^O ≤ 0`, i.e.
/// `−Σ Nᵢ n^O·cᵢ ≤ (x(u) − f^O)·n^O`.
fn push_obstacle_row<const D: usize>(
    a: &mut Vec<f64>,
    b: &mut Vec<f64>,
    s: &Sample<D>,
    f: &ObstacleFoot<D>,
    nv: usize,
) {
    let start = a.len();
    a.resize(start + nv, 0.0);
    let row = &mut a[start..];
    for i in 0..s.basis.n {
        let ci = s.basis.index[i] as usize * D;
        for d in 0..D {
            row[ci + d] -= s.basis.weight[i] * f.normal[d];
        }
    }
    b.push((s.x - f.foot).dot(&f.normal));
}

/// The QP of the first constrained step of a curve fit from `initial`: the data and smoothing
/// terms, the first step's proximal term (`10⁻³ ×` the mean diagonal), and the enclosing and obstacle
/// constraints. For benches, the peer scripts and cross-checks of [`crate::qp`].
///
/// # Errors
/// As [`fit_curve`].
pub fn curve_step_qp<const D: usize>(
    points: &[SVector<f64, D>],
    initial: &BSplineCurve<D>,
    obstacles: &[&dyn Obstacle<D>],
    options: &FitOptions,
) -> Result<qp::OwnedQp, Error> {
    check_points(points, initial.control.len())?;
    options.check()?;
    let n = initial.control.len();
    let nv = n * D;
    let gram = if options.smoothing > 0.0 {
        initial.knots.gram(2)
    } else {
        Vec::new()
    };
    let cur = evaluate(initial, points, obstacles, options, &gram, None, Vec::new());
    let (mut h, mut g) = assemble(&cur.feet, points, n, &initial.basis_at());
    add_smoothing(&mut h, &mut g, &gram, initial.control(), options.smoothing);
    let mean_diag = (0..nv).map(|i| h[i * nv + i]).sum::<f64>() / nv as f64;
    for i in 0..nv {
        h[i * nv + i] += MU_START * mean_diag;
    }
    let (a, b, _) = constraints(
        &cur,
        points,
        obstacles.len(),
        options,
        nv,
        &initial.basis_at(),
    );
    Ok(qp::OwnedQp { n: nv, h, g, a, b })
}

/// Adds `w Σᵢⱼ Gᵢⱼ (dᵢ + cᵢ)·(dⱼ + cⱼ)` (halved, as the data terms) to `H` and `g`.
fn add_smoothing<const D: usize>(
    h: &mut [f64],
    g: &mut [f64],
    gram: &[f64],
    control: &[SVector<f64, D>],
    w: f64,
) {
    if gram.is_empty() || w == 0.0 {
        return;
    }
    let n = control.len();
    let nv = n * D;
    for i in 0..n {
        for j in 0..n {
            let gij = w * gram[i * n + j];
            if gij == 0.0 {
                continue;
            }
            for a in 0..D {
                h[(i * D + a) * nv + j * D + a] += gij;
                g[i * D + a] += gij * control[j][a];
            }
        }
    }
}

/// The least proximal weight, relative to `H`'s mean diagonal. TDM and SDM leave the
/// control points' motion along the curve nearly free (only the normal component of the error
/// is penalised), so `H` is ill-conditioned in those directions; with a floor of 1e-7 the steps
/// slid control points by up to 170 units, and in the obstacle test one span's speed grew to
/// five times the others', so that its constraint samples lay far apart and the curve dipped
/// 0.1 into the disc between them. The ellipse test's RMS after 10 steps is the same to 1e-5
/// with 1e-3 and 1e-7.
const MU_MIN: f64 = 1e-3;
/// The proximal weight of the first step (strong: far from the data TDM and SDM slide control
/// points along the curve by hundreds of units otherwise).
const MU_START: f64 = 1e-3;

/// The fitting loop.
fn run<const D: usize, S: Shape<D>>(
    mut shape: S,
    points: &[SVector<f64, D>],
    obstacles: &[&dyn Obstacle<D>],
    options: &FitOptions,
) -> Result<(S, Vec<IterationReport>, StopReason), Error> {
    options.check()?;
    if options.enclose.is_some() && !shape.can_enclose() {
        return Err(FitError::BadOption {
            name: "enclose",
            value: format!("{:?}", options.enclose),
            why: "enclosing needs a planar curve or a surface",
        }
        .into());
    }
    let n = shape.control().len();
    let nv = n * D;
    let gram = if options.smoothing > 0.0 {
        shape.gram()
    } else {
        Vec::new()
    };
    let mut w = options.smoothing;
    // Enclosing constraints start after the unconstrained warm-up (see `FitOptions`).
    let mut eff = options.clone();
    let mut warming = options.enclose.is_some() && options.enclose_warmup;
    if warming {
        eff.enclose = None;
    }
    let mut cur = evaluate(&shape, points, obstacles, &eff, &gram, None, Vec::new());
    // The foot-point records of the last discarded state (a rejected trial, or the state an
    // accepted step replaced), handed to the next evaluation to fill: a long fit then touches
    // the pages of two sets of records, not of a fresh set per step.
    let mut spare: Vec<Foot<D>> = Vec::new();
    if options.smoothing == 0.0 {
        check_support(n, &cur.feet, &shape.basis_at())?;
    }
    let report = |it: usize, e: &Eval<D>, w: f64, extra: Extra| IterationReport {
        iteration: it,
        rms_distance: e.mean_d2.sqrt(),
        max_distance: e.max_d,
        merit: e.objective(w),
        smoothing: w,
        enclose_violation: e.enclose_max,
        obstacle_violation: e.obstacle_max,
        constraints: extra.constraints,
        active: extra.active,
        qp_iterations: extra.qp_iterations,
        proximal: extra.proximal,
        trials: extra.trials,
        step: extra.step,
        projection: false,
    };
    let mut history = vec![report(0, &cur, w, Extra::default())];
    let mut mu = MU_START;
    let mut warm_ids: Vec<usize> = Vec::new();
    let mut stop = StopReason::MaxIterations;
    let mut stop_no_decrease = false;
    // The violation tolerance in data units: relative to the data's RMS radius.
    let t_tol = options.violation_tolerance * rms_radius(points);
    let mut nu = 0.0f64;
    for it in 0..options.max_iterations {
        let (mut h, mut g) = assemble(&cur.feet, points, n, &shape.basis_at());
        add_smoothing(&mut h, &mut g, &gram, shape.control(), w);
        let mean_diag = (0..nv).map(|i| h[i * nv + i]).sum::<f64>() / nv as f64;
        let (mut ca, mut cb, mut ids) =
            constraints(&cur, points, obstacles.len(), &eff, nv, &shape.basis_at());
        let f_cur = cur.objective(w);
        let mut trials = 0;
        let accepted = loop {
            trials += 1;
            let mut hm = h.clone();
            for i in 0..nv {
                hm[i * nv + i] += mu * mean_diag.max(1e-300);
            }
            let (step, active, qp_iterations) = if cb.is_empty() {
                // H is symmetric: its row-major storage is its column-major storage, and the
                // factorisation works in place.
                let Some(x) = solve_spd(nv, hm, &g) else {
                    if mu < 1.0 {
                        mu *= 100.0;
                        continue;
                    }
                    return Err(FitError::Singular {
                        iteration: it,
                        why: format!("no Cholesky factor with proximal weight {mu:e}"),
                    }
                    .into());
                };
                (x, Vec::new(), 0)
            } else {
                let warm: Vec<usize> = ids
                    .iter()
                    .enumerate()
                    .filter(|(_, id)| warm_ids.contains(id))
                    .map(|(r, _)| r)
                    .collect();
                let qp = Qp {
                    n: nv,
                    h: &hm,
                    g: &g,
                    a: &ca,
                    b: &cb,
                };
                match qp::solve(
                    &qp,
                    &QpOptions {
                        warm_start: warm,
                        ..QpOptions::default()
                    },
                ) {
                    Ok(s) => {
                        // The penalty weight follows the multipliers (the QP's objective is
                        // half of f, so f's multipliers are twice the QP's).
                        let lmax = s.multipliers.iter().copied().fold(0.0, f64::max);
                        nu = nu.max(3.0 * lmax * points.len() as f64);
                        (s.x, s.active, s.iterations)
                    }
                    Err(qp::QpError::NotPositiveDefinite { .. }) if mu < 1.0 => {
                        mu *= 100.0;
                        continue;
                    }
                    Err(e @ qp::QpError::Infeasible { .. }) => {
                        return Err(FitError::Infeasible {
                            iteration: it,
                            source: e,
                        }
                        .into())
                    }
                    Err(e) => {
                        return Err(FitError::Singular {
                            iteration: it,
                            why: e.to_string(),
                        }
                        .into())
                    }
                }
            };
            let mut trial = shape.clone();
            let mut max_step = 0.0f64;
            for (i, c) in trial.control_mut().iter_mut().enumerate() {
                let mut dv = SVector::<f64, D>::zeros();
                for a in 0..D {
                    dv[a] = step[i * D + a];
                }
                max_step = max_step.max(dv.norm());
                *c += dv;
            }
            // Foot points on the moved shape, started from the current ones.
            let next = evaluate_from(&trial, points, obstacles, &eff, &gram, &cur, &mut spare);
            // Lazy obstacle constraints: a sample the step moved into an obstacle although it
            // was farther than the margin (and so unconstrained) gets its constraint,
            // linearised at the current state, and the step is solved again.
            let mut added = false;
            for &(si, _, o, ref f) in &next.near {
                let id = points.len() + si * obstacles.len() + o;
                if f.distance < 0.0 && !ids.contains(&id) {
                    let smp = &cur.samples[si];
                    let of = obstacles[o].closest(&smp.x);
                    push_obstacle_row(&mut ca, &mut cb, smp, &of, nv);
                    ids.push(id);
                    added = true;
                }
            }
            if added {
                spare = next.feet;
                continue;
            }
            let merit_cur = cur.merit(w, nu);
            let merit_next = next.merit(w, nu);
            if merit_next < merit_cur {
                let extra = Extra {
                    constraints: cb.len(),
                    active: active.len(),
                    qp_iterations,
                    proximal: mu,
                    trials,
                    step: max_step,
                };
                warm_ids = active.iter().map(|&r| ids[r]).collect();
                break Some((trial, next, merit_cur - merit_next, extra));
            }
            // Rejected: converged already if feasible and the change is within the tolerance
            // (or the step vanished), else damp and solve again.
            let feasible = cur.violation() <= t_tol;
            if feasible
                && ((merit_next - merit_cur).abs() <= options.tolerance * merit_cur.abs()
                    || max_step <= 1e-12 * (1.0 + shape_scale(shape.control())))
            {
                break None;
            }
            spare = next.feet;
            if mu >= 1e6 {
                stop_no_decrease = true;
                break None;
            }
            mu *= 10.0;
        };
        let Some((trial, next, _, extra)) = accepted else {
            if warming {
                // The unconstrained fit has converged: switch the constraints on.
                warming = false;
                eff.enclose = options.enclose;
                reevaluate(&shape, points, obstacles, &eff, &gram, &mut cur, &mut spare);
                stop_no_decrease = false;
                mu = MU_START;
                continue;
            }
            stop = if stop_no_decrease {
                StopReason::NoDecrease
            } else {
                StopReason::Converged
            };
            break;
        };
        shape = trial;
        spare = std::mem::replace(&mut cur, next).feet;
        mu = (mu * 0.1).max(MU_MIN);
        history.push(report(it + 1, &cur, w, extra));
        let decrease = f_cur - cur.objective(w);
        w *= options.smoothing_decay;
        if warming && decrease < 0.1 * f_cur {
            warming = false;
            eff.enclose = options.enclose;
            reevaluate(&shape, points, obstacles, &eff, &gram, &mut cur, &mut spare);
            mu = MU_START;
            continue;
        }
        if cur.violation() <= t_tol && decrease.abs() <= options.tolerance * f_cur.abs() {
            stop = StopReason::Converged;
            break;
        }
    }
    // Projection: up to two steps `min |c|² s.t.` the linearised constraints, which move the
    // fit the least distance that satisfies them. Each leaves a violation second order in its
    // own (small) length, where a fitting step leaves one second order in the whole step.
    let constrained = eff.enclose.is_some() || !obstacles.is_empty();
    for _ in 0..2 {
        if !constrained || cur.violation() <= t_tol {
            break;
        }
        let (ca, cb, _) = constraints(&cur, points, obstacles.len(), &eff, nv, &shape.basis_at());
        let id: Vec<f64> = (0..nv * nv)
            .map(|k| if k % (nv + 1) == 0 { 1.0 } else { 0.0 })
            .collect();
        let zero = vec![0.0; nv];
        let qp = Qp {
            n: nv,
            h: &id,
            g: &zero,
            a: &ca,
            b: &cb,
        };
        let sol = match qp::solve(&qp, &QpOptions::default()) {
            Ok(s) => s,
            Err(e) => {
                return Err(FitError::Infeasible {
                    iteration: history.len() - 1,
                    source: e,
                }
                .into())
            }
        };
        let mut trial = shape.clone();
        let mut max_step = 0.0f64;
        for (i, c) in trial.control_mut().iter_mut().enumerate() {
            let dv = SVector::<f64, D>::from_fn(|a, _| sol.x[i * D + a]);
            max_step = max_step.max(dv.norm());
            *c += dv;
        }
        let next = evaluate_from(&trial, points, obstacles, &eff, &gram, &cur, &mut spare);
        if next.violation() >= cur.violation() {
            break;
        }
        shape = trial;
        spare = std::mem::replace(&mut cur, next).feet;
        let extra = Extra {
            constraints: cb.len(),
            active: sol.active.len(),
            qp_iterations: sol.iterations,
            proximal: 0.0,
            trials: 1,
            step: max_step,
        };
        let it = history.len();
        history.push(IterationReport {
            projection: true,
            ..report(it, &cur, w, extra)
        });
    }
    Ok((shape, history, stop))
}

fn rms_radius<const D: usize>(points: &[SVector<f64, D>]) -> f64 {
    let n = points.len().max(1) as f64;
    let c = points.iter().fold(SVector::<f64, D>::zeros(), |a, p| a + p) / n;
    (points.iter().map(|p| (p - c).norm_squared()).sum::<f64>() / n).sqrt()
}

fn shape_scale<const D: usize>(ctrl: &[SVector<f64, D>]) -> f64 {
    ctrl.iter().map(|c| c.amax()).fold(0.0, f64::max)
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
struct Extra {
    constraints: usize,
    active: usize,
    qp_iterations: usize,
    proximal: f64,
    trials: usize,
    step: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sparse path of `solve_spd` (a banded 300 x 300 system, like a surface net's) agrees
    /// with the dense Cholesky, and both refuse an indefinite matrix.
    #[test]
    fn sparse_and_dense_solves_agree() {
        let n = 300;
        let band = 20;
        let mut h = vec![0.0; n * n];
        for i in 0..n {
            for j in i.saturating_sub(band)..(i + band + 1).min(n) {
                let v = if i == j {
                    4.0 + (i % 7) as f64
                } else {
                    0.1 * (((i * 31 + j * 17) % 13) as f64 / 13.0 - 0.5)
                };
                h[i * n + j] = v;
                h[j * n + i] = v;
            }
        }
        let g: Vec<f64> = (0..n).map(|i| ((i * 7) % 11) as f64 - 5.0).collect();
        let sparse = solve_spd(n, h.clone(), &g).unwrap();
        let dense = DMatrix::from_row_slice(n, n, &h)
            .cholesky()
            .unwrap()
            .solve(&(-DVector::from_column_slice(&g)));
        let diff = sparse
            .iter()
            .zip(dense.iter())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(diff < 1e-12, "{diff}");
        let mut bad = h;
        bad[5 * n + 5] = -1.0;
        assert!(solve_spd(n, bad, &g).is_none());
    }
}
