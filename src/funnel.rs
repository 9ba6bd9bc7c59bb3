//! Convergence funnels: how far from the truth a registration may start and still land on it.
//!
//! A funnel runs the ordinary coarse-to-fine registration ([`crate::register_with`]) of one pair
//! from many starting poses around a known `T_target_source` and records, per start, whether it
//! converged, whether it *succeeded* (final error within the tolerances of the truth), its final
//! rotation and translation errors and its iterations.
//!
//! Two sweeps ([`Sweep`]):
//! - [`Sweep::XzRy`], the classic funnel picture: translations along directions in the target's
//!   x–z plane against rotations about its y axis, on an `n × n` grid (signed offset × signed
//!   angle); each cell holds the share of its directions that succeeded.
//! - [`Sweep::So3`]: random rotations in SO(3) of given angles about uniformly random axes,
//!   combined with random translations up to a given length (seeded, deterministic).
//!
//! A start perturbs the truth about the source's centroid as the truth places it in the target
//! frame, `c`: `T_start = Trans(c + t) · Rot · Trans(−c) · T_truth`, so its initial errors are
//! the angle of `Rot` and the displacement `t` of the centroid.
//!
//! **Parallelism and determinism.** [`Prepared`] derives the schedule and builds the fields of
//! every stage once (through a [`Backend`]). On the CPU the starts then run in parallel with
//! rayon, each registration on one thread ([`crate::cpu::linearize::linearize_serial`], whose
//! chunked summation is bit-identical to the parallel CPU backend's). On the GPU backend they
//! run in lockstep ([`Prepared::register_batch`]): each iteration evaluates every unfinished
//! start in one batched-hypotheses dispatch. Results are gathered in start order, and the random
//! starts are drawn on one thread from a ChaCha8 stream of the seed, so the same inputs and seed
//! give bit-identical results whatever the thread count (on the GPU: against itself).

use std::path::Path;
use std::time::Instant;

use glam::Vec3;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::backend::Backend;
use crate::cloud::PointCloud;
use crate::cpu::linearize::{
    leading, linearize_serial, residual_norms, LinearSystem, LinearizeParams,
};
use crate::error::Error;
use crate::field::SquaredDistanceField;
use crate::metric::Metric;
use crate::metric::{robust_weight_cost, RobustKernel};
use crate::registration::{
    field_plan, mad_scale, prepare_target, run_schedule, setup, stage_plan, stage_tolerance,
    IterationRecord, Outcome, Registration, RegistrationOptions, Setup, StageReport, StageRules,
    StageRun, StageSource, StopReason, Timings,
};
use crate::se3;

/// A registration problem prepared once and run from many initial poses: the schedule, the
/// frames and the field of every stage are shared (read-only) by all runs, so runs can go in
/// parallel. A run gives exactly what [`crate::register_with`] on the CPU backend gives for the
/// same options and initial pose.
pub struct Prepared {
    setup: Setup,
    opts: RegistrationOptions,
    fields: Vec<SquaredDistanceField>,
    /// Field index per stage.
    stage_field: Vec<usize>,
    world_of_field: Isometry3<f64>,
    world_of_data: Isometry3<f64>,
    backend: crate::backend::BackendReport,
}

