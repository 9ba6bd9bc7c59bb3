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

use crate::backend::{make_backend, recoverable_on_cpu, Backend, BackendChoice, BackendReport};
use crate::cloud::PointCloud;
use crate::cpu::backend::in_pool;
use crate::error::Error;
use crate::field::{FieldOptions, Model, SquaredDistanceField};
use crate::metric::{robust_weight_cost, Metric, RobustKernel};
use crate::se3;
use crate::solver::{degeneracy, solve_step, Degeneracy, DofMask};
use crate::stage::{LinearSystem, LinearizeParams};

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
type StageCallback = dyn Fn(&StageProgress) + Send + Sync;

/// A progress callback for [`RegistrationOptions::on_stage`], called on the thread that runs
/// the registration.
#[derive(Clone)]
pub struct OnStage(std::sync::Arc<StageCallback>);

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
    /// The call's wall time: [`register_with`] from its start, plus the target's preparation
    /// in [`register`]; the backend's creation (a GPU context: tens to hundreds of
    /// milliseconds) is not in it.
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
    /// (left perturbation about [`Self::field_center`], world axes, `(ω, v)`);
    /// [`Self::information_about`] moves it to another point.
    #[serde(serialize_with = "ser_mat6")]
    pub information: Matrix6<f64>,
    /// World coordinates of the field frame's origin (the target's centroid), about which
    /// [`Self::information`] is expressed.
    pub field_center: [f64; 3],
    /// Eigen-analysis of `H`.
    pub degeneracy: Degeneracy,
    /// Timings (ms).
    pub timings: Timings,
    /// What ran it.
    pub backend: BackendReport,
    /// The metric used.
    pub metric: Metric,
}

