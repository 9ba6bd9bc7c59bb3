//! [`Setup`]: what every registration loop derives once from the inputs and options.

use super::*;

fn translation(v: DVec3) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(v.x, v.y, v.z), Default::default())
}

/// What every registration loop needs, derived once from the inputs and options. (Cloned per
/// start by the funnel and the global search, which run many loops on one setup.)
#[derive(Clone)]
pub(crate) struct Setup {
    /// The target packed for the stages.
    pub model: Arc<Model>,
    /// Target bounding-box diagonal.
    pub extent: f64,
    /// Cell size of the finest field.
    pub fine_cell: f64,
    /// Maximum correspondence distance per stage, coarse to fine.
    pub stages: Vec<f64>,
    /// Source points in the data frame, in two runs each in Z-order: first the coarse stages'
    /// subset (every `stride`-th point of the Z-order), then the others.
    pub data: Vec<Vec3>,
    /// How many leading points of `data` the coarse stages linearize.
    pub coarse: usize,
    world_of_field: Isometry3<f64>,
    world_of_data: Isometry3<f64>,
    /// Initial pose, field frame ← data frame.
    pub pose: Isometry3<f64>,
}

/// The target's half of a [`Setup`]: what depends only on the target and the options (the
/// packed model, the schedule, the field frame), so that a [`crate::PreparedTarget`] derives it
/// once for any number of sources.
#[derive(Clone)]
pub(crate) struct TargetSetup {
    pub model: Arc<Model>,
    pub extent: f64,
    pub fine_cell: f64,
    pub stages: Vec<f64>,
    pub world_of_field: Isometry3<f64>,
}

/// Validates the inputs and options and derives the schedule and frames.
pub(crate) fn setup(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Setup, Error> {
    check_cloud(source, "source")?;
    // The model's packing and the source's Z-order sort are independent; each has serial
    // parts (the key sorts), so running them side by side keeps a second thread busy.
    let (ts, (sorted, _)) = rayon::join(
        || setup_target(target, opts),
        || crate::preprocess::spatial_sort(source),
    );
    ts?.with_source(source, &sorted, opts)
}

/// Validates the target and the options that do not concern the source, packs the model and
/// derives the schedule.
pub(crate) fn setup_target(
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<TargetSetup, Error> {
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
    if let Some(problem) = frame_problem(target, opts.metric) {
        return Err(Error::InvalidInput(format!(
            "{problem}; the {} metric needs finite, non-zero normals{} (drop those points \
             or re-estimate them, as `register` and `prepare_target` do)",
            opts.metric,
            if opts.metric == Metric::Quadric {
                " and curvature frames"
            } else {
                ""
            }
        )));
    }
    for (name, v) in [
        ("max distance", opts.max_distance),
        ("initial max distance", opts.initial_max_distance),
        ("cell", opts.cell),
        ("kernel scale", opts.kernel_scale),
    ] {
        if let Some(v) = v {
            // The field and the kernels square these in f32: the square must be a finite,
            // normal f32 too, or the truncated cost turns infinite (0 · ∞ = NaN when every
            // point is matched) and the robust kernels' costs NaN.
            let f = v as f32;
            if !(f > 0.0 && f.is_finite() && (f * f).is_normal() && (f * f).is_finite()) {
                let got = if (1e-6..1e15).contains(&v.abs()) {
                    v.to_string()
                } else {
                    format!("{v:e}")
                };
                return Err(Error::InvalidInput(format!(
                    "{name} must be positive and finite, between {:.1e} and {:.1e} (its square \
                     is an f32), got {got}",
                    f32::MIN_POSITIVE.sqrt(),
                    f32::MAX.sqrt()
                )));
            }
        }
    }
    for (name, v) in [
        ("rotation tolerance", opts.rotation_tolerance),
        ("translation tolerance", opts.translation_tolerance),
        ("cost tolerance", opts.cost_tolerance),
    ] {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "{name} must be finite and not negative, got {v}"
            )));
        }
    }
    if opts.mask.0.iter().all(|free| !free) {
        return Err(Error::InvalidInput(
            "the degree-of-freedom mask frees no parameter: nothing to estimate".into(),
        ));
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
    // The grid's cells derive from the extent and spacing in f32: a cloud too small for them
    // (a scan in the wrong unit, say) gets this message rather than one about a cell size the
    // caller never gave.
    if !(extent as f32 * 1e-3 > f32::MIN_POSITIVE * 1e6) {
        return Err(Error::InvalidInput(format!(
            "the target cloud spans {extent:e} units, too small a region for the field's grid \
             (were the coordinates written in another unit?)"
        )));
    }
    let spacing = model
        .spacing()
        .filter(|s| *s > 0.0)
        .unwrap_or(extent as f32 * 1e-3) as f64;
    let last = opts.max_distance.unwrap_or(3.0 * spacing);
    let first = opts
        .initial_max_distance
        .unwrap_or((0.1 * extent).min(30.0 * spacing).max(last));
    Ok(TargetSetup {
        world_of_field: translation(target.origin() + model.center.as_dvec3()),
        model,
        extent,
        // Twice the median spacing, but no finer than a thousandth of the extent: a LiDAR sweep's
        // median spacing comes from the dense ground near the sensor, and a grid at that pitch
        // over 70 m costs more to build than the whole registration (the descent to the nearest
        // sample makes the foot points exact whatever the cell).
        fine_cell: opts.cell.unwrap_or((2.0 * spacing).max(extent / 1000.0)),
        stages: schedule(first, last, opts.stage_ratio),
    })
}