impl Prepared {
    /// Validates the inputs (as [`crate::register_with`]; the target must carry what the metric
    /// needs) and builds the fields of every stage with `backend`. `opts.initial` is ignored:
    /// each [`Prepared::register`] call gives its own.
    pub fn new(
        backend: &mut dyn Backend,
        source: &PointCloud,
        target: &PointCloud,
        opts: &RegistrationOptions,
    ) -> Result<Self, Error> {
        let mut opts = opts.clone();
        opts.initial = Isometry3::identity();
        // Many starts run at once, on any thread: a per-stage callback would interleave them.
        opts.on_stage = None;
        let su = setup(source, target, &opts)?;
        // The same fields as the field stage source of `register_with` builds.
        let (wanted, stage_field) = field_plan(&stage_plan(&su), opts.max_field_bytes);
        let fields = backend.build_fields(su.model.clone(), &wanted)?;
        let cs = source.centroid().unwrap_or(Vec3::ZERO).as_dvec3() + source.origin();
        let ct = target.origin() + su.model.center.as_dvec3();
        Ok(Self {
            setup: su,
            opts,
            fields,
            stage_field,
            world_of_field: Isometry3::translation(ct.x, ct.y, ct.z),
            world_of_data: Isometry3::translation(cs.x, cs.y, cs.z),
            backend: crate::backend::BackendReport {
                kind: "cpu".into(),
                threads: Some(1),
                ..Default::default()
            },
        })
    }

    /// The options every run uses.
    pub fn options(&self) -> &RegistrationOptions {
        &self.opts
    }

    /// Registers from `initial` (`T_target_source`, world coordinates) on the calling thread.
    pub fn register(&self, initial: &Isometry3<f64>) -> Result<Registration, Error> {
        crate::registration::check_pose(initial, "initial pose")?;
        let t = Instant::now();
        let mut su = self.setup.clone();
        su.pose = self.world_of_field.inverse() * initial * self.world_of_data;
        let mut src = SharedFields {
            prepared: self,
            stage: 0,
        };
        let mut o = run_schedule(&su, &self.opts, Timings::default(), &mut src)?;
        o.timings.total = t.elapsed().as_secs_f64() * 1e3;
        Ok(su.finish(o, &self.opts, self.backend.clone()))
    }
}

