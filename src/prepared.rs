//! A target prepared once and registered against many sources: its normals and curvatures are
//! estimated, its model packed and the field of every stage built when it is made, and each
//! [`PreparedTarget::register`] only sorts the source and runs the iterations. This is what an
//! application that tracks frames against one model, or scores many clouds against it, needs;
//! [`PreparedTarget::score`] evaluates many poses of a source in one batched call.

use std::time::Instant;

use nalgebra::Isometry3;

use crate::backend::{make_backend, recoverable_on_cpu, Backend, BackendChoice, BackendReport};
use crate::cloud::PointCloud;
use crate::cpu::backend::in_pool;
use crate::error::Error;
use crate::field::SquaredDistanceField;
use crate::metric::{robust_weight_cost, RobustKernel};
use crate::registration::{
    check_cloud, check_pose, field_plan, prepare_target, run_schedule, setup_target, Registration,
    RegistrationOptions, Setup, StageSource, TargetSetup, Timings,
};
use crate::stage::{LinearSystem, LinearizeParams};

/// A target ready for any number of registrations with the same options (see the module
/// docs). On the CPU backend a registration gives bit for bit what [`crate::register`] gives
/// for the same source, target and options.
///
/// # Example
/// ```
/// use d2reg::{se3, synthetic, BackendChoice, PreparedTarget, RegistrationOptions};
/// let target = synthetic::model(60);
/// let motion = se3::exp(&nalgebra::Vector6::new(0.05, 0.0, 0.02, 0.03, 0.0, 0.0));
/// let opts = RegistrationOptions::default().backend(BackendChoice::Cpu);
/// let mut prepared = PreparedTarget::new(&target, &opts)?;
/// for seed in 1..3 {
///     let source = synthetic::scan(3000, -0.5, 0.0, &motion, seed);
///     let r = prepared.register(&source, &nalgebra::Isometry3::identity())?;
///     let (rot, trans) = se3::distance(&r.transform, &motion.inverse());
///     assert!(r.converged && rot < 1e-3 && trans < 1e-3);
/// }
/// # Ok::<(), d2reg::Error>(())
/// ```
pub struct PreparedTarget {
    target: PointCloud,
    opts: RegistrationOptions,
    setup: TargetSetup,
    backend: Box<dyn Backend>,
    /// Whether a GPU that fails recoverably may be replaced by the CPU (`Auto` only).
    may_fall_back: bool,
    fields: Vec<SquaredDistanceField>,
    /// Index into `fields` of each stage's field.
    stage_field: Vec<usize>,
    timings: Timings,
}

/// One pose's score from [`PreparedTarget::score`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct PoseScore {
    /// The truncated cost the last stage minimises: each source point's squared error (in the
    /// options' metric, without a robust kernel) within the last stage's maximum distance, and
    /// the squared maximum distance for every other point. Lower is better.
    pub cost: f64,
    /// Source points within the maximum distance.
    pub inliers: u64,
    /// `inliers` over the source's points.
    pub fitness: f64,
}

impl PreparedTarget {
    /// Prepares `target` for `opts`: estimates what the metric needs ([`prepare_target`]),
    /// makes the backend `opts.backend` asks for and builds every stage's field on it, all
    /// within `opts.threads` threads. `opts.initial` is ignored (each registration gives its
    /// own). Under [`BackendChoice::Auto`] a GPU that fails in a way the CPU can recover from
    /// ([`recoverable_on_cpu`]) is replaced by the CPU, now or in a later call.
    pub fn new(target: &PointCloud, opts: &RegistrationOptions) -> Result<Self, Error> {
        in_pool(opts.threads, || {
            let mut target = target.clone();
            let preprocess = prepare_target(&mut target, opts.metric)?;
            let backend = make_backend(opts.backend, opts.threads)?;
            let may_fall_back = opts.backend == BackendChoice::Auto;
            Self::build(backend, target, opts, preprocess, may_fall_back)
        })?
    }

