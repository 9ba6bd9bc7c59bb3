//! The registration loop in the squared distance field.
//!
//! ```text
//! data points (source, centred) ─┐
//! model (target) → field per stage ─→ linearize → (H, b, cost) → damped GN step → pose update
//!                                   ↑______________________________________________|
//! ```
//! A coarse-to-fine schedule of maximum correspondence distances drives it: each stage has its
//! own field (coarser cells for wider bands), and the last stage admits only pairs a few point
//! spacings apart, so that partial overlap does not bias the result. Each step is accepted only
//! if the truncated cost (inliers' robust cost plus `ρ(max distance)` for every point without a
//! correspondence) decreases; otherwise the damping grows. This rules out cycling between two
//! correspondence sets: when no step decreases the cost the stage stops on its best pose.

use std::sync::Arc;
use std::time::Instant;

use glam::{DVec3, Vec3};
use nalgebra::{Isometry3, Matrix6, Translation3};
use serde::Serialize;

use crate::backend::{Backend, BackendReport};
use crate::cloud::PointCloud;
use crate::cpu::linearize::{LinearSystem, LinearizeParams};
use crate::error::Error;
use crate::field::{FieldOptions, Model, SquaredDistanceField};
use crate::metric::{robust_weight_cost, Metric, RobustKernel};
use crate::se3;
use crate::solver::{degeneracy, solve_step, Degeneracy, DofMask};

/// Options of a registration. `Default` derives everything from the data.
#[derive(Clone, Debug)]
pub struct RegistrationOptions {
    /// The error form to minimise.
    pub metric: Metric,
    /// Robust kernel.
    pub kernel: RobustKernel,
    /// Kernel scale; `None` estimates it per stage as 1.4826 × the median residual norm.
    pub kernel_scale: Option<f64>,
    /// Initial guess of `T_target_source` (world coordinates).
    pub initial: Isometry3<f64>,
    /// Maximum correspondence distance of the last stage; `None`: 3 target point spacings.
    pub max_distance: Option<f64>,
    /// Maximum correspondence distance of the first stage; `None`: a tenth of the target's
    /// bounding-box diagonal (at least the last stage's).
    pub initial_max_distance: Option<f64>,
    /// Ratio between successive stages' distances (> 1).
    pub stage_ratio: f64,
    /// Cell size of the finest field; `None`: the target's point spacing.
    pub cell: Option<f64>,
    /// Iteration cap per stage.
    pub max_iterations: usize,
    /// Stop when the rotation step is below this (radians) ...
    pub rotation_tolerance: f64,
    /// ... and the translation step below this times the target's extent.
    pub translation_tolerance: f64,
    /// Or when the relative decrease of the cost stays below this for 3 accepted steps.
    pub cost_tolerance: f64,
    /// Degrees of freedom to estimate.
    pub mask: DofMask,
    /// Largest field (bytes) to build.
    pub max_field_bytes: u64,
}

impl Default for RegistrationOptions {
    fn default() -> Self {
        Self {
            metric: Metric::Quadric,
            kernel: RobustKernel::None,
            kernel_scale: None,
            initial: Isometry3::identity(),
            max_distance: None,
            initial_max_distance: None,
            stage_ratio: 3.0,
            cell: None,
            max_iterations: 50,
            rotation_tolerance: 1e-6,
            translation_tolerance: 1e-6,
            cost_tolerance: 1e-7,
            mask: DofMask::ALL,
            max_field_bytes: 2 << 30,
        }
    }
}

/// Why a stage (or the registration) stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The step fell below the tolerances.
    SmallStep,
    /// The cost stopped decreasing by more than the relative tolerance.
    SmallCostChange,
    /// No damped step decreased the cost (correspondences cycling); stopped on the best pose.
    NoDecrease,
    /// The iteration cap was reached.
    IterationCap,
    /// No (or too few) data points found a correspondence.
    NoCorrespondences,
}

impl StopReason {
    /// True for the reasons that count as convergence.
    pub fn converged(self) -> bool {
        matches!(
            self,
            Self::SmallStep | Self::SmallCostChange | Self::NoDecrease
        )
    }
}

