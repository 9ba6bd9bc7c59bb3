//! The stage loop: damped Gauss–Newton per stage, run over the schedule on a [`StageSource`].

use super::*;

/// Where a stage's normal equations come from: the field on a backend, or (classic ICP) a
/// k-d tree.
pub(crate) trait StageSource {
    /// Prepares the stage with this maximum distance and cell size; returns the bytes it holds.
    fn begin_stage(
        &mut self,
        max_distance: f64,
        cell: f64,
        timings: &mut Timings,
    ) -> Result<usize, Error>;
    /// Called once before the first stage with every stage's (maximum distance, cell), so that
    /// a source can prepare them all at once; the default does nothing.
    fn prepare(&mut self, _stages: &[(f64, f64)], _timings: &mut Timings) -> Result<(), Error> {
        Ok(())
    }
    /// Normal equations at the pose in `p`, over the first `p.n_points` data points (all, or
    /// the coarse subset [`Setup::coarse`]).
    fn linearize(&mut self, p: &LinearizeParams) -> Result<LinearSystem, Error>;
    /// Residual norms at the pose in `p` (negative: no correspondence).
    fn residual_norms(&mut self, p: &LinearizeParams) -> Result<Vec<f32>, Error>;
}

/// Runs the coarse-to-fine schedule on `src`.
pub(crate) fn run_schedule(
    su: &Setup,
    opts: &RegistrationOptions,
    mut timings: Timings,
    src: &mut dyn StageSource,
) -> Result<Outcome, Error> {
    let mut pose = su.pose;
    let mut history = Vec::new();
    let mut reports = Vec::new();
    let mut last: Option<LinearSystem> = None;
    let mut hit_cap = false;
    let mut reason = StopReason::NoCorrespondences;
    let mut points = su.data.len();
    src.prepare(&stage_plan(su), &mut timings)?;
    for (si, &dmax) in su.stages.iter().enumerate() {
        let is_last = si + 1 == su.stages.len();
        let n = su.stage_points(si) as u64;
        let cell = su.stage_cell(si);
        let bytes = src.begin_stage(dmax, cell, &mut timings)?;
        let t_reg = Instant::now();
        let scale = match (opts.kernel, opts.kernel_scale) {
            (RobustKernel::None, _) => 1.0,
            (_, Some(s)) => s,
            _ => {
                let p = LinearizeParams::new(
                    &pose,
                    dmax as f32,
                    opts.metric,
                    crate::metric::RobustKernel::None,
                    1.0,
                    n as u32,
                );
                mad_scale(&src.residual_norms(&p)?).unwrap_or(dmax / 3.0)
            }
        } as f32;
        let params = |t: &Isometry3<f64>| {
            LinearizeParams::new(t, dmax as f32, opts.metric, opts.kernel, scale, n as u32)
        };
        let outlier_cost = robust_weight_cost(opts.kernel, dmax as f32, scale).1 as f64;
        let tol = stage_tolerance(opts, su.extent, dmax, is_last);
        let mut lin = |t: &Isometry3<f64>| src.linearize(&params(t));
        let (r, sys, iters) = run_stage(
            &mut lin,
            &mut pose,
            si,
            n,
            outlier_cost,
            tol,
            opts,
            &mut history,
        )?;
        reason = r;
        hit_cap |= reason == StopReason::IterationCap;
        timings.register += t_reg.elapsed().as_secs_f64() * 1e3;
        reports.push(StageReport {
            max_distance: dmax,
            cell,
            field_bytes: bytes,
            iterations: iters,
            reason,
        });
        if let (Some(OnStage(f)), Some(report)) = (&opts.on_stage, reports.last()) {
            f(&StageProgress {
                index: si,
                count: su.stages.len(),
                report,
            });
        }
        last = Some(sys);
        points = n as usize;
        if reason == StopReason::NoCorrespondences {
            break;
        }
    }
    let sys = last.ok_or_else(|| Error::InvalidInput("empty schedule".into()))?;
    Ok(Outcome {
        pose,
        sys,
        reason,
        hit_cap,
        history,
        stages: reports,
        timings,
        points,
    })
}

/// The field method: one field per stage, built and evaluated by a backend. Fields are kept and
/// reused when a later stage asks for the same cell and no wider band.
struct FieldSource<'a> {
    backend: &'a mut dyn Backend,
    model: Arc<Model>,
    max_bytes: u64,
    fields: Vec<SquaredDistanceField>,
    current: usize,
}