    /// [`PreparedTarget::new`] on a backend the caller made (an application's own GPU
    /// device, say). The target must already carry what the metric needs ([`prepare_target`]);
    /// no fallback to the CPU is tried.
    pub fn with_backend(
        backend: Box<dyn Backend>,
        target: &PointCloud,
        opts: &RegistrationOptions,
    ) -> Result<Self, Error> {
        // A caller's backend is kept whatever happens.
        in_pool(opts.threads, || {
            Self::build(backend, target.clone(), opts, 0.0, false)
        })?
    }

    fn build(
        backend: Box<dyn Backend>,
        target: PointCloud,
        opts: &RegistrationOptions,
        preprocess: f64,
        may_fall_back: bool,
    ) -> Result<Self, Error> {
        let mut opts = opts.clone();
        opts.initial = Isometry3::identity();
        let setup = setup_target(&target, &opts)?;
        let mut prepared = Self {
            target,
            opts,
            setup,
            backend,
            may_fall_back,
            fields: Vec::new(),
            stage_field: Vec::new(),
            timings: Timings {
                preprocess,
                ..Default::default()
            },
        };
        match prepared.build_fields() {
            Err(e) if prepared.can_fall_back(&e) => prepared.fall_back(&e)?,
            r => r?,
        }
        Ok(prepared)
    }

    /// Builds every stage's field on the current backend (the same fields, in the same order,
    /// as a registration builds).
    fn build_fields(&mut self) -> Result<(), Error> {
        let t = Instant::now();
        let (wanted, stage_field) = field_plan(&self.setup.plan(), self.opts.max_field_bytes);
        self.fields = self
            .backend
            .build_fields(self.setup.model.clone(), &wanted)?;
        self.stage_field = stage_field;
        self.timings.field = t.elapsed().as_secs_f64() * 1e3;
        Ok(())
    }

    fn can_fall_back(&self, e: &Error) -> bool {
        self.may_fall_back && self.backend.report().kind != "cpu" && recoverable_on_cpu(e)
    }

    /// Replaces a failed GPU by the CPU and rebuilds the fields there.
    fn fall_back(&mut self, e: &Error) -> Result<(), Error> {
        log::warn!("GPU failed ({e}); the prepared target moves to the CPU");
        self.backend = Box::new(
            crate::cpu::CpuBackend::new(self.opts.threads)?
                .with_fallback(format!("the GPU failed: {e}")),
        );
        self.build_fields()
    }

    /// The target as prepared (with the normals and curvatures the metric needs).
    pub fn target(&self) -> &PointCloud {
        &self.target
    }

    /// The options every registration uses.
    pub fn options(&self) -> &RegistrationOptions {
        &self.opts
    }

    /// What runs the registrations.
    pub fn backend(&self) -> BackendReport {
        self.backend.report()
    }

    /// Milliseconds the preparation took: `preprocess` (normals and curvatures) and `field`
    /// (every stage's field).
    pub fn timings(&self) -> &Timings {
        &self.timings
    }

    /// Bytes of the fields held.
    pub fn field_bytes(&self) -> usize {
        self.fields.iter().map(|f| f.memory_bytes()).sum()
    }

    /// Registers `source` from `initial` (`T_target_source`, world coordinates). The result's
    /// `timings.field` is 0 (the fields were built by [`PreparedTarget::new`]) and
    /// `timings.total` is this call's wall time.
    pub fn register(
        &mut self,
        source: &PointCloud,
        initial: &Isometry3<f64>,
    ) -> Result<Registration, Error> {
        let threads = self.opts.threads;
        in_pool(threads, || match self.register_here(source, initial) {
            Err(e) if self.can_fall_back(&e) => {
                self.fall_back(&e)?;
                self.register_here(source, initial)
            }
            r => r,
        })?
    }

    fn register_here(
        &mut self,
        source: &PointCloud,
        initial: &Isometry3<f64>,
    ) -> Result<Registration, Error> {
        let t = Instant::now();
        let mut opts = self.opts.clone();
        opts.initial = *initial;
        let su = self.source_setup(source, &opts)?;
        self.backend.set_data_with_subset(&su.data, su.coarse)?;
        let report = self.backend.report();
        let mut src = BuiltFields {
            backend: self.backend.as_mut(),
            fields: &self.fields,
            stage_field: &self.stage_field,
            stage: 0,
        };
        let mut o = run_schedule(&su, &opts, Timings::default(), &mut src)?;
        o.timings.total = t.elapsed().as_secs_f64() * 1e3;
        Ok(su.finish(o, &opts, report))
    }

