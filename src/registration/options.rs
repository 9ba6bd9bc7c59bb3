//! [`RegistrationOptions`] and its progress callback.

use super::*;

/// Options of a registration. `Default` derives everything from the data.
///
/// `#[non_exhaustive]`, so that options can be added without breaking callers: outside d2reg
/// start from `RegistrationOptions::default()` and either chain the setters, one per field,
/// ```
/// use d2reg::{BackendChoice, Metric, RegistrationOptions};
/// let opts = RegistrationOptions::default()
///     .metric(Metric::Plane)
///     .backend(BackendChoice::Cpu)
///     .max_distance(0.05);
/// assert_eq!(opts.max_distance, Some(0.05));
/// ```
/// or assign the public fields of a mutable value (`opts.threads = Some(2)`). The setters of
/// the `Option` fields take the value or `None` (`.max_distance(0.05)`, `.cell(None)`).
#[derive(Clone, Debug)]
#[non_exhaustive]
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
    /// bounding-box diagonal or 30 point spacings, whichever is smaller (at least the last
    /// stage's).
    pub initial_max_distance: Option<f64>,
    /// Ratio between successive stages' distances (> 1).
    pub stage_ratio: f64,
    /// Cell size of the finest field; `None`: twice the target's point spacing, or a thousandth
    /// of its extent if that is larger. (The cell only picks where the descent to the nearest
    /// sample starts, so it need not be finer.)
    pub cell: Option<f64>,
    /// Iteration cap per stage.
    pub max_iterations: usize,
    /// Stop when the rotation step is below this (radians) ... Default 1e-4 rad (0.006°), 17
    /// times finer than small_gicp's 0.1°: on the LiDAR pair of the benchmarks the fine stage's
    /// last two iterations under 1e-5 moved the pose by less than 1e-4 rad each, against a
    /// rotation error of 0.14° from the reference; stopping at 1e-4 changed no start's error by
    /// more than 0.002° and saved up to 4 of its 12 to 38 iterations (2 on the median start).
    pub rotation_tolerance: f64,
    /// ... and the translation step below this times the target's extent.
    pub translation_tolerance: f64,
    /// Or when the relative decrease of the cost stays below this for 3 accepted steps. (A stage
    /// also stops, on its best pose, after 3 consecutive steps that did not decrease the cost.)
    pub cost_tolerance: f64,
    /// Degrees of freedom to estimate.
    pub mask: DofMask,
    /// Largest field (bytes) to build.
    pub max_field_bytes: u64,
    /// Backend for [`register`] and [`register_prepared`] (not used by [`register_with`]).
    pub backend: BackendChoice,
    /// Threads for all of the registration's parallel work (`None`: the caller's current rayon
    /// pool, which is rayon's global pool of one thread per core unless the caller runs inside
    /// another pool). With `Some(n)`, [`register`], [`register_prepared`], [`register_with`],
    /// [`prepare_target_with`], [`crate::icp::register_icp`] and
    /// [`crate::global::register_global`] run every parallel section (the target's normals,
    /// curvatures and neighbour graph, the model's packing, the spatial sort, the field builds,
    /// the iterations, the global search's features and candidates) inside one rayon pool of `n`
    /// threads ([`crate::cpu::backend::thread_pool`], kept per thread count), so at most `n`
    /// threads work for the call. The CPU backend that [`register`] and [`register_prepared`]
    /// make uses the same pool; a backend passed to [`register_with`] keeps the threads it was
    /// made with. `Some(0)` is an error.
    pub threads: Option<usize>,
    /// The coarse stages linearize every `coarse_stride`-th source point in Z-order, the last
    /// stage all of them. `None`: [`auto_coarse_stride`] (1 to 4 by the source's size);
    /// `Some(1)`: every point in every stage.
    pub coarse_stride: Option<usize>,
    /// Called after each stage of the schedule, so that a caller can show progress (the CLI
    /// prints a line per stage on stderr). `None`: nothing is called. The registrations of
    /// [`crate::funnel::Prepared`] (many starts, in parallel) and of the global search's
    /// candidates do not call it; the global search's final refinement does.
    pub on_stage: Option<OnStage>,
}

/// What [`RegistrationOptions::on_stage`] is told after a stage ends.
#[derive(Clone, Copy, Debug)]
#[non_exhaustive]
pub struct StageProgress<'a> {
    /// The stage's index, 0 for the coarsest.
    pub index: usize,
    /// Stages in the schedule. Fewer calls arrive when a stage finds too few correspondences:
    /// the schedule ends there.
    pub count: usize,
    /// How the stage ran.
    pub report: &'a StageReport,
}

/// The callback type of [`OnStage`].
pub(super) type StageCallback = dyn Fn(&StageProgress) + Send + Sync;