/// One iteration of the loop.
#[derive(Clone, Debug, Serialize)]
pub struct IterationRecord {
    /// Stage index (0 = coarsest).
    pub stage: usize,
    /// Truncated cost before the step.
    pub cost: f64,
    /// Inliers before the step.
    pub inliers: u64,
    /// Rotation step (radians).
    pub rotation_step: f64,
    /// Translation step.
    pub translation_step: f64,
    /// Levenberg–Marquardt damping used.
    pub lambda: f64,
    /// Whether the step was accepted.
    pub accepted: bool,
}

/// Milliseconds per stage of the work.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Timings {
    /// Target normals and curvatures, when the registration had to estimate them.
    pub preprocess: f64,
    /// Field builds.
    pub field: f64,
    /// The iterations.
    pub register: f64,
    /// Everything in [`register`].
    pub total: f64,
}

/// A schedule stage as it ran.
#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    /// Maximum correspondence distance.
    pub max_distance: f64,
    /// Cell size of its field.
    pub cell: f64,
    /// Bytes of its field (grid and model).
    pub field_bytes: usize,
    /// Iterations run.
    pub iterations: usize,
    /// Why it stopped.
    pub reason: StopReason,
}

/// The result of a registration.
#[derive(Clone, Debug, Serialize)]
pub struct Registration {
    /// `T_target_source` in world coordinates.
    #[serde(serialize_with = "ser_iso")]
    pub transform: Isometry3<f64>,
    /// True if the last stage converged (and correspondences were found).
    pub converged: bool,
    /// Why the last stage stopped.
    pub reason: StopReason,
    /// Iterations over all stages.
    pub iterations: usize,
    /// True if any stage hit the iteration cap.
    pub hit_iteration_cap: bool,
    /// Every iteration.
    pub history: Vec<IterationRecord>,
    /// The stages of the schedule.
    pub stages: Vec<StageReport>,
    /// Share of source points with a correspondence within the last stage's maximum distance.
    pub fitness: f64,
    /// RMS distance of those correspondences.
    pub rmse: f64,
    /// The information matrix `H` at the result, in the tangent space of the field frame
    /// (left perturbation about the target's centroid, `(ω, v)`).
    #[serde(serialize_with = "ser_mat6")]
    pub information: Matrix6<f64>,
    /// Eigen-analysis of `H`.
    pub degeneracy: Degeneracy,
    /// Timings (ms).
    pub timings: Timings,
    /// What ran it.
    pub backend: BackendReport,
    /// The metric used.
    pub metric: Metric,
}

fn ser_iso<S: serde::Serializer>(t: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
    se3::to_matrix(t).serialize(s)
}

fn ser_mat6<S: serde::Serializer>(m: &Matrix6<f64>, s: S) -> Result<S::Ok, S::Error> {
    let rows: Vec<[f64; 6]> = (0..6).map(|i| std::array::from_fn(|j| m[(i, j)])).collect();
    rows.serialize(s)
}

fn translation(v: DVec3) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(v.x, v.y, v.z), Default::default())
}

/// Checks that a cloud can be registered: at least 3 points, not all on one line.
pub fn check_cloud(cloud: &PointCloud, role: &str) -> Result<(), Error> {
    if cloud.len() < 3 {
        return Err(Error::InvalidInput(format!(
            "the {role} cloud has {} points; registration needs at least 3",
            cloud.len()
        )));
    }
    let c = cloud.centroid().unwrap_or(Vec3::ZERO).as_dvec3();
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in cloud.positions() {
        let d = p.as_dvec3() - c;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        cov += v * v.transpose();
    }
    let mut e: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    e.sort_by(f64::total_cmp);
    if e[2] <= 0.0 || e[1] <= 1e-12 * e[2] {
        return Err(Error::Degenerate(format!(
            "the {role} cloud's {} points are all on one line (or one point); \
             a rigid pose is not determined",
            cloud.len()
        )));
    }
    Ok(())
}

/// The schedule of maximum distances, coarse to fine.
fn schedule(first: f64, last: f64, ratio: f64) -> Vec<f64> {
    let mut out = vec![];
    let mut d = first.max(last);
    while d > last * ratio.sqrt() && out.len() < 12 {
        out.push(d);
        d /= ratio;
    }
    out.push(last);
    out
}