impl Registration {
    /// [`Self::transform`] as a row-major 4x4 matrix (`[row][column]`, last row `0 0 0 1`),
    /// for callers that keep poses as plain arrays rather than nalgebra types.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        se3::to_matrix(&self.transform)
    }

    /// [`Self::information`] for left increments about the world point `center` (world axes),
    /// as a pose graph needs it in its own frame: `center = [0, 0, 0]` gives the increments of
    /// `T_target_source` itself, `T ← Exp(ξ) T`. Far from the data (georeferenced coordinates,
    /// say) the matrix couples rotation and translation strongly and is badly conditioned;
    /// the field frame's own matrix is the better one to invert there.
    pub fn information_about(&self, center: [f64; 3]) -> Matrix6<f64> {
        // An increment about `center` is ξ_field = Ad(T_field_c) ξ_c in the field frame, with
        // T_field_c the translation by (center − field_center) between the two origins.
        let d = nalgebra::Vector3::from(center) - nalgebra::Vector3::from(self.field_center);
        let a = se3::adjoint(&Isometry3::translation(d.x, d.y, d.z));
        a.transpose() * self.information * a
    }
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
            "the {role} cloud has {} point{}; registration needs at least 3",
            cloud.len(),
            if cloud.len() == 1 { "" } else { "s" }
        )));
    }
    // Point indices are u32 in the field, the k-d tree, the stages' point counts and on the
    // GPU (u32::MAX marks "none"): a larger cloud would be truncated silently.
    if cloud.len() >= u32::MAX as usize {
        return Err(Error::InvalidInput(format!(
            "the {role} cloud has {} points; at most {} are supported",
            cloud.len(),
            u32::MAX - 1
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

/// The normals (and, for the quadric metric, curvature frames) the target carries that
/// `metric` cannot use: a non-finite component, or a normal or principal direction of length
/// zero (PCL writes NaN normals for points with too few neighbours). Returns what they are
/// (`"normal"`, `"curvature frame"`) and their indices, ascending; `None` when every entry
/// `metric` reads is usable or none is present. Finite, non-zero directions of another length
/// are usable: [`Model::from_cloud`] normalises them.
///
/// Unchecked, such an entry turns H into NaN while the cost stays finite, and the stage stops
/// at once as "converged" at its starting pose.
pub(crate) fn unusable_frames(
    target: &PointCloud,
    metric: Metric,
) -> Option<(&'static str, Vec<usize>)> {
    if metric == Metric::Point {
        return None;
    }
    let normals = target.normals()?;
    let bad: Vec<usize> = (0..normals.len())
        .filter(|&i| !usable_direction(normals[i]))
        .collect();
    if !bad.is_empty() {
        return Some(("normal", bad));
    }
    if metric != Metric::Quadric {
        return None;
    }
    let frames = target.curvatures()?;
    let bad: Vec<usize> = (0..frames.len())
        .filter(|&i| {
            let c = &frames[i];
            !(c.k1.is_finite() && c.k2.is_finite() && usable_direction(Vec3::from(c.e1)))
        })
        .collect();
    (!bad.is_empty()).then_some(("curvature frame", bad))
}

/// Whether a normal or principal direction read from a file can be used: finite and not of
/// length zero (any other length is normalised when the model is packed). `d2reg info` counts
/// a file's normals by the same rule.
pub fn usable_direction(v: Vec3) -> bool {
    v.is_finite() && v.length_squared() > 1e-12
}

/// [`unusable_frames`] in words: the first such entry, its value, and how many there are.
pub(crate) fn frame_problem(target: &PointCloud, metric: Metric) -> Option<String> {
    let (what, bad) = unusable_frames(target, metric)?;
    Some(describe_frames(target, what, &bad))
}

fn describe_frames(target: &PointCloud, what: &str, bad: &[usize]) -> String {
    let i = bad[0];
    let value = if what == "normal" {
        target.normals().map(|n| format!("{:?}", n[i]))
    } else {
        target.curvatures().map(|c| format!("{:?}", c[i]))
    }
    .unwrap_or_default();
    format!(
        "target {what} {i} is {value} ({} of the target's {} {what}s are not finite or of \
         length zero)",
        bad.len(),
        target.len()
    )
}

/// A pose given by the caller (`what`: "initial pose", "truth"), refused when it holds a
/// non-finite entry or a translation beyond [`crate::io::MAX_COORD`]: the registration would
/// otherwise return a NaN transform as a result.
pub(crate) fn check_pose(pose: &Isometry3<f64>, what: &str) -> Result<(), Error> {
    if let Some(v) = pose.to_homogeneous().iter().find(|v| !v.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "the {what} holds a non-finite entry ({v})"
        )));
    }
    let t = pose.translation.vector.amax();
    if t > crate::io::MAX_COORD {
        return Err(Error::InvalidInput(format!(
            "the {what}'s translation ({t:e}) exceeds {:e}, the largest coordinate d2reg \
             accepts",
            crate::io::MAX_COORD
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

/// Validates the inputs and options and derives the schedule and frames.
pub(crate) fn setup(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Setup, Error> {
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
    check_pose(&opts.initial, "initial pose")?;
    if opts.coarse_stride == Some(0) {
        return Err(Error::InvalidInput(
            "coarse stride must be at least 1, got 0".into(),
        ));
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
    // The model's packing and the source's Z-order sort are independent; each has serial
    // parts (the key sorts), so running them side by side keeps a second thread busy.
    let (model, (sorted, _)) = rayon::join(
        || Model::from_cloud(target),
        || crate::preprocess::spatial_sort(source),
    );
    let model = Arc::new(model?);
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
    // Data frame: source working coordinates minus the source centroid, in Z-order so that
    // consecutive points look up neighbouring cells (the sums do not depend on the order).
    let cs = source.centroid().unwrap_or(Vec3::ZERO);
    let stride = opts
        .coarse_stride
        .unwrap_or_else(|| auto_coarse_stride(sorted.len()));
    let (data, coarse) = coarse_first(sorted.positions(), cs, stride);
    let world_of_field = translation(target.origin() + model.center.as_dvec3());
    let world_of_data = translation(source.origin() + cs.as_dvec3());
    let pose = world_of_field.inverse() * opts.initial * world_of_data;
    Ok(Setup {
        model,
        extent,
        // Twice the median spacing, but no finer than a thousandth of the extent: a LiDAR sweep's
        // median spacing comes from the dense ground near the sensor, and a grid at that pitch
        // over 70 m costs more to build than the whole registration (the descent to the nearest
        // sample makes the foot points exact whatever the cell).
        fine_cell: opts.cell.unwrap_or((2.0 * spacing).max(extent / 1000.0)),
        stages: schedule(first, last, opts.stage_ratio),
        data,
        coarse,
        world_of_field,
        world_of_data,
        pose,
    })
}

/// `pts − c` reordered as every `stride`-th point (the coarse subset, a strided sample of the
/// Z-order, so it spreads over the whole cloud), then the others, each run in its original
/// order; and the subset's size.
fn coarse_first(pts: &[Vec3], c: Vec3, stride: usize) -> (Vec<Vec3>, usize) {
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
        if si + 1 == self.stages.len() {
            self.fine_cell
        } else {
            self.fine_cell.max(self.stages[0] / 3.0)
        }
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

/// The fields a schedule of (maximum distance, cell) stages needs: one per distinct cell, with
/// the widest band any stage asks of it, and the index of each stage's field among them.
pub(crate) fn field_plan(stages: &[(f64, f64)], max_bytes: u64) -> (Vec<FieldOptions>, Vec<usize>) {
    let mut wanted: Vec<FieldOptions> = Vec::new();
    let mut stage_field = Vec::with_capacity(stages.len());
    for &(dmax, cell) in stages {
        let (cell, band) = (cell as f32, dmax as f32);
        let k = match wanted.iter().position(|o| o.cell == cell) {
            Some(k) => {
                wanted[k].band = wanted[k].band.max(band);
                k
            }
            None => {
                wanted.push(FieldOptions {
                    cell,
                    band,
                    max_bytes,
                });
                wanted.len() - 1
            }
        };
        stage_field.push(k);
    }
    (wanted, stage_field)
}

/// The stages of `su` as (maximum distance, cell) pairs.
pub(crate) fn stage_plan(su: &Setup) -> Vec<(f64, f64)> {
    (0..su.stages.len())
        .map(|si| (su.stages[si], su.stage_cell(si)))
        .collect()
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

/// Step sizes (rotation, translation) below which a stage has settled. Coarse stages only need
/// to hand the next stage a pose well inside its basin: 1% of their distance (and the rotation
/// that moves a point at the extent's radius that far). The last stage uses the options.
pub(crate) fn stage_tolerance(
    opts: &RegistrationOptions,
    extent: f64,
    dmax: f64,
    last: bool,
) -> (f64, f64) {
    let (r, t) = (opts.rotation_tolerance, opts.translation_tolerance * extent);
    if last {
        (r, t)
    } else {
        let t_stage = 0.01 * dmax;
        (r.max(t_stage / (0.5 * extent).max(1e-12)), t.max(t_stage))
    }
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

/// Estimates what `metric` needs on the target and is missing: normals (oriented toward the
/// cloud's recorded viewpoint when it has one; the quadric form does not depend on their sign)
/// and principal curvatures. Normals or curvature frames the target carries but `metric`
/// cannot use (NaN, zero length) are handled first, with a warning: up to a tenth of the
/// points, those points are removed from `target`; beyond, those entries are estimated anew
/// for every point. Returns the milliseconds spent.
///
/// Runs on the caller's current rayon pool (rayon's global pool unless the caller is inside
/// another); [`prepare_target_with`] runs it on a pool of [`RegistrationOptions::threads`].
pub fn prepare_target(target: &mut PointCloud, metric: Metric) -> Result<f64, Error> {
    use crate::preprocess::{estimate_curvatures, CurvatureOptions, NormalOptions, Orientation};
    let t = Instant::now();
    let normals = NormalOptions {
        orientation: if target.viewpoint().is_some() {
            Orientation::FileViewpoint
        } else {
            Orientation::None
        },
        ..Default::default()
    };
    // Unusable normals or frames in the input (NaN, zero): a few points that carry them are
    // left out, as PCL's removeNaNNormalsFromPointCloud does, which keeps the file's other
    // normals; past a tenth of the points they are all estimated anew, as if absent.
    let normals_only = if metric == Metric::Point {
        Metric::Point
    } else {
        Metric::Plane
    };
    for m in [normals_only, metric] {
        let Some((what, bad)) = unusable_frames(target, m) else {
            continue;
        };
        let problem = describe_frames(target, what, &bad);
        let n = target.len();
        if bad.len() * 10 <= n {
            log::warn!("{problem}: leaving those {} target points out", bad.len());
            let mut bad = bad.into_iter().peekable();
            let keep: Vec<usize> = (0..n)
                .filter(|&i| {
                    let drop = bad.peek() == Some(&i);
                    if drop {
                        bad.next();
                    }
                    !drop
                })
                .collect();
            *target = target.gather(&keep);
        } else {
            log::warn!("{problem}: estimating the target's {what}s from its points instead");
            if what == "normal" {
                target.set_normals(None)?;
            }
            target.set_curvatures(None)?;
        }
    }
    match metric {
        Metric::Point => {}
        // The passes keep their neighbour graph for the model `setup` packs next.
        Metric::Plane if target.normals().is_none() => {
            crate::preprocess::normals::estimate_normals_for_model(target, &normals)?;
        }
        Metric::Quadric if target.normals().is_none() => {
            crate::preprocess::curvature::estimate_normals_and_curvatures_for_model(
                target,
                &normals,
                &CurvatureOptions::default(),
            )?;
        }
        Metric::Quadric if target.curvatures().is_none() => {
            estimate_curvatures(target, &CurvatureOptions::default())?;
        }
        _ => {}
    }
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

/// [`prepare_target`] for `opts.metric`, on a pool of `opts.threads` threads (see
/// [`RegistrationOptions::threads`]).
pub fn prepare_target_with(
    target: &mut PointCloud,
    opts: &RegistrationOptions,
) -> Result<f64, Error> {
    in_pool(opts.threads, || prepare_target(target, opts.metric))?
}

/// Registers `source` to `target`, first estimating the target normals and curvatures the
/// metric needs, on the backend that `opts.backend` asks for (`Auto`: a GPU if one is present,
/// else the CPU). For full control build a backend and call [`register_with`].
///
/// # Example
/// ```
/// use d2reg::{register, se3, synthetic, BackendChoice, Metric, RegistrationOptions};
/// let target = synthetic::model(60);
/// let motion = se3::exp(&nalgebra::Vector6::new(0.05, 0.0, 0.02, 0.03, 0.0, 0.0));
/// let source = synthetic::scan(3000, -0.5, 0.0, &motion, 1);
/// let opts = RegistrationOptions::default().metric(Metric::Plane).backend(BackendChoice::Cpu);
/// let r = register(&source, &target, &opts)?;
/// let (rot, trans) = se3::distance(&r.transform, &motion.inverse());
/// assert!(r.converged && rot < 1e-3 && trans < 1e-3);
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    // One pool for the preparation and the registration: the bound holds for the whole call.
    in_pool(opts.threads, || {
        let mut target = target.clone();
        let pre = prepare_target(&mut target, opts.metric)?;
        let mut r = register_prepared(source, &target, opts)?;
        r.timings.preprocess += pre;
        r.timings.total += pre;
        Ok(r)
    })?
}

/// [`register`] for a target that already carries what the metric needs. Under
/// `BackendChoice::Auto`, a GPU that runs out of memory, is lost, or cannot hold the inputs
/// mid-registration is replaced by the CPU, which reruns the registration; the result says so
/// in `backend.fallback` ([`crate::backend::recoverable_on_cpu`]).
pub fn register_prepared(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    in_pool(opts.threads, || {
        register_prepared_here(source, target, opts)
    })?
}

/// [`register_prepared`] on the calling thread's current pool.
fn register_prepared_here(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    let mut backend = make_backend(opts.backend, opts.threads)?;
    match register_with(backend.as_mut(), source, target, opts) {
        Err(e) if opts.backend == BackendChoice::Auto && recoverable_on_cpu(&e) => {
            log::warn!("GPU registration failed ({e}); rerunning on the CPU");
            let mut cpu = crate::cpu::CpuBackend::new(opts.threads)?
                .with_fallback(format!("the GPU failed: {e}"));
            register_with(&mut cpu, source, target, opts)
        }
        r => r,
    }
}

/// How well a transform aligns two clouds, measured independently of the field
/// ([`evaluate`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    /// Share of source points whose nearest target point lies within the maximum distance.
    pub fitness: f64,
    /// RMS distance of those pairs (0 when there are none).
    pub rmse: f64,
    /// How many pairs lie within the maximum distance.
    pub inliers: usize,
}

/// Evaluates `transform` (`T_target_source`, world coordinates) as Open3D's
/// `evaluate_registration` does: every source point, moved by `transform`, is paired with its
/// nearest target point (exact, from a k-d tree, not the field's descent), and the pairs within
/// `max_distance` give the fitness and the RMSE. Use it to score a pose from elsewhere, or to
/// compare d2reg's result with another tool's on the same terms; [`correspondences`] gives the
/// pairs themselves.
///
/// # Errors
/// [`Error::InvalidInput`] for an empty cloud or a `max_distance` that is not positive and
/// finite.
///
/// # Example
/// ```
/// use d2reg::registration::evaluate;
/// let cloud = d2reg::PointCloud::from_world(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]).cloud;
/// let e = evaluate(&cloud, &cloud, &nalgebra::Isometry3::identity(), 0.1)?;
/// assert_eq!((e.fitness, e.rmse, e.inliers), (1.0, 0.0, 3));
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn evaluate(
    source: &PointCloud,
    target: &PointCloud,
    transform: &Isometry3<f64>,
    max_distance: f64,
) -> Result<Evaluation, Error> {
    let nearest = nearest_targets(source, target, transform, max_distance)?;
    // Sums in source order: the result does not depend on the thread count.
    let (inliers, sum) = nearest
        .iter()
        .flatten()
        .fold((0usize, 0.0f64), |(n, s), &(_, d2)| (n + 1, s + d2 as f64));
    Ok(Evaluation {
        fitness: inliers as f64 / source.len() as f64,
        rmse: if inliers > 0 {
            (sum / inliers as f64).sqrt()
        } else {
            0.0
        },
        inliers,
    })
}

/// A source point and its nearest target point ([`correspondences`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Correspondence {
    /// Index of the source point in the source cloud.
    pub source: usize,
    /// Index of its nearest target point in the target cloud.
    pub target: usize,
    /// Their distance, with the source point moved by the transform (world units).
    pub distance: f64,
}

/// The pairs that [`evaluate`] scores (Open3D's `correspondence_set`): for every source point
/// moved by `transform` (`T_target_source`) whose nearest target point lies within
/// `max_distance`, the two indices and their distance, in source order. Exact nearest
/// neighbours from a k-d tree (ties to the lower target index), independent of the field.
///
/// # Errors
/// As [`evaluate`].
///
/// # Example
/// ```
/// use d2reg::registration::correspondences;
/// let target = d2reg::PointCloud::from_world(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]).cloud;
/// let source = d2reg::PointCloud::from_world(&[[1.0, 0.05, 0.0], [5.0, 0.0, 0.0]]).cloud;
/// let c = correspondences(&source, &target, &nalgebra::Isometry3::identity(), 0.1)?;
/// assert_eq!(c.len(), 1);
/// assert_eq!((c[0].source, c[0].target), (0, 1));
/// assert!((c[0].distance - 0.05).abs() < 1e-6);
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn correspondences(
    source: &PointCloud,
    target: &PointCloud,
    transform: &Isometry3<f64>,
    max_distance: f64,
) -> Result<Vec<Correspondence>, Error> {
    let nearest = nearest_targets(source, target, transform, max_distance)?;
    Ok(nearest
        .into_iter()
        .enumerate()
        .filter_map(|(i, n)| {
            n.map(|(j, d2)| Correspondence {
                source: i,
                target: j,
                distance: (d2 as f64).sqrt(),
            })
        })
        .collect())
}

/// For every source point moved by `transform`, its nearest target point within
/// `max_distance` and their squared distance (what [`evaluate`] and [`correspondences`] read).
fn nearest_targets(
    source: &PointCloud,
    target: &PointCloud,
    transform: &Isometry3<f64>,
    max_distance: f64,
) -> Result<Vec<Option<(usize, f32)>>, Error> {
    use rayon::prelude::*;
    if source.is_empty() || target.is_empty() {
        return Err(Error::InvalidInput(
            "evaluating a pose needs a source and a target with points".into(),
        ));
    }
    let d2max = (max_distance * max_distance) as f32;
    if !(max_distance > 0.0 && d2max > 0.0 && d2max.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "max distance must be positive and finite, got {max_distance}"
        )));
    }
    let tree = crate::preprocess::KdTree::new(target.positions());
    let o = target.origin();
    Ok((0..source.len())
        .into_par_iter()
        .map(|i| {
            let w = source.world(i);
            let m = transform * nalgebra::Point3::new(w.x, w.y, w.z);
            let q = (DVec3::new(m.x, m.y, m.z) - o).as_vec3();
            tree.nearest_within(q, d2max).map(|n| (n.index, n.dist2))
        })
        .collect())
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
        1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t
            + 0.254829592)
            * t
            * (-x * x).exp()
    }

    /// A normal-equation model along x: H = I, b_x = `overshoot` · t (so the Gauss–Newton step
    /// is −overshoot · t), with the cost that `cost(t)` reports at the pose's translation t.
    fn stage_on(
        overshoot: f64,
        cost: impl Fn(f64) -> f64,
        tol: (f64, f64),
    ) -> (StopReason, usize, Vec<IterationRecord>, f64) {
        stage_with(overshoot, cost, tol, &RegistrationOptions::default())
    }

    /// [`stage_on`] under `opts` (its iteration cap and cost tolerance).
    fn stage_with(
        overshoot: f64,
        cost: impl Fn(f64) -> f64,
        tol: (f64, f64),
        opts: &RegistrationOptions,
    ) -> (StopReason, usize, Vec<IterationRecord>, f64) {
        let sys = |t: f64| LinearSystem {
            h: nalgebra::Matrix6::identity(),
            b: nalgebra::Vector6::new(0.0, 0.0, 0.0, overshoot * t, 0.0, 0.0),
            cost: cost(t),
            inliers: 100,
            sq_dist: 0.0,
        };
        let mut lin = |p: &Isometry3<f64>| Ok(sys(p.translation.vector.x));
        let mut pose = Isometry3::translation(1.0, 0.0, 0.0);
        let mut history = Vec::new();
        let (reason, _, iters) =
            run_stage(&mut lin, &mut pose, 0, 100, 0.0, tol, opts, &mut history).unwrap();
        (reason, iters, history, pose.translation.vector.x)
    }

    #[test]
    fn a_step_below_the_tolerances_stops_the_stage() {
        // Gauss–Newton on t²: the first step lands on t ≈ 0 (1.0 long, less the 1e-6 damping,
        // far above the tolerance); the second is about 1e-6 and settles the stage.
        let (reason, iters, h, t) = stage_on(1.0, |t| t * t, (1e-5, 1e-5));
        assert_eq!(reason, StopReason::SmallStep);
        assert_eq!(iters, 2);
        assert!((h[0].translation_step - 1.0).abs() < 1e-5);
        assert!(h[1].translation_step < 1e-5);
        assert!(t.abs() < 1e-9);
        // The same steps under a tolerance of 2 settle at once.
        let (reason, iters, _, _) = stage_on(1.0, |t| t * t, (1e-5, 2.0));
        assert_eq!((reason, iters), (StopReason::SmallStep, 1));
    }

    #[test]
    fn three_small_cost_changes_in_a_row_stop_the_stage() {
        // Steps halve t (0.5, 0.25, 0.125: far above the step tolerance), but the cost barely
        // moves: after the third such step the stage stops as converged.
        let flat = |t: f64| 1.0 + 1e-9 * t * t;
        let (reason, iters, h, _) = stage_on(0.5, flat, (1e-9, 1e-9));
        assert_eq!(reason, StopReason::SmallCostChange);
        assert!(reason.converged());
        assert_eq!(iters, 3);
        assert!(h.iter().all(|r| r.accepted && r.translation_step > 0.1));
        // The rule counts relative changes: the same curve under a tolerance below them runs on.
        let opts = RegistrationOptions::default()
            .cost_tolerance(1e-12)
            .max_iterations(6);
        let (reason, iters, _, _) = stage_with(0.5, flat, (1e-9, 1e-9), &opts);
        assert_eq!((reason, iters), (StopReason::IterationCap, 6));
    }

    #[test]
    fn the_iteration_cap_stops_a_stage_that_still_descends() {
        // A tenth of the way to t = 0 per step: the cost falls by 19% each time, so only the cap
        // ends the stage, which is then not converged.
        let opts = RegistrationOptions::default().max_iterations(5);
        let (reason, iters, h, t) = stage_with(0.1, |t| t * t, (1e-9, 1e-9), &opts);
        assert_eq!(reason, StopReason::IterationCap);
        assert!(!reason.converged());
        assert_eq!((iters, h.len()), (5, 5));
        assert!((t - 0.9f64.powi(5)).abs() < 1e-5, "{t}");
    }

    #[test]
    fn on_stage_reports_every_stage_in_order() {
        use crate::cpu::CpuBackend;
        use std::sync::{Arc, Mutex};
        let target = crate::synthetic::model(80);
        let motion = se3::exp(&nalgebra::Vector6::new(0.1, 0.0, 0.05, 0.02, 0.0, 0.0));
        let source = crate::synthetic::scan(5_000, -0.6, 0.0, &motion, 3);
        let seen = Arc::new(Mutex::new(Vec::new()));
        let log = seen.clone();
        let opts = RegistrationOptions::default()
            .metric(Metric::Plane)
            .on_stage(Some(OnStage::new(move |p: &StageProgress| {
                let s = p.report;
                log.lock()
                    .unwrap()
                    .push((p.index, p.count, s.iterations, s.reason));
            })));
        let r =
            register_with(&mut CpuBackend::new(None).unwrap(), &source, &target, &opts).unwrap();
        let seen = seen.lock().unwrap();
        let n = r.stages.len();
        assert!(n > 1, "a schedule of one stage tests little");
        let want: Vec<_> = (r.stages.iter().enumerate())
            .map(|(i, s)| (i, n, s.iterations, s.reason))
            .collect();
        assert_eq!(*seen, want);
    }

    #[test]
    fn a_registration_that_hits_the_cap_says_so() {
        use crate::cpu::CpuBackend;
        let target = crate::synthetic::model(80);
        let motion = se3::exp(&nalgebra::Vector6::new(0.1, 0.0, 0.05, 0.02, 0.0, 0.0));
        let source = crate::synthetic::scan(5_000, -0.6, 0.0, &motion, 3);
        let run = |max_iterations: usize| {
            let opts = RegistrationOptions::default()
                .metric(Metric::Plane)
                .max_iterations(max_iterations);
            register_with(&mut CpuBackend::new(None).unwrap(), &source, &target, &opts).unwrap()
        };
        let capped = run(1);
        assert!(capped.hit_iteration_cap);
        assert!(capped.stages.iter().all(|s| s.iterations == 1));
        assert_eq!(capped.reason, StopReason::IterationCap);
        assert!(!capped.converged);
        let free = run(50);
        assert!(!free.hit_iteration_cap, "{:?}", free.stages);
        assert!(free.converged);
    }

    #[test]
    fn a_rejected_step_is_retried_shorter_not_proposed_again() {
        // The full step overshoots to t = −1.5 (cost 2.25 > 1) and is rejected; the retry must
        // be a different, halved step (to t = −0.25), which is accepted.
        let (_, _, h, _) = stage_on(2.5, |t| t * t, (1e-9, 1e-9));
        assert!(!h[0].accepted);
        assert!((h[0].translation_step - 2.5).abs() < 1e-4);
        assert!(h[1].accepted, "the halved step is accepted");
        assert!(
            (h[1].translation_step - 1.25).abs() < 1e-4,
            "retry step {} is not half of 2.5",
            h[1].translation_step
        );
    }

    #[test]
    fn a_stage_whose_steps_all_fail_stops_after_two_evaluations() {
        // Every move raises the cost (alternating correspondences): the full and the halved step
        // both fail, and the stage stops on the starting pose.
        let (reason, iters, h, t) =
            stage_on(2.5, |t| if t == 1.0 { 1.0 } else { 5.0 }, (1e-9, 1e-9));
        assert_eq!(reason, StopReason::NoDecrease);
        assert_eq!(iters, 2);
        assert!(h.iter().all(|r| !r.accepted));
        assert_eq!(t, 1.0);
        // A failed step already within ten times the tolerance ends the stage at once.
        let (reason, iters, _, _) =
            stage_on(2.5, |t| if t == 1.0 { 1.0 } else { 5.0 }, (1e-9, 1.0));
        assert_eq!(reason, StopReason::NoDecrease);
        assert_eq!(iters, 1);
    }

    #[test]
    fn one_field_per_cell_with_the_widest_band() {
        let (w, sf) = field_plan(&[(2.0, 0.5), (0.7, 0.5), (0.2, 0.1)], 99);
        let got: Vec<(f32, f32, u64)> = w.iter().map(|o| (o.cell, o.band, o.max_bytes)).collect();
        assert_eq!(got, [(0.5, 2.0, 99), (0.1, 0.2, 99)]);
        assert_eq!(sf, [0, 0, 1]);
        let (w, sf) = field_plan(&[(0.3, 0.1), (1.0, 0.1)], 1);
        assert_eq!((w.len(), w[0].band, sf), (1, 1.0, vec![0, 0]));
    }

    #[test]
    fn the_coarse_subset_leads_the_data_and_the_rest_follows_in_order() {
        let pts: Vec<Vec3> = (0..11).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
        let (d, n) = coarse_first(&pts, Vec3::new(1.0, 0.0, 0.0), 4);
        let x: Vec<f32> = d.iter().map(|p| p.x + 1.0).collect();
        assert_eq!(n, 3);
        assert_eq!(x, [0., 4., 8., 1., 2., 3., 5., 6., 7., 9., 10.]);
        let (d1, n1) = coarse_first(&pts, Vec3::ZERO, 1);
        assert_eq!((d1, n1), (pts.clone(), 11));
        assert_eq!(auto_coarse_stride(4095), 1);
        assert_eq!(auto_coarse_stride(3 * COARSE_MIN_POINTS), 3);
        assert_eq!(auto_coarse_stride(100 * COARSE_MIN_POINTS), 4);
    }

    #[test]
    fn coarse_stages_linearize_the_subset_and_the_last_stage_every_point() {
        use crate::cpu::CpuBackend;
        let target = crate::synthetic::model(120);
        let motion = se3::exp(&nalgebra::Vector6::new(
            0.05, -0.03, 0.02, 0.03, 0.01, -0.02,
        ));
        let source = crate::synthetic::scan(20_000, -0.6, 0.0, &motion, 3);
        let run = |stride: Option<usize>| {
            let opts = RegistrationOptions::default()
                .metric(Metric::Plane)
                .coarse_stride(stride);
            register_with(&mut CpuBackend::new(None).unwrap(), &source, &target, &opts).unwrap()
        };
        let auto = run(None);
        let every = run(Some(1));
        let last = auto.stages.len() - 1;
        assert!(last > 0, "the schedule has coarse stages");
        for h in &auto.history {
            if h.stage < last {
                assert!(
                    h.inliers <= 5_000,
                    "coarse stage matched {} points",
                    h.inliers
                );
            } else {
                assert!(
                    h.inliers > 15_000,
                    "last stage matched {} points",
                    h.inliers
                );
            }
        }
        assert!(every.history[0].inliers > 15_000);
        for r in [&auto, &every] {
            let (rot, tr) = se3::distance(&r.transform, &motion.inverse());
            assert!(r.converged && rot < 1e-4 && tr < 1e-4, "{rot} {tr}");
            assert!(r.fitness > 0.9, "fitness {}", r.fitness);
        }
        let bad = RegistrationOptions::default().coarse_stride(0);
        let e = register_with(&mut CpuBackend::new(None).unwrap(), &source, &target, &bad);
        assert!(matches!(e, Err(Error::InvalidInput(m)) if m.contains("coarse stride")));
        // A stride that would leave the coarse stages a handful of points is refused by name,
        // rather than ending the schedule in a coarse stage without correspondences.
        let n = source.len();
        let most = n / COARSE_MIN_POINTS_GIVEN;
        let sparse = |stride| RegistrationOptions::default().coarse_stride(stride);
        let e = register_with(
            &mut CpuBackend::new(None).unwrap(),
            &source,
            &target,
            &sparse(most + 1),
        );
        assert!(
            matches!(&e, Err(Error::InvalidInput(m)) if m.contains(&format!("at most {most}"))),
            "{e:?}"
        );
        let r = register_with(
            &mut CpuBackend::new(None).unwrap(),
            &source,
            &target,
            &sparse(most),
        )
        .unwrap();
        assert!(r.converged && r.stages.len() == auto.stages.len());
    }
}