/// A progress callback for [`RegistrationOptions::on_stage`], called on the thread that runs
/// the registration.
#[derive(Clone)]
pub struct OnStage(pub(super) std::sync::Arc<StageCallback>);

impl OnStage {
    /// Wraps `f`.
    pub fn new(f: impl Fn(&StageProgress) + Send + Sync + 'static) -> Self {
        Self(std::sync::Arc::new(f))
    }
}

impl std::fmt::Debug for OnStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("OnStage(..)")
    }
}

/// Fewest source points [`auto_coarse_stride`] leaves to a coarse stage.
pub const COARSE_MIN_POINTS: usize = 4096;

/// Fewest source points a coarse stride given by the caller may leave to the coarse stages (or
/// all of them, for smaller sources). Fewer would leave a coarse stage without correspondences,
/// which ends the schedule before the last stage, which sees every point, has run.
pub const COARSE_MIN_POINTS_GIVEN: usize = 256;

/// The default coarse stride for `n` source points: `n / 4096`, between 1 and 4.
///
/// Why: a coarse stage only has to bring the pose into the next stage's basin, and its field's
/// cells (a third of its distance, 0.75 m on the LiDAR pair) are several source spacings
/// wide: neighbouring points in Z-order land in the same cell and descend to nearly the same
/// foot points, so they add little to H but their full cost. On the LiDAR pair (16k source
/// points, so every 3rd) it cut the end-to-end time by about a seventh, 54.6 → 46.7 ms at one
/// thread, with the same result; a few thousand points still
/// determine the six degrees of freedom many times over, and the last stage, which fixes the
/// result's accuracy, always sees every point.
pub fn auto_coarse_stride(n: usize) -> usize {
    (n / COARSE_MIN_POINTS).clamp(1, 4)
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
            rotation_tolerance: 1e-4,
            translation_tolerance: 1e-5,
            cost_tolerance: 1e-7,
            mask: DofMask::ALL,
            max_field_bytes: 2 << 30,
            backend: BackendChoice::Auto,
            threads: None,
            coarse_stride: None,
            on_stage: None,
        }
    }
}

crate::options::setters!(RegistrationOptions {
    metric: Metric,
    kernel: RobustKernel,
    initial: Isometry3<f64>,
    stage_ratio: f64,
    max_iterations: usize,
    rotation_tolerance: f64,
    translation_tolerance: f64,
    cost_tolerance: f64,
    mask: DofMask,
    max_field_bytes: u64,
    backend: BackendChoice,
} optional {
    kernel_scale: f64,
    max_distance: f64,
    initial_max_distance: f64,
    cell: f64,
    threads: usize,
    coarse_stride: usize,
    on_stage: OnStage,
});

impl RegistrationOptions {
    /// Sets [`initial`](field@Self::initial) from a row-major 4x4 matrix (`[row][column]`),
    /// checked to be rigid to `1e-6` ([`se3::from_matrix`]).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] if the matrix is not rigid.
    pub fn initial_matrix(self, m: &[[f64; 4]; 4]) -> Result<Self, Error> {
        Ok(self.initial(se3::from_matrix(m, 1e-6)?))
    }

    /// Sets [`on_stage`](field@Self::on_stage) to call `f` after each stage.
    #[must_use]
    pub fn on_stage_fn(self, f: impl Fn(&StageProgress) + Send + Sync + 'static) -> Self {
        self.on_stage(OnStage::new(f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn setters_set_their_field_and_option_setters_take_a_value_or_none() {
        let opts = RegistrationOptions::default()
            .metric(Metric::Point)
            .kernel(RobustKernel::Huber)
            .cell(0.02)
            .threads(2)
            .max_iterations(7);
        assert_eq!(opts.metric, Metric::Point);
        assert_eq!(opts.kernel, RobustKernel::Huber);
        assert_eq!(
            (opts.cell, opts.threads, opts.max_iterations),
            (Some(0.02), Some(2), 7)
        );
        let cleared = opts.cell(None).threads(None);
        assert_eq!((cleared.cell, cleared.threads), (None, None));
        // The untouched fields keep their defaults.
        let d = RegistrationOptions::default();
        assert_eq!(cleared.stage_ratio, d.stage_ratio);
        assert_eq!(cleared.backend, d.backend);
    }

    #[test]
    fn an_initial_matrix_must_be_rigid() {
        let mut m = se3::to_matrix(&Isometry3::translation(1.0, 2.0, 3.0));
        let opts = RegistrationOptions::default().initial_matrix(&m).unwrap();
        assert_eq!(opts.initial.translation.vector.z, 3.0);
        m[0][0] = 2.0;
        let e = RegistrationOptions::default()
            .initial_matrix(&m)
            .unwrap_err();
        assert!(
            matches!(&e, Error::InvalidInput(s) if s.contains("orthonormal")),
            "{e}"
        );
    }
}
