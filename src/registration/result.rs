//! What a registration returns: [`Registration`], its stages and iterations.

use super::*;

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