impl Prepared {
    /// Registers from every pose of `initials` in lockstep: each iteration evaluates the
    /// proposals of all unfinished starts in one [`Backend::linearize_batch`] call, which on the
    /// GPU backend is one dispatch with one accumulator per start (the batched hypotheses). The
    /// steps, acceptance rule and stopping rules are those of [`Prepared::register`]; on the CPU
    /// backend the results are bit-identical to it. `backend` must be the one the fields were
    /// built with (so that a GPU backend finds them on the device).
    ///
    /// Robust kernels without a given scale need one residual pass per start and stage; that
    /// pass runs per start.
    pub fn register_batch(
        &self,
        backend: &mut dyn Backend,
        initials: &[Isometry3<f64>],
    ) -> Result<Vec<Registration>, Error> {
        for initial in initials {
            crate::registration::check_pose(initial, "initial pose")?;
        }
        let t = Instant::now();
        let su = &self.setup;
        let opts = &self.opts;
        backend.set_data_with_subset(&su.data, su.coarse)?;
        let k = initials.len();
        let mut poses: Vec<Isometry3<f64>> = initials
            .iter()
            .map(|i| self.world_of_field.inverse() * i * self.world_of_data)
            .collect();
        let mut history: Vec<Vec<IterationRecord>> = vec![Vec::new(); k];
        let mut reports: Vec<Vec<StageReport>> = vec![Vec::new(); k];
        let mut last: Vec<Option<(LinearSystem, StopReason, usize)>> = vec![None; k];
        let mut active: Vec<bool> = vec![true; k];
        for (si, &dmax) in su.stages.iter().enumerate() {
            let field = &self.fields[self.stage_field[si]];
            let is_last = si + 1 == su.stages.len();
            let n = su.stage_points(si) as u64;
            let ids: Vec<usize> = (0..k).filter(|&i| active[i]).collect();
            if ids.is_empty() {
                break;
            }
            let mut scales = vec![1.0f32; k];
            if opts.kernel != RobustKernel::None {
                for &i in &ids {
                    scales[i] = match opts.kernel_scale {
                        Some(s) => s as f32,
                        None => {
                            let p = LinearizeParams::new(
                                &poses[i],
                                dmax as f32,
                                opts.metric,
                                crate::metric::RobustKernel::None,
                                1.0,
                                n as u32,
                            );
                            mad_scale(&backend.residual_norms(field, &p)?).unwrap_or(dmax / 3.0)
                                as f32
                        }
                    };
                }
            }
            let params = |t: &Isometry3<f64>, i: usize| {
                LinearizeParams::new(
                    t,
                    dmax as f32,
                    opts.metric,
                    opts.kernel,
                    scales[i],
                    n as u32,
                )
            };
            let tol = stage_tolerance(opts, su.extent, dmax, is_last);
            let first: Vec<LinearizeParams> = ids.iter().map(|&i| params(&poses[i], i)).collect();
            let systems = backend.linearize_batch(field, &first)?;
            let mut runs: Vec<(usize, StageRun)> = ids
                .iter()
                .zip(systems)
                .map(|(&i, sys)| {
                    let outlier_cost =
                        robust_weight_cost(opts.kernel, dmax as f32, scales[i]).1 as f64;
                    (
                        i,
                        StageRun::new(
                            poses[i],
                            sys,
                            StageRules {
                                stage: si,
                                n,
                                outlier_cost,
                                tol,
                            },
                        ),
                    )
                })
                .collect();
            loop {
                let mut who = Vec::new();
                let mut batch = Vec::new();
                for (slot, (i, run)) in runs.iter_mut().enumerate() {
                    if let Some(c) = run.propose(opts) {
                        who.push(slot);
                        batch.push(params(&c, *i));
                    }
                }
                if batch.is_empty() {
                    break;
                }
                let next = backend.linearize_batch(field, &batch)?;
                for (slot, sys) in who.into_iter().zip(next) {
                    let (i, run) = &mut runs[slot];
                    run.update(sys, opts, &mut history[*i]);
                }
            }
            for (i, run) in runs {
                let reason = run.reason.unwrap_or(StopReason::IterationCap);
                poses[i] = run.pose;
                reports[i].push(StageReport {
                    max_distance: dmax,
                    cell: su.stage_cell(si),
                    field_bytes: field.memory_bytes(),
                    iterations: run.iters,
                    reason,
                });
                last[i] = Some((run.sys, reason, n as usize));
                if reason == StopReason::NoCorrespondences {
                    active[i] = false;
                }
            }
        }
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let mut out = Vec::with_capacity(k);
        for i in 0..k {
            let (sys, reason, points) =
                last[i].ok_or_else(|| Error::InvalidInput("empty schedule".into()))?;
            let o = Outcome {
                pose: poses[i],
                sys,
                reason,
                hit_cap: reports[i]
                    .iter()
                    .any(|r| r.reason == StopReason::IterationCap),
                history: std::mem::take(&mut history[i]),
                stages: std::mem::take(&mut reports[i]),
                // The batch is timed as a whole; each start reports its share.
                timings: Timings {
                    register: ms / k as f64,
                    total: ms / k as f64,
                    ..Default::default()
                },
                points,
            };
            out.push(su.finish(o, opts, backend.report()));
        }
        Ok(out)
    }
}

/// The prepared fields as a stage source, evaluated serially.
struct SharedFields<'a> {
    prepared: &'a Prepared,
    stage: usize,
}

impl SharedFields<'_> {
    fn field(&self) -> &SquaredDistanceField {
        let k = self.prepared.stage_field[self.stage.saturating_sub(1)];
        &self.prepared.fields[k]
    }
}

impl StageSource for SharedFields<'_> {
    fn begin_stage(&mut self, _: f64, _: f64, _: &mut Timings) -> Result<usize, Error> {
        // Stages begin in schedule order; `stage` counts them (1-based after the call).
        self.stage += 1;
        Ok(self.field().memory_bytes())
    }
    fn linearize(&mut self, p: &LinearizeParams) -> Result<LinearSystem, Error> {
        let data = leading(&self.prepared.setup.data, p);
        Ok(linearize_serial(self.field(), data, p))
    }
    fn residual_norms(&mut self, p: &LinearizeParams) -> Result<Vec<f32>, Error> {
        let data = leading(&self.prepared.setup.data, p);
        Ok(residual_norms(self.field(), data, p))
    }
}