/// Registers `source` to `target` with `backend`. The target must already carry what the metric
/// needs (normals for plane, normals and curvatures for quadric): see [`crate::register`] for
/// the call that prepares it.
pub fn register_with(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    let t_start = Instant::now();
    check_cloud(source, "source")?;
    check_cloud(target, "target")?;
    if opts.metric != Metric::Point && target.normals().is_none() {
        return Err(Error::InvalidInput(format!(
            "the {} metric needs target normals",
            opts.metric
        )));
    }
    if opts.metric == Metric::Quadric && target.curvatures().is_none() {
        return Err(Error::InvalidInput(
            "the quadric metric needs target curvatures".into(),
        ));
    }
    for (name, v) in [
        ("max distance", opts.max_distance),
        ("initial max distance", opts.initial_max_distance),
        ("cell", opts.cell),
    ] {
        if let Some(v) = v {
            if !(v > 0.0 && v.is_finite()) {
                return Err(Error::InvalidInput(format!(
                    "{name} must be positive and finite, got {v}"
                )));
            }
        }
    }
    if !(opts.stage_ratio > 1.0) {
        return Err(Error::InvalidInput(format!(
            "stage ratio must exceed 1, got {}",
            opts.stage_ratio
        )));
    }

    let model = Arc::new(Model::from_cloud(target)?);
    let (lo, hi) = target.bounds().unwrap_or_default();
    let extent = (hi - lo).length() as f64;
    let spacing =
        crate::preprocess::point_spacing(target.positions()).unwrap_or(extent as f32 * 1e-3) as f64;
    let last = opts.max_distance.unwrap_or(3.0 * spacing);
    let first = opts
        .initial_max_distance
        .unwrap_or((0.1 * extent).max(last));
    let fine_cell = opts.cell.unwrap_or(spacing);
    let stages = schedule(first, last, opts.stage_ratio);

    // Data frame: source working coordinates minus the source centroid.
    let cs = source.centroid().unwrap_or(Vec3::ZERO);
    let data: Vec<Vec3> = source.positions().iter().map(|p| *p - cs).collect();
    backend.set_data(&data)?;
    let n = data.len() as u64;
    let world_of_field = translation(target.origin() + model.center.as_dvec3());
    let world_of_data = translation(source.origin() + cs.as_dvec3());
    let mut pose = world_of_field.inverse() * opts.initial * world_of_data;

    let mut history = Vec::new();
    let mut reports = Vec::new();
    let mut timings = Timings::default();
    let mut last_sys: Option<(LinearSystem, f64)> = None;
    let mut hit_cap = false;
    let mut reason = StopReason::NoCorrespondences;
    let mut fields: Vec<SquaredDistanceField> = Vec::new();

    for (si, &dmax) in stages.iter().enumerate() {
        let cell = fine_cell.max(dmax / 3.0);
        let t_field = Instant::now();
        let fopts = FieldOptions {
            cell: cell as f32,
            band: dmax as f32,
            max_bytes: opts.max_field_bytes,
        };
        let field = match fields
            .iter()
            .position(|f| f.grid.cell == fopts.cell && f.grid.band() >= fopts.band)
        {
            Some(i) => fields.swap_remove(i),
            None => backend.build_field(model.clone(), &fopts)?,
        };
        timings.field += t_field.elapsed().as_secs_f64() * 1e3;
        let t_reg = Instant::now();

        let scale = match (opts.kernel, opts.kernel_scale) {
            (RobustKernel::None, _) => 1.0,
            (_, Some(s)) => s,
            _ => {
                let p =
                    LinearizeParams::new(&pose, dmax as f32, opts.metric.code(), 0, 1.0, n as u32);
                mad_scale(&backend.residual_norms(&field, &p)?).unwrap_or(dmax / 3.0)
            }
        } as f32;
        let params = |t: &Isometry3<f64>| {
            LinearizeParams::new(
                t,
                dmax as f32,
                opts.metric.code(),
                opts.kernel.code(),
                scale,
                n as u32,
            )
        };
        let outlier_cost = robust_weight_cost(opts.kernel.code(), dmax as f32, scale).1 as f64;
        let truncated = |s: &LinearSystem| s.cost + (n - s.inliers) as f64 * outlier_cost;

        let mut sys = backend.linearize(&field, &params(&pose))?;
        let mut lambda = 1e-6;
        let mut small_changes = 0;
        let mut iters = 0;
        reason = StopReason::IterationCap;
        while iters < opts.max_iterations {
            if sys.inliers < 6 {
                reason = StopReason::NoCorrespondences;
                break;
            }
            iters += 1;
            let delta = solve_step(&sys, &opts.mask, lambda);
            let step = se3::exp(&delta);
            let (rot, tr) = se3::magnitude(&step);
            let candidate = step * pose;
            let next = backend.linearize(&field, &params(&candidate))?;
            let (c0, c1) = (truncated(&sys), truncated(&next));
            let accepted = c1 <= c0 && next.inliers >= 6;
            history.push(IterationRecord {
                stage: si,
                cost: c0,
                inliers: sys.inliers,
                rotation_step: rot,
                translation_step: tr,
                lambda,
                accepted,
            });
            if accepted {
                pose = candidate;
                sys = next;
                lambda = (lambda * 0.3).max(1e-9);
                if rot < opts.rotation_tolerance && tr < opts.translation_tolerance * extent {
                    reason = StopReason::SmallStep;
                    break;
                }
                small_changes = if c0 - c1 <= opts.cost_tolerance * c0 {
                    small_changes + 1
                } else {
                    0
                };
                if small_changes >= 3 {
                    reason = StopReason::SmallCostChange;
                    break;
                }
            } else {
                lambda *= 10.0;
                if lambda > 1e4 {
                    reason = StopReason::NoDecrease;
                    break;
                }
            }
        }
        hit_cap |= reason == StopReason::IterationCap;
        timings.register += t_reg.elapsed().as_secs_f64() * 1e3;
        reports.push(StageReport {
            max_distance: dmax,
            cell,
            field_bytes: field.memory_bytes(),
            iterations: iters,
            reason,
        });
        last_sys = Some((sys, dmax));
        fields.push(field);
        if reason == StopReason::NoCorrespondences {
            break;
        }
    }

    let (sys, _) = last_sys.expect("the schedule has at least one stage");
    let transform = world_of_field * pose * world_of_data.inverse();
    let fitness = sys.inliers as f64 / n as f64;
    let rmse = if sys.inliers > 0 {
        (sys.sq_dist / sys.inliers as f64).sqrt()
    } else {
        0.0
    };
    let converged = reason.converged() && sys.inliers >= 6;
    timings.total = t_start.elapsed().as_secs_f64() * 1e3;
    Ok(Registration {
        transform,
        converged,
        reason,
        iterations: history.len(),
        hit_iteration_cap: hit_cap,
        history,
        stages: reports,
        fitness,
        rmse,
        information: sys.h,
        degeneracy: degeneracy(&sys.h, &opts.mask, extent, 1e6),
        timings,
        backend: backend.report(),
        metric: opts.metric,
    })
}