impl StageSource for FieldSource<'_> {
    /// Builds every field the schedule needs in one call (one per distinct cell, with the
    /// widest band asked for it): the CPU backend then builds them side by side. (If a stage
    /// stops the registration early, a later stage's field was built for nothing.)
    fn prepare(&mut self, stages: &[(f64, f64)], timings: &mut Timings) -> Result<(), Error> {
        let t = Instant::now();
        let (wanted, _) = field_plan(stages, self.max_bytes);
        let built = self.backend.build_fields(self.model.clone(), &wanted)?;
        self.fields.extend(built);
        timings.field += t.elapsed().as_secs_f64() * 1e3;
        Ok(())
    }

    fn begin_stage(&mut self, dmax: f64, cell: f64, timings: &mut Timings) -> Result<usize, Error> {
        let t = Instant::now();
        let fopts = FieldOptions {
            cell: cell as f32,
            band: dmax as f32,
            max_bytes: self.max_bytes,
        };
        self.current = match self
            .fields
            .iter()
            .position(|f| f.grid.cell == fopts.cell && f.grid.band() >= fopts.band)
        {
            Some(i) => i,
            None => {
                self.fields
                    .push(self.backend.build_field(self.model.clone(), &fopts)?);
                self.fields.len() - 1
            }
        };
        let ms = t.elapsed().as_secs_f64() * 1e3;
        timings.field += ms;
        let f = &self.fields[self.current];
        log::debug!(
            "stage field: cell {cell:.4}, band {dmax:.4}, {} bricks, {} bytes, {ms:.1} ms",
            f.allocated_bricks(),
            f.memory_bytes()
        );
        Ok(f.memory_bytes())
    }
    fn linearize(&mut self, p: &LinearizeParams) -> Result<LinearSystem, Error> {
        self.backend.linearize(&self.fields[self.current], p)
    }
    fn residual_norms(&mut self, p: &LinearizeParams) -> Result<Vec<f32>, Error> {
        self.backend.residual_norms(&self.fields[self.current], p)
    }
}

/// Registers `source` to `target` with `backend`. The target must already carry what the metric
/// needs (normals for plane, normals and curvatures for quadric):
/// [`prepare_target`] adds them, as [`register`] does. A backend made once (say
/// `CpuBackend::new(None)` or a `GpuBackend` over an application's device) serves any number
/// of calls.
pub fn register_with(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    in_pool(opts.threads, || {
        register_with_here(backend, source, target, opts)
    })?
}

/// [`register_with`] on the calling thread's current pool.
fn register_with_here(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    let t_start = Instant::now();
    let su = setup(source, target, opts)?;
    backend.set_data_with_subset(&su.data, su.coarse)?;
    let report = backend.report();
    let mut src = FieldSource {
        backend,
        model: su.model.clone(),
        max_bytes: opts.max_field_bytes,
        fields: Vec::new(),
        current: 0,
    };
    let mut o = run_schedule(&su, opts, Timings::default(), &mut src)?;
    o.timings.total = t_start.elapsed().as_secs_f64() * 1e3;
    Ok(su.finish(o, opts, report))
}

/// Runs one stage of damped Gauss–Newton from `pose` with `linearize` evaluating the normal
/// equations at a pose; shared by the field registration and classic ICP. Each step is accepted
/// only if the truncated cost `Σ ρ(e) + (n − inliers) ρ(d_max)` does not increase. Returns why
/// it stopped, the normal equations at the final pose and the iterations run.
pub(crate) fn run_stage(
    linearize: &mut dyn FnMut(&Isometry3<f64>) -> Result<LinearSystem, Error>,
    pose: &mut Isometry3<f64>,
    stage: usize,
    n: u64,
    outlier_cost: f64,
    tol: (f64, f64),
    opts: &RegistrationOptions,
    history: &mut Vec<IterationRecord>,
) -> Result<(StopReason, LinearSystem, usize), Error> {
    let mut run = StageRun::new(
        *pose,
        linearize(pose)?,
        StageRules {
            stage,
            n,
            outlier_cost,
            tol,
        },
    );
    while let Some(candidate) = run.propose(opts) {
        let next = linearize(&candidate)?;
        run.update(next, opts, history);
    }
    *pose = run.pose;
    Ok((
        run.reason.unwrap_or(StopReason::IterationCap),
        run.sys,
        run.iters,
    ))
}