/// Which starting poses a funnel tries.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Sweep {
    /// An `n × n` grid of signed translation offsets in `[−max_translation, max_translation]`
    /// against signed rotations about the target's y axis in `[−max_angle_deg, max_angle_deg]`.
    /// Each offset is tried along `directions` directions of the x–z plane, at angles
    /// `k·180°/directions` from +x (1: x only; 2: x and z), so each cell holds `directions`
    /// starts.
    XzRy {
        /// Grid size per axis (≥ 2).
        n: usize,
        /// Largest translation offset (target units).
        max_translation: f64,
        /// Largest rotation (degrees).
        max_angle_deg: f64,
        /// Translation directions per cell (≥ 1).
        directions: usize,
    },
    /// For each angle, `starts` rotations of exactly that angle about uniformly random axes, each
    /// with a translation uniform in the ball of radius `max_translation`.
    So3 {
        /// Rotation angles (degrees).
        angles_deg: Vec<f64>,
        /// Starts per angle (≥ 1).
        starts: usize,
        /// Radius of the translation ball (target units).
        max_translation: f64,
        /// Seed of the ChaCha8 stream the axes and translations are drawn from.
        seed: u64,
    },
}

/// Options of [`run_funnel`].
///
/// `#[non_exhaustive]`: outside d2reg start from `FunnelOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Debug)]
#[non_exhaustive]
pub struct FunnelOptions {
    /// The metrics to sweep, each with the same starts.
    pub metrics: Vec<Metric>,
    /// The starting poses.
    pub sweep: Sweep,
    /// A start succeeds if its final rotation error is below this (degrees) ...
    pub rotation_tolerance_deg: f64,
    /// ... and its final translation error below this (target units).
    pub translation_tolerance: f64,
    /// The registration (its `metric` and `initial` are replaced per run).
    pub registration: RegistrationOptions,
    /// Threads of all the funnel's work (the target's preparation, the fields, the starts);
    /// `None`: the caller's current rayon pool (see [`RegistrationOptions::threads`]).
    pub threads: Option<usize>,
}

impl Default for FunnelOptions {
    /// Point, plane and quadric on a 15 × 15 x–z/y grid of ±5 cm and ±60° with 2 directions;
    /// success within 0.5° and 1 mm (metre-scaled data).
    fn default() -> Self {
        Self {
            metrics: vec![Metric::Point, Metric::Plane, Metric::Quadric],
            sweep: Sweep::XzRy {
                n: 15,
                max_translation: 0.05,
                max_angle_deg: 60.0,
                directions: 2,
            },
            rotation_tolerance_deg: 0.5,
            translation_tolerance: 1e-3,
            registration: RegistrationOptions::default(),
            threads: None,
        }
    }
}

crate::options::setters!(FunnelOptions {
    metrics: Vec<Metric>,
    sweep: Sweep,
    rotation_tolerance_deg: f64,
    translation_tolerance: f64,
    registration: RegistrationOptions,
} optional {
    threads: usize,
});

/// One starting pose.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Start {
    /// Grid cell `(translation index, angle index)` for [`Sweep::XzRy`].
    pub cell: Option<[usize; 2]>,
    /// Rotation axis of the perturbation (unit).
    pub axis: [f64; 3],
    /// Signed rotation angle of the perturbation (degrees).
    pub angle_deg: f64,
    /// Displacement of the source centroid (target units).
    pub translation: [f64; 3],
    /// The initial `T_target_source`.
    #[serde(serialize_with = "ser_iso")]
    pub initial: Isometry3<f64>,
}