/// Robust scale from residual norms: 1.4826 × their median (the MAD about zero).
pub fn mad_scale(norms: &[f32]) -> Option<f64> {
    let mut v: Vec<f32> = norms.iter().copied().filter(|&e| e >= 0.0).collect();
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    let s = 1.4826 * *m as f64;
    (s > 0.0).then_some(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_ends_at_the_last_distance() {
        let s = schedule(1.0, 0.01, 3.0);
        assert_eq!(*s.last().unwrap(), 0.01);
        assert!(s.windows(2).all(|w| w[0] > w[1]));
        assert_eq!(schedule(0.01, 0.01, 3.0), vec![0.01]);
    }

    #[test]
    fn mad_of_a_gaussian_is_its_sigma() {
        // Half-normal magnitudes of N(0, 0.5): median of |e| ≈ 0.6745 σ.
        let v: Vec<f32> = (1..2000)
            .map(|i| {
                let u = i as f64 / 2000.0;
                // Inverse CDF of the half-normal at u, by bisection on erf.
                let (mut lo, mut hi) = (0.0f64, 10.0f64);
                for _ in 0..60 {
                    let m = 0.5 * (lo + hi);
                    if libm_erf(m / 2f64.sqrt()) < u {
                        lo = m
                    } else {
                        hi = m
                    }
                }
                (0.5 * lo) as f32
            })
            .collect();
        let s = mad_scale(&v).unwrap();
        assert!((s - 0.5).abs() < 0.01, "{s}");
    }

    // Abramowitz–Stegun 7.1.26 (|error| < 1.5e-7), enough for the test above.
    fn libm_erf(x: f64) -> f64 {
        let t = 1.0 / (1.0 + 0.3275911 * x);
        let y = 1.0
            - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t
                + 0.254829592)
                * t
                * (-x * x).exp();
        y
    }
}