/// What a stage's steps are judged by.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StageRules {
    pub stage: usize,
    pub n: u64,
    pub outlier_cost: f64,
    pub tol: (f64, f64),
}

/// One stage of damped Gauss–Newton as a state machine: `propose` the next pose to evaluate,
/// `update` with its normal equations. [`run_stage`] drives one; the batched funnel drives many
/// in lockstep, evaluating all proposals in one `linearize_batch` call.
pub(crate) struct StageRun {
    pub pose: Isometry3<f64>,
    pub sys: LinearSystem,
    pub iters: usize,
    pub reason: Option<StopReason>,
    rules: StageRules,
    lambda: f64,
    small_changes: usize,
    rejections: usize,
    pending: Option<(Isometry3<f64>, f64, f64)>,
}

impl StageRun {
    pub fn new(pose: Isometry3<f64>, sys: LinearSystem, rules: StageRules) -> Self {
        Self {
            pose,
            sys,
            iters: 0,
            reason: None,
            rules,
            lambda: 1e-6,
            small_changes: 0,
            rejections: 0,
            pending: None,
        }
    }

    fn truncated(&self, s: &LinearSystem) -> f64 {
        s.cost + self.rules.n.saturating_sub(s.inliers) as f64 * self.rules.outlier_cost
    }

    /// The next pose to evaluate, or `None` once the stage has stopped.
    pub fn propose(&mut self, opts: &RegistrationOptions) -> Option<Isometry3<f64>> {
        if self.reason.is_some() {
            return None;
        }
        if self.iters >= opts.max_iterations {
            self.reason = Some(StopReason::IterationCap);
            return None;
        }
        if self.sys.inliers < 6 {
            self.reason = Some(StopReason::NoCorrespondences);
            return None;
        }
        self.iters += 1;
        let delta = solve_step(&self.sys, &opts.mask, self.lambda);
        let step = se3::exp(&delta);
        let (rot, tr) = se3::magnitude(&step);
        let candidate = step * self.pose;
        self.pending = Some((candidate, rot, tr));
        Some(candidate)
    }

    /// Judges the proposed pose by its normal equations `next`.
    pub fn update(
        &mut self,
        next: LinearSystem,
        opts: &RegistrationOptions,
        history: &mut Vec<IterationRecord>,
    ) {
        let Some((candidate, rot, tr)) = self.pending.take() else {
            return;
        };
        let settled = rot < self.rules.tol.0 && tr < self.rules.tol.1;
        let (c0, c1) = (self.truncated(&self.sys), self.truncated(&next));
        let accepted = c1 <= c0 && next.inliers >= 6;
        history.push(IterationRecord {
            stage: self.rules.stage,
            cost: c0,
            inliers: self.sys.inliers,
            rotation_step: rot,
            translation_step: tr,
            lambda: self.lambda,
            accepted,
        });
        if accepted {
            self.pose = candidate;
            self.sys = next;
            self.lambda = (self.lambda * 0.3).max(1e-9);
            self.rejections = 0;
            self.small_changes = if c0 - c1 <= opts.cost_tolerance * c0 {
                self.small_changes + 1
            } else {
                0
            };
            if self.small_changes >= 3 {
                self.reason = Some(StopReason::SmallCostChange);
                return;
            }
        } else {
            // A rejected step is retried shorter: with Marquardt's scaling λ = 1 halves it along
            // every direction. (Growing a near-zero λ tenfold would propose the same pose
            // again: the previous rule spent three evaluations per stage on one rejected pose.)
            self.lambda = (self.lambda * 10.0).max(1.0);
            self.rejections += 1;
        }
        // A step within ten times the tolerance that fails is correspondence noise, not a
        // basin still to descend: retrying it shorter only spends evaluations.
        let near = rot < 10.0 * self.rules.tol.0 && tr < 10.0 * self.rules.tol.1;
        if settled {
            self.reason = Some(StopReason::SmallStep);
        } else if !accepted && (near || self.rejections >= 2) {
            // Nearest-point correspondences under a hard radius can alternate between two sets:
            // the cost then stops decreasing. Stop on the best pose once the full and the halved
            // step both fail.
            self.reason = Some(StopReason::NoDecrease);
        }
    }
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