/// What one start gave.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StartResult {
    /// Index into [`FunnelResult::starts`].
    pub start: usize,
    /// Whether the registration reported convergence.
    pub converged: bool,
    /// Whether the final pose is within the tolerances of the truth.
    pub success: bool,
    /// Final rotation error (degrees).
    pub rotation_error_deg: f64,
    /// Final translation error (target units).
    pub translation_error: f64,
    /// Iterations over all stages.
    pub iterations: usize,
    /// Why the last stage stopped.
    pub reason: StopReason,
}

/// One metric's funnel.
#[derive(Clone, Debug, Serialize)]
pub struct MetricFunnel {
    /// The metric.
    pub metric: Metric,
    /// Per start, in start order.
    pub results: Vec<StartResult>,
    /// Starts that succeeded.
    pub successes: usize,
    /// `successes / starts`.
    pub success_rate: f64,
    /// [`Sweep::XzRy`]: the area of the succeeding region, `success_rate × (2 max_translation)
    /// × (2 max_angle_deg)` (units × degrees); `None` for [`Sweep::So3`].
    pub funnel_area: Option<f64>,
    /// [`Sweep::So3`]: success rate per angle, `(angle_deg, rate)`.
    pub rate_by_angle: Vec<(f64, f64)>,
    /// [`Sweep::XzRy`]: success share per cell, `[angle index][translation index]`.
    pub grid: Vec<Vec<f64>>,
    /// Wall time of all starts (seconds).
    pub seconds: f64,
    /// Starts per second.
    pub starts_per_second: f64,
}

/// The result of [`run_funnel`].
#[derive(Clone, Debug, Serialize)]
pub struct FunnelResult {
    /// The sweep run.
    pub sweep: Sweep,
    /// The truth `T_target_source`.
    #[serde(serialize_with = "ser_iso")]
    pub truth: Isometry3<f64>,
    /// Success tolerance on rotation (degrees).
    pub rotation_tolerance_deg: f64,
    /// Success tolerance on translation.
    pub translation_tolerance: f64,
    /// The starting poses (shared by all metrics).
    pub starts: Vec<Start>,
    /// Per metric.
    pub metrics: Vec<MetricFunnel>,
    /// Source and target point counts.
    pub points: [usize; 2],
    /// Threads the starts ran on.
    pub threads: usize,
    /// The backend that ran them.
    pub backend: crate::backend::BackendReport,
}

fn ser_iso<S: serde::Serializer>(t: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
    se3::to_matrix(t).serialize(s)
}

/// The most starting poses a sweep may have (per metric). Each start is a whole registration:
/// a million would take hours even at 5 ms each, and beyond it the result's per-start records
/// (and, with absurd sweep sizes, their allocation) are what a typo costs.
pub const MAX_STARTS: usize = 1_000_000;