impl TargetSetup {
    /// The whole [`Setup`] for `source`, whose points `sorted` holds in Z-order
    /// ([`crate::preprocess::spatial_sort`]) and which [`check_cloud`] has accepted; validates
    /// the options that concern the source (initial pose, coarse stride).
    pub(crate) fn with_source(
        &self,
        source: &PointCloud,
        sorted: &PointCloud,
        opts: &RegistrationOptions,
    ) -> Result<Setup, Error> {
        check_pose(&opts.initial, "initial pose")?;
        if opts.coarse_stride == Some(0) {
            return Err(Error::InvalidInput(
                "coarse stride must be at least 1, got 0".into(),
            ));
        }
        if let Some(stride) = opts.coarse_stride {
            let n = source.len();
            let most = (n / COARSE_MIN_POINTS_GIVEN).max(1);
            if stride > most {
                return Err(Error::InvalidInput(format!(
                    "coarse stride {stride} leaves {} of the {n} source points to the coarse \
                     stages; at most {most} (the coarse stages need at least \
                     {COARSE_MIN_POINTS_GIVEN} points, or all of them)",
                    n.div_ceil(stride)
                )));
            }
        }
        // Data frame: source working coordinates minus the source centroid, in Z-order so
        // that consecutive points look up neighbouring cells (the sums do not depend on the
        // order).
        let cs = source.centroid().unwrap_or(Vec3::ZERO);
        let stride = opts
            .coarse_stride
            .unwrap_or_else(|| auto_coarse_stride(sorted.len()));
        let (data, coarse) = coarse_first(sorted.positions(), cs, stride);
        let world_of_data = translation(source.origin() + cs.as_dvec3());
        let pose = self.world_of_field.inverse() * opts.initial * world_of_data;
        Ok(Setup {
            model: self.model.clone(),
            extent: self.extent,
            fine_cell: self.fine_cell,
            stages: self.stages.clone(),
            data,
            coarse,
            world_of_field: self.world_of_field,
            world_of_data,
            pose,
        })
    }

    /// The stages as (maximum distance, cell) pairs, as [`stage_plan`] gives them for a
    /// [`Setup`] made from this.
    pub(crate) fn plan(&self) -> Vec<(f64, f64)> {
        (0..self.stages.len())
            .map(|si| {
                (
                    self.stages[si],
                    stage_cell(&self.stages, self.fine_cell, si),
                )
            })
            .collect()
    }
}

/// `pts − c` reordered as every `stride`-th point (the coarse subset, a strided sample of the
/// Z-order, so it spreads over the whole cloud), then the others, each run in its original
/// order; and the subset's size.
pub(crate) fn coarse_first(pts: &[Vec3], c: Vec3, stride: usize) -> (Vec<Vec3>, usize) {
    let stride = stride.max(1);
    let mut out: Vec<Vec3> = pts.iter().step_by(stride).map(|p| *p - c).collect();
    let coarse = out.len();
    out.reserve(pts.len() - coarse);
    for chunk in pts.chunks(stride) {
        out.extend(chunk[1..].iter().map(|p| *p - c));
    }
    (out, coarse)
}

/// What the stages produced, turned into a [`Registration`].
pub(crate) struct Outcome {
    pub pose: Isometry3<f64>,
    pub sys: LinearSystem,
    pub reason: StopReason,
    pub hit_cap: bool,
    pub history: Vec<IterationRecord>,
    pub stages: Vec<StageReport>,
    pub timings: Timings,
    /// Data points behind `sys` (the last stage run's).
    pub points: usize,
}

impl Setup {
    /// How many leading data points stage `si` linearizes: the coarse subset, all in the last.
    pub(crate) fn stage_points(&self, si: usize) -> usize {
        if si + 1 == self.stages.len() {
            self.data.len()
        } else {
            self.coarse
        }
    }

    /// Cell size of stage `si`'s field. All coarse stages share one field: cells of a third of
    /// the first stage's distance (a band of 3 cells), reused with a shorter maximum distance by
    /// the later coarse stages (the descent from a cell's sample to the nearest one does the
    /// rest). The last stage gets the fine cell, whatever its band, so that a tiny cell asked for
    /// is honoured (or refused as too large).
    pub(crate) fn stage_cell(&self, si: usize) -> f64 {
        stage_cell(&self.stages, self.fine_cell, si)
    }

    /// The field-frame pose (field ← data) of the world pose `t` (`T_target_source`).
    pub(crate) fn field_pose(&self, t: &Isometry3<f64>) -> Isometry3<f64> {
        self.world_of_field.inverse() * t * self.world_of_data
    }

    /// The result, in world coordinates.
    pub(crate) fn finish(
        &self,
        o: Outcome,
        opts: &RegistrationOptions,
        backend: BackendReport,
    ) -> Registration {
        let n = o.points.max(1) as f64;
        let sys = o.sys;
        Registration {
            transform: self.world_of_field * o.pose * self.world_of_data.inverse(),
            converged: o.reason.converged() && sys.inliers >= 6,
            reason: o.reason,
            iterations: o.history.len(),
            hit_iteration_cap: o.hit_cap,
            history: o.history,
            stages: o.stages,
            fitness: sys.inliers as f64 / n,
            rmse: if sys.inliers > 0 {
                (sys.sq_dist / sys.inliers as f64).sqrt()
            } else {
                0.0
            },
            information: sys.h,
            field_center: self.world_of_field.translation.vector.into(),
            degeneracy: degeneracy(&sys.h, &opts.mask, self.extent, 1e6),
            timings: o.timings,
            backend,
            metric: opts.metric,
        }
    }
}

/// [`Setup::stage_cell`] for a schedule `stages` whose finest cell is `fine_cell`.
fn stage_cell(stages: &[f64], fine_cell: f64, si: usize) -> f64 {
    if si + 1 == stages.len() {
        fine_cell
    } else {
        fine_cell.max(stages[0] / 3.0)
    }
}