    fn source_setup(
        &self,
        source: &PointCloud,
        opts: &RegistrationOptions,
    ) -> Result<Setup, Error> {
        check_cloud(source, "source")?;
        let (sorted, _) = crate::preprocess::spatial_sort(source);
        self.setup.with_source(source, &sorted, opts)
    }

    /// Scores every pose of `poses` (`T_target_source`, world coordinates) of `source` by the
    /// last stage's truncated cost ([`PoseScore`]), all in one batched call
    /// ([`Backend::linearize_batch`]: one dispatch on the GPU). Use it to rank hypotheses from
    /// elsewhere on the registration's own scale; the scores come back in the order of `poses`.
    pub fn score(
        &mut self,
        source: &PointCloud,
        poses: &[Isometry3<f64>],
    ) -> Result<Vec<PoseScore>, Error> {
        for p in poses {
            check_pose(p, "pose to score")?;
        }
        let threads = self.opts.threads;
        in_pool(threads, || match self.score_here(source, poses) {
            Err(e) if self.can_fall_back(&e) => {
                self.fall_back(&e)?;
                self.score_here(source, poses)
            }
            r => r,
        })?
    }

    fn score_here(
        &mut self,
        source: &PointCloud,
        poses: &[Isometry3<f64>],
    ) -> Result<Vec<PoseScore>, Error> {
        let su = self.source_setup(source, &self.opts)?;
        let last = su.stages.len() - 1;
        let dmax = su.stages[last] as f32;
        let n = su.data.len();
        self.backend.set_data(&su.data)?;
        let params: Vec<LinearizeParams> = poses
            .iter()
            .map(|t| {
                let field_pose = su.field_pose(t);
                LinearizeParams::new(
                    &field_pose,
                    dmax,
                    self.opts.metric,
                    RobustKernel::None,
                    1.0,
                    n as u32,
                )
            })
            .collect();
        let field = &self.fields[self.stage_field[last]];
        let systems = self.backend.linearize_batch(field, &params)?;
        let outlier = robust_weight_cost(RobustKernel::None, dmax, 1.0).1 as f64;
        Ok(systems
            .iter()
            .map(|s: &LinearSystem| PoseScore {
                cost: s.cost + (n as u64).saturating_sub(s.inliers) as f64 * outlier,
                inliers: s.inliers,
                fitness: s.inliers as f64 / n as f64,
            })
            .collect())
    }
}

/// The stage source of a prepared target: the fields already built, one per stage.
struct BuiltFields<'a> {
    backend: &'a mut dyn Backend,
    fields: &'a [SquaredDistanceField],
    stage_field: &'a [usize],
    /// Stages begun so far (the current one is `stage - 1`).
    stage: usize,
}

impl BuiltFields<'_> {
    fn field(&self) -> &SquaredDistanceField {
        &self.fields[self.stage_field[self.stage.saturating_sub(1)]]
    }
}

impl StageSource for BuiltFields<'_> {
    fn begin_stage(&mut self, _: f64, _: f64, _: &mut Timings) -> Result<usize, Error> {
        // `run_schedule` begins the stages in order, so counting them picks the field.
        self.stage += 1;
        Ok(self.field().memory_bytes())
    }
    fn linearize(&mut self, p: &LinearizeParams) -> Result<LinearSystem, Error> {
        let field = &self.fields[self.stage_field[self.stage.saturating_sub(1)]];
        self.backend.linearize(field, p)
    }
    fn residual_norms(&mut self, p: &LinearizeParams) -> Result<Vec<f32>, Error> {
        let field = &self.fields[self.stage_field[self.stage.saturating_sub(1)]];
        self.backend.residual_norms(field, p)
    }
}