/// The starting poses of `sweep` around `truth`, perturbing about `center` (the source centroid
/// in the target frame, world coordinates).
///
/// # Errors
/// [`Error::InvalidInput`] for degenerate or non-finite sweep parameters, or more than
/// [`MAX_STARTS`] starts.
pub fn starts(
    sweep: &Sweep,
    truth: &Isometry3<f64>,
    center: Vector3<f64>,
) -> Result<Vec<Start>, Error> {
    let make = |cell, axis: Vector3<f64>, angle_deg: f64, t: Vector3<f64>| {
        let rot = UnitQuaternion::from_scaled_axis(axis * angle_deg.to_radians());
        let p = Translation3::from(center + t) * rot * Translation3::from(-center);
        Start {
            cell,
            axis: [axis.x, axis.y, axis.z],
            angle_deg,
            translation: [t.x, t.y, t.z],
            initial: p * truth,
        }
    };
    let finite = |name: &str, v: f64| {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(Error::InvalidInput(format!(
                "funnel {name} must be finite and non-negative, got {v}"
            )))
        }
    };
    match sweep {
        Sweep::XzRy {
            n,
            max_translation,
            max_angle_deg,
            directions,
        } => {
            if *n < 2 {
                return Err(Error::InvalidInput(format!(
                    "funnel grid needs at least 2 steps per axis, got {n}"
                )));
            }
            if *directions < 1 {
                return Err(Error::InvalidInput(
                    "funnel needs at least 1 translation direction".into(),
                ));
            }
            finite("max translation", *max_translation)?;
            finite("max angle", *max_angle_deg)?;
            too_many(
                &format!("a {n} x {n} grid with {directions} directions per cell"),
                n.checked_mul(*n).and_then(|c| c.checked_mul(*directions)),
            )?;
            let step = |i: usize, m: f64| -m + 2.0 * m * i as f64 / (*n - 1) as f64;
            let mut out = Vec::with_capacity(n * n * directions);
            for j in 0..*n {
                for i in 0..*n {
                    for k in 0..*directions {
                        let phi = std::f64::consts::PI * k as f64 / *directions as f64;
                        let d = Vector3::new(phi.cos(), 0.0, phi.sin());
                        out.push(make(
                            Some([i, j]),
                            Vector3::y(),
                            step(j, *max_angle_deg),
                            d * step(i, *max_translation),
                        ));
                    }
                }
            }
            Ok(out)
        }
        Sweep::So3 {
            angles_deg,
            starts,
            max_translation,
            seed,
        } => {
            if *starts < 1 || angles_deg.is_empty() {
                return Err(Error::InvalidInput(
                    "an SO(3) funnel needs at least one angle and one start per angle".into(),
                ));
            }
            finite("max translation", *max_translation)?;
            for &a in angles_deg {
                finite("angle", a)?;
            }
            too_many(
                &format!("{} angles with {starts} starts each", angles_deg.len()),
                angles_deg.len().checked_mul(*starts),
            )?;
            let mut rng = ChaCha8Rng::seed_from_u64(*seed);
            let mut out = Vec::new();
            for &a in angles_deg {
                for _ in 0..*starts {
                    let axis = random_unit(&mut rng);
                    let dir = random_unit(&mut rng);
                    let r = max_translation * rng.random::<f64>().cbrt();
                    out.push(make(None, axis, a, dir * r));
                }
            }
            Ok(out)
        }
    }
}

/// Refuses a sweep of `count` starts (`None`: beyond `usize`) above [`MAX_STARTS`].
fn too_many(what: &str, count: Option<usize>) -> Result<(), Error> {
    match count {
        Some(c) if c <= MAX_STARTS => Ok(()),
        c => Err(Error::InvalidInput(format!(
            "funnel: {what}: {} starts per metric; at most {MAX_STARTS}",
            c.map_or_else(|| format!("more than {}", usize::MAX), |c| c.to_string())
        ))),
    }
}

/// A direction uniform on the unit sphere (uniform z and azimuth, Archimedes).
pub fn random_unit(rng: &mut impl Rng) -> Vector3<f64> {
    let z: f64 = rng.random_range(-1.0..=1.0);
    let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let s = (1.0 - z * z).max(0.0).sqrt();
    Vector3::new(s * phi.cos(), s * phi.sin(), z)
}

/// A rigid motion with a rotation uniform over SO(3) (Shoemake's subgroup algorithm) and a
/// translation uniform in the ball of radius `r`: the random starts of the global-registration
/// acceptance test and of its Open3D comparison (`examples/global_starts.rs`).
pub fn random_motion(rng: &mut impl Rng, r: f64) -> nalgebra::Isometry3<f64> {
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let tau = std::f64::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let q = nalgebra::Quaternion::new(
        b * (tau * u3).cos(),
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
    );
    let d = random_unit(rng) * (r * rng.random::<f64>().cbrt());
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::from(d),
        nalgebra::UnitQuaternion::from_quaternion(q),
    )
}

/// Runs the funnel of `source` onto `target` around `truth` (`T_target_source`). The target is
/// prepared on a copy by [`prepare_target`] for each metric in turn: normals and curvatures
/// estimated when a metric needs them and the target lacks them, unusable ones (NaN, zero)
/// handled as that function says.
/// `backend` builds the fields; the starts run in parallel on the CPU, or in lockstep batches on
/// a GPU backend (see the module docs).
///
/// # Errors
/// Invalid sweeps or tolerances, and whatever [`crate::register_with`] refuses.
pub fn run_funnel(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    truth: &Isometry3<f64>,
    opts: &FunnelOptions,
) -> Result<FunnelResult, Error> {
    if opts.metrics.is_empty() {
        return Err(Error::InvalidInput(
            "the funnel needs at least one metric".into(),
        ));
    }
    crate::registration::check_pose(truth, "truth")?;
    for (name, v) in [
        ("rotation tolerance", opts.rotation_tolerance_deg),
        ("translation tolerance", opts.translation_tolerance),
    ] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "funnel {name} must be positive, got {v}"
            )));
        }
    }
    // Everything, the target's preparation and the fields included, on one pool.
    crate::cpu::in_pool(opts.threads, || {
        run_funnel_here(backend, source, target, truth, opts)
    })?
}

/// [`run_funnel`] after its checks, on the calling thread's current pool.
fn run_funnel_here(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    truth: &Isometry3<f64>,
    opts: &FunnelOptions,
) -> Result<FunnelResult, Error> {
    let threads = rayon::current_num_threads();
    // The starts first: a sweep it refuses should not wait for the target's preparation.
    let c = source.centroid().unwrap_or(Vec3::ZERO).as_dvec3() + source.origin();
    let center = truth * nalgebra::Point3::new(c.x, c.y, c.z);
    let starts = starts(&opts.sweep, truth, center.coords)?;
    let mut target = target.clone();
    for &m in &opts.metrics {
        prepare_target(&mut target, m)?;
    }
    let mut metrics = Vec::new();
    for &metric in &opts.metrics {
        let ropts = RegistrationOptions {
            metric,
            ..opts.registration.clone()
        };
        let prepared = Prepared::new(backend, source, &target, &ropts)?;
        let t = Instant::now();
        let judge = |k: usize, r: &Registration| {
            let (dr, dt) = se3::distance(&r.transform, truth);
            let rot = dr.to_degrees();
            StartResult {
                start: k,
                converged: r.converged,
                success: rot < opts.rotation_tolerance_deg && dt < opts.translation_tolerance,
                rotation_error_deg: rot,
                translation_error: dt,
                iterations: r.iterations,
                reason: r.reason,
            }
        };
        let results: Vec<StartResult> = if backend.report().kind == "gpu" {
            // On the GPU all starts step in lockstep: one batched dispatch per iteration.
            let initials: Vec<Isometry3<f64>> = starts.iter().map(|s| s.initial).collect();
            let regs = prepared.register_batch(backend, &initials)?;
            regs.iter().enumerate().map(|(k, r)| judge(k, r)).collect()
        } else {
            // On the CPU one single-threaded registration per start, in parallel.
            starts
                .par_iter()
                .enumerate()
                .map(|(k, s)| Ok(judge(k, &prepared.register(&s.initial)?)))
                .collect::<Result<_, Error>>()?
        };
        let seconds = t.elapsed().as_secs_f64();
        metrics.push(summarize(metric, &opts.sweep, &starts, results, seconds));
    }
    Ok(FunnelResult {
        sweep: opts.sweep.clone(),
        truth: *truth,
        rotation_tolerance_deg: opts.rotation_tolerance_deg,
        translation_tolerance: opts.translation_tolerance,
        starts,
        metrics,
        points: [source.len(), target.len()],
        threads,
        backend: backend.report(),
    })
}

fn summarize(
    metric: Metric,
    sweep: &Sweep,
    starts: &[Start],
    results: Vec<StartResult>,
    seconds: f64,
) -> MetricFunnel {
    let successes = results.iter().filter(|r| r.success).count();
    let rate = successes as f64 / results.len().max(1) as f64;
    let (mut grid, mut by_angle, mut area) = (Vec::new(), Vec::new(), None);
    match sweep {
        Sweep::XzRy {
            n,
            max_translation,
            max_angle_deg,
            directions,
        } => {
            grid = vec![vec![0.0; *n]; *n];
            for (s, r) in starts.iter().zip(&results) {
                if let (Some([i, j]), true) = (s.cell, r.success) {
                    grid[j][i] += 1.0 / *directions as f64;
                }
            }
            area = Some(rate * 4.0 * max_translation * max_angle_deg);
        }
        Sweep::So3 {
            angles_deg,
            starts: per,
            ..
        } => {
            for (a, chunk) in angles_deg.iter().zip(results.chunks(*per)) {
                let ok = chunk.iter().filter(|r| r.success).count();
                by_angle.push((*a, ok as f64 / chunk.len() as f64));
            }
        }
    }
    MetricFunnel {
        metric,
        successes,
        success_rate: rate,
        funnel_area: area,
        rate_by_angle: by_angle,
        grid,
        starts_per_second: results.len() as f64 / seconds.max(1e-9),
        seconds,
        results,
    }
}

/// `T_common_scan` of the scan `name` (a file name such as `bun045.ply`) from the text of a
/// Stanford `bun.conf`: its `bmesh NAME tx ty tz qx qy qz qw` line gives
/// `p_common = R p_scan + t` with `R` the rotation of the quaternion `(−qx, −qy, −qz, qw)` (the
/// convention that fits the points; see the data README).
///
/// # Errors
/// [`Error::InvalidInput`] naming the file and line when the scan is missing or its line is
/// malformed.
pub fn bunny_conf_pose(
    conf: &str,
    file: impl AsRef<Path>,
    name: &str,
) -> Result<Isometry3<f64>, Error> {
    let file = file.as_ref();
    let (ln, line) = conf
        .lines()
        .enumerate()
        .find(|(_, l)| {
            let mut w = l.split_whitespace();
            w.next() == Some("bmesh") && w.next() == Some(name)
        })
        .ok_or_else(|| {
            Error::InvalidInput(format!("{}: no 'bmesh {name} ...' line", file.display()))
        })?;
    let v = line
        .split_whitespace()
        .skip(2)
        .map(|t| t.parse::<f64>().ok().filter(|x| x.is_finite()))
        .collect::<Option<Vec<f64>>>()
        .filter(|v| v.len() == 7)
        .ok_or_else(|| {
            Error::InvalidInput(format!(
                "{} line {}: expected 'bmesh {name} tx ty tz qx qy qz qw' with 7 finite numbers",
                file.display(),
                ln + 1
            ))
        })?;
    let q = Quaternion::new(v[6], -v[3], -v[4], -v[5]);
    if !(q.norm() > 1e-9) {
        return Err(Error::InvalidInput(format!(
            "{} line {}: zero quaternion",
            file.display(),
            ln + 1
        )));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// `T_target_source` of two scans of a `bun.conf` (`T_common_target⁻¹ T_common_source`).
pub fn bunny_conf_truth(
    conf_path: impl AsRef<Path>,
    source_name: &str,
    target_name: &str,
) -> Result<Isometry3<f64>, Error> {
    let conf_path = conf_path.as_ref();
    let cannot = |e: &dyn std::fmt::Display| {
        Error::InvalidInput(format!("cannot read {}: {e}", conf_path.display()))
    };
    let conf = crate::io::read_small_text(conf_path, crate::io::SMALL_TEXT_LIMIT)
        .map_err(|e| cannot(&e))?;
    let conf = String::from_utf8(conf).map_err(|e| cannot(&e))?;
    Ok(bunny_conf_pose(&conf, conf_path, target_name)?.inverse()
        * bunny_conf_pose(&conf, conf_path, source_name)?)
}

#[cfg(feature = "png")]
pub(crate) mod png;
#[cfg(feature = "png")]
pub use png::render_png;
