//! Global registration: an initial pose for inputs that are badly aligned (any rotation, large
//! offsets), followed by the ordinary refinement in the field.
//!
//! ```text
//! source, target ─ voxel downsample (about 4,000 points) ─ normals (toward each cloud's sensor)
//!   ─┬─ FPFH ─ matches both ways ─┬─ SC² consensus sets (default) ──┐
//!    │                            └─ RANSAC, 3-point Kabsch ────────┤ hypotheses
//!    └─ SO(3) grid scored in one batch on the field ─────────────────┘
//! hypotheses ─ verified in the target's field, all in one batched call: how closely each
//!     lays the source on the target's tangent planes, times the fourth root of the matches
//!     it explains
//!   ─ the best refined coarsely on the downsampled clouds
//!   ─ the winner by the same evidence at a finer scale, scored in one batched call, less the
//!     share of the source its pose puts where the target's sensor saw free space
//!   ─ refinement on the full clouds
//! ```
//! The result says which stage produced the winning initial pose ([`InitialFrom`]).
//!
//! **Determinism.** Downsampling, normals and FPFH depend only on each point's neighbourhood;
//! SC² sums in a fixed order; RANSAC draws iteration `i` from ChaCha8 stream `i` of the seed;
//! every parallel map is gathered in order and every ranking breaks ties by index. So the same
//! inputs, options and seed give bit-identical results on the same backend, whatever the thread
//! count of the CPU backend.

pub mod fpfh;
pub mod free_space;
pub mod matching;
pub mod multistart;
pub mod ransac;
pub mod sc2;

use std::borrow::Cow;
use std::sync::Arc;
use std::time::Instant;

use glam::Vec3;
use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use crate::backend::Backend;
use crate::cloud::PointCloud;
use crate::error::Error;
use crate::field::Model;
use crate::funnel::Prepared;
use crate::metric::Metric;
use crate::preprocess::{estimate_normals, voxel_downsample, Neighborhood, NormalOptions};
use crate::registration::{register_with, Registration, RegistrationOptions};
use crate::se3;

/// Downsampled points beyond which the global search warns that it will be slow (the default
/// voxel leaves about [`GLOBAL_TARGET_POINTS`]; the features' matching grows with the product
/// of the two counts).
pub const GLOBAL_POINTS_WARN: usize = 10_000;

pub use fpfh::{compute_fpfh, Fpfh};
pub use matching::{match_features, Match, MatchOptions};
pub use multistart::{plane_fit_in, score_poses, score_rotations, so3_grid, PlaneFit};
pub use ransac::{ransac, Hypothesis, RansacOptions};
pub use sc2::{sc2, Sc2Options};

/// Source points the multi-start scores each rotation with (an even subset of the downsampled
/// source).
pub const MULTISTART_POINTS: usize = 1500;

/// The multi-start's first pass scores every rotation on every this-many-th of its points.
pub const MULTISTART_COARSE_STRIDE: usize = 4;

/// Rotations of the multi-start's first pass scored again on all its points.
pub const MULTISTART_RESCORE: usize = 64;

/// The most rotations [`GlobalOptions::rotations`] may ask for.
pub const MAX_GLOBAL_ROTATIONS: usize = 1 << 20;

/// The most samples [`GlobalOptions::ransac_iterations`] may ask for.
pub const MAX_RANSAC_ITERATIONS: usize = 100_000_000;

/// Which global searches run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GlobalMethod {
    /// FPFH + SC² and the SO(3) multi-start; the best verified candidate wins.
    #[default]
    Both,
    /// FPFH + RANSAC only.
    FpfhRansac,
    /// The SO(3) multi-start only.
    Multistart,
    /// FPFH + SC² only.
    Sc2,
    /// SC², RANSAC and the multi-start.
    All,
}

impl GlobalMethod {
    fn sc2(self) -> bool {
        matches!(self, Self::Both | Self::Sc2 | Self::All)
    }
    fn ransac(self) -> bool {
        matches!(self, Self::FpfhRansac | Self::All)
    }
    fn multistart(self) -> bool {
        matches!(self, Self::Both | Self::Multistart | Self::All)
    }
}

impl std::str::FromStr for GlobalMethod {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "both" => Ok(Self::Both),
            // `fpfh_ransac` is how the JSON and the text output name it.
            "fpfh" | "fpfh-ransac" | "fpfh_ransac" | "ransac" => Ok(Self::FpfhRansac),
            "multistart" => Ok(Self::Multistart),
            "sc2" => Ok(Self::Sc2),
            "all" => Ok(Self::All),
            _ => Err(crate::error::Error::InvalidInput(format!(
                "unknown global method '{s}' (expected both, sc2, fpfh, multistart or all)"
            ))),
        }
    }
}

/// How the global search ranks its candidates, for refinement and for the winner.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Ranking {
    /// By the plane fit in the target's field ([`multistart::plane_fit_in`]: 2 voxels at the
    /// proposed poses, half a voxel after the coarse refinement) times the fourth root of the
    /// matches explained; the winner also times 1 − [`Candidate::free_space`]. Right more
    /// often on 3DMatch and 3DLoMatch pairs.
    #[default]
    PlaneFit,
    /// By the share of the source near the target times the matches explained (point to point
    /// within 3 voxels at the proposed poses, the coarse fitness after refinement): the
    /// ranking of d2reg before 2026-12-22, kept to reproduce earlier results.
    Fitness,
}

impl std::str::FromStr for Ranking {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "plane-fit" | "plane_fit" => Ok(Self::PlaneFit),
            "fitness" => Ok(Self::Fitness),
            _ => Err(crate::error::Error::InvalidInput(format!(
                "unknown ranking '{s}' (expected plane-fit or fitness)"
            ))),
        }
    }
}

/// Where the normals of the features point. FPFH changes with their sign, so a surface that
/// both clouds hold must get the same sign in both.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureNormals {
    /// Toward the sensor, which sees every surface it scanned from the same side, whatever
    /// else either cloud holds: the cloud's recorded viewpoint ([`PointCloud::viewpoint`]),
    /// else the origin of its coordinates (where scans keep their sensor: RGB-D frames and the
    /// fragments fused from them, LiDAR sweeps, PCD's default viewpoint), unless that origin
    /// lies farther from the cloud's bounding box than the box's diagonal (a cloud moved into
    /// map or world coordinates), then the centroid. On the 3DMatch fragments this more than
    /// doubles the share of right FPFH matches on low-overlap pairs (BENCHMARKS.md).
    #[default]
    Sensor,
    /// Toward each cloud's own centroid: independent of the frame, but the centroids of two
    /// partly overlapping scans lie in different places, so surfaces between them get opposite
    /// signs in the two (d2reg's convention before 2026-12-22, kept to reproduce results).
    Centroid,
}

impl FeatureNormals {
    /// The point (world coordinates) that the normals of `cloud`'s features face.
    pub fn toward(self, cloud: &PointCloud) -> glam::DVec3 {
        let centroid = cloud.centroid().unwrap_or(Vec3::ZERO).as_dvec3() + cloud.origin();
        match self {
            Self::Centroid => centroid,
            Self::Sensor => cloud.viewpoint().unwrap_or_else(|| {
                let Some((lo, hi)) = cloud.world_bounds() else {
                    return centroid;
                };
                let gap = glam::DVec3::ZERO.clamp(lo, hi).length();
                if gap <= (hi - lo).length() {
                    glam::DVec3::ZERO
                } else {
                    centroid
                }
            }),
        }
    }
}

impl std::str::FromStr for FeatureNormals {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "sensor" => Ok(Self::Sensor),
            "centroid" => Ok(Self::Centroid),
            _ => Err(crate::error::Error::InvalidInput(format!(
                "unknown feature normals '{s}' (expected sensor or centroid)"
            ))),
        }
    }
}

/// Which stage produced the initial pose of the refinement.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialFrom {
    /// FPFH correspondences and SC².
    Sc2,
    /// FPFH correspondences and RANSAC.
    FpfhRansac,
    /// The SO(3) multi-start.
    Multistart,
}

/// Options of [`register_global`].
///
/// `#[non_exhaustive]` like [`RegistrationOptions`]: outside d2reg start from
/// `GlobalOptions::default()` and chain the setters (`.method(GlobalMethod::Sc2).voxel(0.05)`)
/// or assign the public fields.
#[derive(Clone, Debug)]
#[non_exhaustive]
pub struct GlobalOptions {
    /// The searches to run.
    pub method: GlobalMethod,
    /// Voxel size of the downsampled clouds the searches use; `None`: derived from the data
    /// (the larger of [`default_voxel`] of either cloud: about 4,000 points each at most).
    pub voxel: Option<f64>,
    /// FPFH radius in voxels (Open3D's examples use 5).
    pub feature_radius_voxels: f64,
    /// The most FPFH matches handed to SC² (best ratio first, mutual ones before the rest).
    pub max_matches: usize,
    /// SC² seeds (one hypothesis each).
    pub seeds: usize,
    /// Of those, the seeds taken from the most distinctive matches before the spectral
    /// scores choose the rest ([`Sc2Options::distinctive_seeds`]).
    pub distinctive_seeds: usize,
    /// How candidates are ranked.
    pub ranking: Ranking,
    /// Where the features' normals point.
    pub feature_normals: FeatureNormals,
    /// RANSAC samples.
    pub ransac_iterations: usize,
    /// Inlier distance of SC² and RANSAC, in voxels.
    pub inlier_distance_voxels: f64,
    /// Rotations of the multi-start grid.
    pub rotations: usize,
    /// Candidates kept from RANSAC and from the multi-start for the field verification (SC²
    /// hands over every distinct hypothesis, one per seed at most).
    pub candidates: usize,
    /// Verified candidates refined coarsely (the best by truncated cost in the field).
    pub refine: usize,
    /// Seed of RANSAC.
    pub seed: u64,
    /// The final refinement (its `initial` is replaced by the global result).
    pub registration: RegistrationOptions,
}

impl Default for GlobalOptions {
    fn default() -> Self {
        Self {
            method: GlobalMethod::Both,
            voxel: None,
            feature_radius_voxels: 5.0,
            max_matches: 3000,
            seeds: 100,
            distinctive_seeds: 30,
            ranking: Ranking::PlaneFit,
            feature_normals: FeatureNormals::Sensor,
            ransac_iterations: 20_000,
            inlier_distance_voxels: 2.0,
            rotations: 1024,
            candidates: 8,
            refine: 8,
            seed: 0,
            registration: RegistrationOptions::default(),
        }
    }
}

crate::options::setters!(GlobalOptions {
    method: GlobalMethod,
    feature_radius_voxels: f64,
    max_matches: usize,
    seeds: usize,
    distinctive_seeds: usize,
    ranking: Ranking,
    feature_normals: FeatureNormals,
    ransac_iterations: usize,
    inlier_distance_voxels: f64,
    rotations: usize,
    candidates: usize,
    refine: usize,
    seed: u64,
    registration: RegistrationOptions,
} optional {
    voxel: f64,
});

/// A candidate initial pose, its score in the field and what its coarse refinement gave.
#[derive(Clone, Debug, Serialize)]
pub struct Candidate {
    /// The search that proposed it.
    pub from: InitialFrom,
    /// Its pose before the coarse refinement.
    #[serde(serialize_with = "ser_iso")]
    pub proposed: Isometry3<f64>,
    /// SC² or RANSAC inliers among the matches, or the multi-start truncated cost.
    pub score: f64,
    /// Truncated point cost of the downsampled source in the target's field at the proposed
    /// pose (every candidate on one scale; lower is better).
    pub verified_cost: f64,
    /// Share of downsampled source points within the verification distance at the proposed
    /// pose.
    pub verified_fraction: f64,
    /// [`Candidate::plane_fit`] at the proposed pose on the proposals' own scale
    /// ([`PROPOSED_FIT_SCALE_VOXELS`]): with the matches explained, what decides which
    /// candidates are refined.
    pub proposed_fit: f64,
    /// Whether it was among the best verified and so refined.
    pub refined_coarsely: bool,
    /// Its pose after the coarse refinement (the proposed pose if not refined).
    #[serde(serialize_with = "ser_iso")]
    pub refined: Isometry3<f64>,
    /// Fitness of the coarse refinement (share of downsampled source points matched; 0 if not
    /// refined).
    pub fitness: f64,
    /// FPFH matches within the inlier distance at the refined pose.
    pub match_inliers: usize,
    /// How closely the refined pose lays the downsampled source on the target's surface, in
    /// [0, 1] ([`multistart::plane_fit_in`] at [`PLANE_FIT_SCALE_VOXELS`]; 0 if not
    /// refined): the main evidence of the winner's choice.
    pub plane_fit: f64,
    /// Share of the coarsely refined source's points that the target's sensor sees through
    /// ([`free_space`]: in front of the surface it saw first); 0 where the sensor is not known
    /// or the candidate was not refined.
    pub free_space: f64,
    /// RMSE of the coarse refinement.
    pub rmse: f64,
}

/// The scale of [`Candidate::plane_fit`], in voxels.
pub const PLANE_FIT_SCALE_VOXELS: f64 = 0.5;

/// The scale of [`Candidate::proposed_fit`], in voxels.
pub const PROPOSED_FIT_SCALE_VOXELS: f64 = 2.0;
/// Angular bin of the free-space test, in voxels at the target's median range from its
/// sensor ([`free_space`]).
pub const FREE_SPACE_BIN_VOXELS: f64 = 0.5;
/// How far in front of the target's seen surface a source point must lie to be in free
/// space, in voxels.
pub const FREE_SPACE_MARGIN_VOXELS: f64 = 2.0;

/// The weight of `n` FPFH matches explained beside a plane fit: its fourth root (of `n + 1`,
/// so that a search without matches ranks by the fit alone).
fn match_weight(n: usize) -> f64 {
    ((n + 1) as f64).powf(0.25)
}

/// Milliseconds per part of [`register_global`].
#[derive(Clone, Debug, Default, Serialize)]
pub struct GlobalTimings {
    /// Downsampling and normals.
    pub preprocess: f64,
    /// FPFH descriptors.
    pub features: f64,
    /// Matching the descriptors.
    pub matching: f64,
    /// SC².
    pub sc2: f64,
    /// RANSAC.
    pub ransac: f64,
    /// The multi-start scoring.
    pub multistart: f64,
    /// Field verification and coarse refinement of the candidates.
    pub candidates: f64,
    /// The final refinement.
    pub refine: f64,
    /// Everything.
    pub total: f64,
}

/// The result of [`register_global`].
#[derive(Clone, Debug, Serialize)]
pub struct GlobalRegistration {
    /// The final refinement on the full clouds.
    pub registration: Registration,
    /// Which stage produced its initial pose.
    pub initial_from: InitialFrom,
    /// Its initial pose (the winning candidate after coarse refinement).
    #[serde(serialize_with = "ser_iso")]
    pub initial: Isometry3<f64>,
    /// Every candidate, in the order proposed (SC², RANSAC, multi-start).
    pub candidates: Vec<Candidate>,
    /// Index of the winner in `candidates`.
    pub winner: usize,
    /// FPFH matches used.
    pub correspondences: usize,
    /// Matches within the inlier distance at the final pose.
    pub inliers: usize,
    /// The winner's plane fit ([`Candidate::plane_fit`], in [0, 1]): how closely its coarsely
    /// refined pose lays the downsampled source on the target's tangent planes. A right pose
    /// of a pair whose clouds overlap by a share `o` scores somewhat under `o`; a wrong one
    /// that covers as much scores lower, since it fits only to part of a voxel. Threshold it
    /// to reject pairs: on the two 3DMatch scenes in `../shared`, 0.2 keeps 600 of 662 3DMatch
    /// pairs at a precision of 99.0%, 0.3 keeps 121 of 814 3DLoMatch pairs at 95.9%.
    pub confidence: f64,
    /// Voxel size used.
    pub voxel: f64,
    /// Points of the downsampled source and target.
    pub downsampled: [usize; 2],
    /// Timings (ms).
    pub timings: GlobalTimings,
    /// The matches as world points (source, target), for evaluating them against a ground
    /// truth; not serialized.
    #[serde(skip)]
    pub match_points: Vec<[Point3<f64>; 2]>,
}

fn ser_iso<S: serde::Serializer>(t: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
    se3::to_matrix(t).serialize(s)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Downsampled target points the default global voxel aims at ([`default_voxel`]).
pub const GLOBAL_TARGET_POINTS: usize = 4000;

/// The default voxel of the global searches, from the data: the voxel that leaves about
/// [`GLOBAL_TARGET_POINTS`] points of the target, within 1/200 and 1/50 of its bounding-box
/// diagonal.
///
/// Why a point budget and not a fraction of the extent or a multiple of the spacing: a
/// fraction of the extent fits objects (a bunny scan at 1/50 keeps its ears) but leaves a room
/// fragment 9 cm voxels, too coarse for its furniture (3DMatch's features are computed at
/// 5 cm); the spacing says nothing of either (LiDAR spacing runs from millimetres to metres
/// across one sweep). A budget of points gives each kind of scan the same number of FPFH
/// descriptors to tell apart, and so about the same cost: 3DMatch fragments get 3-6 cm (5 cm
/// is the benchmark's usual voxel), a bunny scan about 3 mm, the LiDAR pair about 0.6 m. Surfaces keep a number of voxels that
/// falls with the square of the voxel, so one count at 1/50 of the diagonal gives the answer.
///
/// # Errors
/// As [`voxel_downsample`] (an empty target or an extent of zero gives the 1/50 fraction).
pub fn default_voxel(target: &PointCloud) -> Result<f64, Error> {
    let (lo, hi) = target.bounds().unwrap_or_default();
    let v0 = (hi - lo).length() as f64 / 50.0;
    if !(v0 > 0.0 && v0.is_finite()) {
        return Ok(v0);
    }
    let n0 = voxel_downsample(target, v0)?.len().max(1) as f64;
    let v = v0 * (n0 / GLOBAL_TARGET_POINTS as f64).sqrt();
    Ok(v.clamp(v0 / 4.0, v0))
}

/// The downsampled cloud the global searches use: voxel centroids with PCA normals signed by
/// `normals` (the sign matters to FPFH and is irrelevant to the plane metric).
pub fn prepare_features_cloud(
    cloud: &PointCloud,
    voxel: f64,
    normals: FeatureNormals,
) -> Result<PointCloud, Error> {
    let mut d = voxel_downsample(cloud, voxel)?;
    // From the downsampled cloud, whose centroid the searches before `Sensor` used.
    let toward = normals.toward(&d);
    estimate_normals(
        &mut d,
        &NormalOptions {
            neighborhood: Neighborhood::Auto,
            orientation: crate::preprocess::Orientation::Viewpoint(toward),
        },
    )?;
    Ok(d)
}

fn world_points(c: &PointCloud) -> Vec<Point3<f64>> {
    (0..c.len())
        .map(|i| {
            let w = c.world(i);
            Point3::new(w.x, w.y, w.z)
        })
        .collect()
}

fn world_centroid(c: &PointCloud) -> Vector3<f64> {
    let w = c.centroid().unwrap_or(Vec3::ZERO).as_dvec3() + c.origin();
    Vector3::new(w.x, w.y, w.z)
}

/// Matches that `t` maps within `tau`.
fn count_inliers(
    t: &Isometry3<f64>,
    corr: &[(u32, u32)],
    src: &[Point3<f64>],
    tgt: &[Point3<f64>],
    tau: f64,
) -> usize {
    corr.iter()
        .filter(|&&(i, j)| (t * src[i as usize] - tgt[j as usize]).norm_squared() <= tau * tau)
        .count()
}

fn check_options(opts: &GlobalOptions) -> Result<(), Error> {
    for (name, v) in [
        ("feature radius", opts.feature_radius_voxels),
        ("inlier distance", opts.inlier_distance_voxels),
    ] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "global {name} must be positive (in voxels), got {v}"
            )));
        }
    }
    if opts.candidates == 0 || opts.refine == 0 {
        return Err(Error::InvalidInput(
            "global registration needs at least 1 candidate per search and 1 to refine".into(),
        ));
    }
    // Each rotation is a registration's worth of scoring and each sample a Kabsch fit: past
    // these, a typo costs hours (or, for the grid, an allocation that aborts).
    for (name, v, most) in [
        ("rotations", opts.rotations, MAX_GLOBAL_ROTATIONS),
        (
            "RANSAC iterations",
            opts.ransac_iterations,
            MAX_RANSAC_ITERATIONS,
        ),
        ("matches", opts.max_matches, MAX_GLOBAL_MATCHES),
    ] {
        if v > most {
            return Err(Error::InvalidInput(format!(
                "global {name}: {v} asked, at most {most}"
            )));
        }
    }
    Ok(())
}

/// The most matches [`GlobalOptions::max_matches`] may ask for (SC²'s compatibility matrix
/// grows with the square: 20,000 matches are 50 MB of bits).
pub const MAX_GLOBAL_MATCHES: usize = 20_000;

/// Registers `source` to `target` without an initial guess.
///
/// ```text
/// downsample + normals ─ FPFH ─ matches ─┬─ SC² hypotheses ─────┐
///                                        └─ RANSAC hypotheses ──┤ (as `opts.method` says)
/// SO(3) multi-start, scored in the field ───────────────────────┤
/// every candidate scored in the target's field in one batched call (plane fit, matches)
///   ─ the best `refine` refined coarsely on the downsampled clouds (parallel)
///   ─ the closest fit on the target's tangent planes wins ─ refinement on the full clouds
///     with `opts.registration`
/// ```
/// The target must carry what the metric needs (see
/// [`crate::registration::prepare_target`]).
///
/// # Errors
/// Bad options, clouds too small or degenerate after downsampling, no candidate at all, and
/// whatever [`register_with`] refuses.
pub fn register_global(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    opts: &GlobalOptions,
) -> Result<GlobalRegistration, Error> {
    // Every part (features, RANSAC, scoring, candidates, refinement) runs there on one pool
    // of `opts.registration.threads`.
    register_global_scans(backend, source, target, [None, None], opts)
}

/// What the global search computes from one cloud alone: the voxel it would pick for the
/// cloud ([`default_voxel`], or [`GlobalOptions::voxel`]) and, at that voxel, the downsampled
/// cloud with its normals and its FPFH descriptors; a third of a 3DMatch pair's search.
/// A caller that registers one scan in many pairs (multiway registration: every scan is in
/// n − 1 of them) makes it once per scan and hands it to [`register_global_scans`], whose
/// search uses it whenever the pair's voxel is the scan's own: always for one of the two
/// scans, since a pair's voxel is the larger of theirs. The result is the same bit for bit.
pub struct GlobalScan {
    voxel: f64,
    /// `voxel` is the cloud's [`default_voxel`] (not [`GlobalOptions::voxel`]).
    default: bool,
    radius: f32,
    normals: FeatureNormals,
    downsampled: PointCloud,
    fpfh: Option<Vec<Fpfh>>,
}

impl GlobalScan {
    /// The search's own part of `cloud` under `opts` (the same options as the searches it
    /// is handed to; one made under other options is not used).
    ///
    /// # Errors
    /// As [`register_global`] for the cloud alone.
    pub fn new(cloud: &PointCloud, opts: &GlobalOptions) -> Result<Self, Error> {
        check_options(opts)?;
        crate::registration::check_cloud(cloud, "scan")?;
        crate::cpu::in_pool(opts.registration.threads, || {
            let voxel = match opts.voxel {
                Some(v) => checked_voxel(v)?,
                None => default_voxel(cloud)?,
            };
            let downsampled = prepare_features_cloud(cloud, voxel, opts.feature_normals)?;
            let radius = (opts.feature_radius_voxels * voxel) as f32;
            let fpfh = if opts.method.sc2() || opts.method.ransac() {
                Some(compute_fpfh(&downsampled, radius, 100)?)
            } else {
                None
            };
            Ok(Self {
                voxel,
                default: opts.voxel.is_none(),
                radius,
                normals: opts.feature_normals,
                downsampled,
                fpfh,
            })
        })?
    }

    /// The voxel the search would pick for this cloud alone.
    pub fn voxel(&self) -> f64 {
        self.voxel
    }
}

/// [`register_global`] with what was computed beforehand from either cloud alone
/// (`scans`: source, target, each made from that very cloud; see [`GlobalScan`]). The same
/// result bit for bit.
///
/// # Errors
/// As [`register_global`].
pub fn register_global_scans(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    scans: [Option<&GlobalScan>; 2],
    opts: &GlobalOptions,
) -> Result<GlobalRegistration, Error> {
    crate::cpu::in_pool(opts.registration.threads, || {
        let t_total = Instant::now();
        let mut timings = GlobalTimings::default();
        let found = search(backend, source, target, scans, opts, &mut timings)?;
        finish(backend, source, target, opts, found, timings, t_total)
    })?
}

/// [`register_global`] on a target as read, without what the metric needs: prepares a copy of
/// it ([`crate::registration::prepare_target`] with `opts.registration.metric`) while the
/// search runs on its points, which the search reads alone, and refines on that copy. The
/// same result as preparing the target first and calling [`register_global`] (bit for bit on
/// the CPU backend), in less time on more than one thread: the search's stages leave a thread
/// idle now and then, which the preparation's neighbour searches fill. Returns the prepared
/// copy too.
///
/// A target that already has normals is prepared first and then searched, since the
/// preparation may leave out points whose normals are unusable.
///
/// # Errors
/// As [`register_global`] and [`crate::registration::prepare_target`].
pub fn register_global_unprepared(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    opts: &GlobalOptions,
) -> Result<(GlobalRegistration, PointCloud), Error> {
    let metric = opts.registration.metric;
    let mut copy = target.clone();
    if target.normals().is_some() {
        crate::cpu::in_pool(opts.registration.threads, || {
            crate::registration::prepare_target(&mut copy, metric)
        })??;
        let g = register_global(backend, source, &copy, opts)?;
        return Ok((g, copy));
    }
    let g = crate::cpu::in_pool(opts.registration.threads, || {
        let t_total = Instant::now();
        let mut timings = GlobalTimings::default();
        let (prepared, found) = rayon::join(
            || crate::registration::prepare_target(&mut copy, metric),
            || search(backend, source, target, [None, None], opts, &mut timings),
        );
        prepared?;
        finish(backend, source, &copy, opts, found?, timings, t_total)
    })??;
    Ok((g, copy))
}

/// After the search: the winner refined on the full clouds (`target` with what the metric
/// needs), and the result.
fn finish(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    opts: &GlobalOptions,
    found: Searched,
    mut timings: GlobalTimings,
    t_total: Instant,
) -> Result<GlobalRegistration, Error> {
    let t = Instant::now();
    let winner = found.winner;
    let initial = found.candidates[winner].refined;
    // The winner is already good to about a voxel: the final schedule starts near there
    // rather than at a tenth of the extent, where the parts of the source that do not overlap
    // the target find false neighbours and pull a partial-overlap pair off (0.5-1 m slides
    // along the floor of indoor scans).
    let ropts = RegistrationOptions {
        initial,
        initial_max_distance: opts
            .registration
            .initial_max_distance
            .or(Some(2.0 * found.voxel)),
        ..opts.registration.clone()
    };
    let registration = register_with(backend, source, target, &ropts)?;
    timings.refine = ms(t);
    let tau2 = found.tau * found.tau;
    let final_t = registration.transform;
    let (src_w, tgt_w) = (&found.src_w, &found.tgt_w);
    let inliers = found
        .corr
        .iter()
        .filter(|&&(i, j)| (final_t * src_w[i as usize] - tgt_w[j as usize]).norm_squared() <= tau2)
        .count();
    let match_points = found
        .corr
        .iter()
        .map(|&(i, j)| [src_w[i as usize], tgt_w[j as usize]])
        .collect();
    timings.total = ms(t_total);
    Ok(GlobalRegistration {
        registration,
        initial_from: found.candidates[winner].from,
        initial,
        confidence: found.candidates[winner].plane_fit,
        candidates: found.candidates,
        winner,
        correspondences: found.corr.len(),
        inliers,
        voxel: found.voxel,
        downsampled: found.downsampled,
        timings,
        match_points,
    })
}

/// What the search of [`register_global`] found: every candidate with the winner, and
/// what the final refinement and the result report need.
struct Searched {
    voxel: f64,
    tau: f64,
    src_w: Vec<Point3<f64>>,
    tgt_w: Vec<Point3<f64>>,
    corr: Vec<(u32, u32)>,
    candidates: Vec<Candidate>,
    winner: usize,
    downsampled: [usize; 2],
}

/// The cloud the search uses at `voxel`: the scan's, made at that voxel, or made here.
fn downsampled_at<'a>(
    scan: Option<&'a GlobalScan>,
    cloud: &PointCloud,
    voxel: f64,
    normals: FeatureNormals,
) -> Result<Cow<'a, PointCloud>, Error> {
    match scan {
        Some(s) => Ok(Cow::Borrowed(&s.downsampled)),
        None => prepare_features_cloud(cloud, voxel, normals).map(Cow::Owned),
    }
}

/// FPFH of the downsampled cloud `d` at `radius`: the scan's, made at that radius, or made
/// here.
fn features_of<'a>(
    scan: Option<&'a GlobalScan>,
    d: &PointCloud,
    radius: f32,
) -> Result<Cow<'a, [Fpfh]>, Error> {
    match scan.and_then(|s| s.fpfh.as_deref().filter(|_| s.radius == radius)) {
        Some(f) => Ok(Cow::Borrowed(f)),
        None => compute_fpfh(d, radius, 100).map(Cow::Owned),
    }
}

/// `v` as a global voxel size, or the error that names it.
fn checked_voxel(v: f64) -> Result<f64, Error> {
    if v > 0.0 && v.is_finite() {
        Ok(v)
    } else {
        Err(Error::InvalidInput(format!(
            "global voxel size must be positive, got {v}"
        )))
    }
}

/// Everything before the final refinement: downsampling and features, the estimators and the
/// multi-start, the candidates' verification and coarse refinement, the winner. Reads only
/// the target's points (not its normals or curvatures).
fn search(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    scans: [Option<&GlobalScan>; 2],
    opts: &GlobalOptions,
    timings: &mut GlobalTimings,
) -> Result<Searched, Error> {
    check_options(opts)?;
    crate::registration::check_cloud(source, "source")?;
    crate::registration::check_cloud(target, "target")?;
    let voxel = match opts.voxel {
        Some(v) => checked_voxel(v)?,
        // The larger of the two clouds' voxels keeps both near the budget (a small target
        // fragment's voxel would leave a large source three times the points).
        None => {
            let own = |scan: Option<&GlobalScan>, cloud| match scan {
                Some(s) if s.default => Ok(s.voxel),
                _ => default_voxel(cloud),
            };
            own(scans[0], source)?.max(own(scans[1], target)?)
        }
    };
    let radius = (opts.feature_radius_voxels * voxel) as f32;
    // A scan's precomputed part serves when it was made at this voxel, its normals so signed.
    let [src_scan, tgt_scan] =
        scans.map(|s| s.filter(|s| s.voxel == voxel && s.normals == opts.feature_normals));
    let t = Instant::now();
    let src_d = downsampled_at(src_scan, source, voxel, opts.feature_normals)?;
    let tgt_d = downsampled_at(tgt_scan, target, voxel, opts.feature_normals)?;
    let (src_d, tgt_d) = (src_d.as_ref(), tgt_d.as_ref());
    crate::registration::check_cloud(src_d, "downsampled source")?;
    crate::registration::check_cloud(tgt_d, "downsampled target")?;
    timings.preprocess = ms(t);
    // The default voxel leaves a few thousand points; the features, their matching and the
    // multi-start scoring grow with the count (superlinearly for the features, whose radius is
    // a number of voxels), so a tiny voxel is slow without being wrong: say so up front.
    let most = src_d.len().max(tgt_d.len());
    if most > GLOBAL_POINTS_WARN {
        log::warn!(
            "global search on {} source and {} target points (voxel {voxel}): this can take \
             a long time; a larger global voxel (the default leaves about \
             {GLOBAL_TARGET_POINTS} points per cloud) is faster",
            src_d.len(),
            tgt_d.len()
        );
    }
    let (src_w, tgt_w) = (world_points(src_d), world_points(tgt_d));
    let tau = opts.inlier_distance_voxels * voxel;

    let mut proposals: Vec<(InitialFrom, Isometry3<f64>, f64)> = Vec::new();
    let mut corr: Vec<(u32, u32)> = Vec::new();
    if opts.method.sc2() || opts.method.ransac() {
        let t = Instant::now();
        let (fs, ft) = rayon::join(
            || features_of(src_scan, src_d, radius),
            || features_of(tgt_scan, tgt_d, radius),
        );
        let (fs, ft) = (fs?, ft?);
        timings.features = ms(t);
        let t = Instant::now();
        let matches = match_features(
            &fs,
            &ft,
            &MatchOptions {
                max: opts.max_matches,
                mutual_only: false,
            },
        );
        corr = matches.iter().map(|m| (m.source, m.target)).collect();
        timings.matching = ms(t);
        if opts.method.sc2() {
            let t = Instant::now();
            let hyps = sc2(
                &src_w,
                &tgt_w,
                &corr,
                &Sc2Options {
                    inlier_distance: tau,
                    seeds: opts.seeds,
                    seed_spacing: 2.0 * voxel,
                    // On all pairs of the two 3DMatch scenes, 30 of the 100 seeds from the
                    // matches' order took 3DMatch from 91.5% to 92.3% and 3DLoMatch from 34.4%
                    // to 36.0% (50 of them did no better than none on 120 of each).
                    distinctive_seeds: opts.distinctive_seeds,
                    consensus: 30,
                    // Every distinct hypothesis goes to the field verification, which ranks
                    // them far better than their inlier counts do (at low overlap the right
                    // one is often not among the first few by count).
                    keep: opts.seeds,
                },
            )?;
            timings.sc2 = ms(t);
            proposals.extend(
                hyps.into_iter()
                    .map(|h| (InitialFrom::Sc2, h.transform, h.inliers as f64)),
            );
        }
        if opts.method.ransac() {
            let t = Instant::now();
            // RANSAC wants few, good matches: the mutual ones (all of them if too few).
            let mutual: Vec<(u32, u32)> = matches
                .iter()
                .filter(|m| m.mutual)
                .map(|m| (m.source, m.target))
                .collect();
            let sample = if mutual.len() >= 30 { &mutual } else { &corr };
            let hyps = ransac(
                &src_w,
                &tgt_w,
                sample,
                &RansacOptions {
                    iterations: opts.ransac_iterations,
                    inlier_distance: tau,
                    edge_similarity: 0.9,
                    min_edge: 2.0 * voxel,
                    seed: opts.seed,
                    keep: opts.candidates,
                },
            )?;
            timings.ransac = ms(t);
            proposals.extend(
                hyps.into_iter()
                    .map(|h| (InitialFrom::FpfhRansac, h.transform, h.inliers as f64)),
            );
        }
    }
    let (lo, hi) = tgt_d.bounds().unwrap_or_default();
    let extent = (hi - lo).length() as f64;
    let cs = src_d.centroid().unwrap_or(Vec3::ZERO);
    let data: Vec<Vec3> = src_d.positions().iter().map(|p| *p - cs).collect();
    let (cs_w, ct_w) = (world_centroid(src_d), world_centroid(tgt_d));
    let model = Arc::new(Model::from_cloud(tgt_d)?);
    if opts.method.multistart() {
        let t = Instant::now();
        // The grid only ranks rotations 10-20° apart, which an even subset of the source tells
        // apart as well as all of it: at most MULTISTART_POINTS, every k-th point (3DMatch
        // fragments leave 5,000 at 5 cm, whose 1,024 rotations took 80% of the search).
        let stride = data.len().div_ceil(MULTISTART_POINTS).max(1);
        let sparse: Vec<Vec3> = data.iter().step_by(stride).copied().collect();
        // Every rotation on a quarter of those first (every 4th, moved to the front), the best
        // MULTISTART_RESCORE on all of them: the grid's scoring was the largest part of a
        // 3DMatch pair's time.
        let subset = sparse.len().div_ceil(MULTISTART_COARSE_STRIDE);
        let ordered: Vec<Vec3> = (0..MULTISTART_COARSE_STRIDE)
            .flat_map(|r| sparse.iter().skip(r).step_by(MULTISTART_COARSE_STRIDE))
            .copied()
            .collect();
        let scored = multistart::score_rotations_in_two_passes(
            backend,
            model.clone(),
            &ordered,
            subset,
            cs_w,
            ct_w,
            &so3_grid(opts.rotations.max(1)),
            MULTISTART_RESCORE,
            (0.1 * extent).max(3.0 * voxel),
            opts.registration.max_field_bytes,
        )?;
        // Keep the best few that are not near-duplicates of each other (neighbours on the grid
        // share a basin).
        let mut kept: Vec<&multistart::Scored> = Vec::new();
        for s in &scored {
            if kept.len() >= opts.candidates {
                break;
            }
            if kept
                .iter()
                .all(|k| se3::distance(&k.transform, &s.transform).0 > 20f64.to_radians())
            {
                kept.push(s);
            }
        }
        proposals.extend(
            kept.into_iter()
                .map(|s| (InitialFrom::Multistart, s.transform, s.score)),
        );
        timings.multistart = ms(t);
    }
    if proposals.is_empty() {
        return Err(Error::Degenerate(
            "global registration found no candidate pose (too few FPFH correspondences?)".into(),
        ));
    }

    // Verification: every candidate on one scale, in one batched call in one field of the
    // target (the plane fit with the point-to-point measures beside it); the best few are
    // refined coarsely on the downsampled clouds, in parallel, with the point-to-plane metric
    // and a common final distance so that their fitness values compare; the winner is scored
    // in the same field.
    let t = Instant::now();
    let poses: Vec<Isometry3<f64>> = proposals.iter().map(|p| p.1).collect();
    let reach = 3.0 * voxel;
    let field =
        multistart::verification_field(backend, model, reach, opts.registration.max_field_bytes)?;
    let verified = plane_fit_in(
        backend,
        &field,
        &data,
        cs_w,
        ct_w,
        &poses,
        reach,
        PROPOSED_FIT_SCALE_VOXELS * voxel,
    )?;
    let explained: Vec<usize> = poses
        .par_iter()
        .map(|p| count_inliers(p, &corr, &src_w, &tgt_w, tau))
        .collect();
    // Which to refine: the closest fit on the target's tangent planes at the proposed poses,
    // on the scale the proposals are good to (the estimators' inlier distance, 2 voxels; the
    // winner's half voxel would rank their error, not their truth), times the fourth root of
    // the matches explained, as the winner's below; then the truncated cost. On 120 pairs of
    // each list this refines a right candidate in 2-3 more pairs than the point-to-point
    // share within 3 voxels times the matches did.
    let key = |k: usize| match opts.ranking {
        Ranking::PlaneFit => verified[k].fit * match_weight(explained[k]),
        Ranking::Fitness => verified[k].share * explained[k] as f64,
    };
    let mut order: Vec<usize> = (0..poses.len()).collect();
    order.sort_by(|&a, &b| {
        key(b)
            .total_cmp(&key(a))
            .then(verified[a].point_cost.total_cmp(&verified[b].point_cost))
            .then(a.cmp(&b))
    });
    let chosen: Vec<usize> = order.into_iter().take(opts.refine).collect();
    // Feature hypotheses are good to about the inlier distance: their refinement starts at the
    // verification distance, since a schedule that starts at a tenth of the extent lets the
    // non-overlapping parts of a low-overlap pair pull it off (0.5-1 m slides along the floors
    // of indoor scans). The multi-start's rotations are 10-20° apart and need the wide start.
    let coarse_opts = |initial_max: Option<f64>| RegistrationOptions {
        metric: Metric::Plane,
        max_distance: Some(1.5 * voxel),
        initial_max_distance: initial_max,
        max_field_bytes: opts.registration.max_field_bytes,
        ..Default::default()
    };
    let wide = |k: &usize| proposals[*k].0 == InitialFrom::Multistart;
    let (wide_k, near_k): (Vec<usize>, Vec<usize>) = chosen.iter().partition(|k| wide(k));
    let mut refined: Vec<(usize, Result<Registration, Error>)> = Vec::new();
    for (ks, initial_max) in [(near_k, Some(3.0 * voxel)), (wide_k, None)] {
        if ks.is_empty() {
            continue;
        }
        let prepared = Prepared::new(backend, src_d, tgt_d, &coarse_opts(initial_max))?;
        let rs: Vec<Result<Registration, Error>> = ks
            .par_iter()
            .map(|&k| prepared.register(&poses[k]))
            .collect();
        refined.extend(ks.into_iter().zip(rs));
    }
    let mut candidates: Vec<Candidate> = proposals
        .into_iter()
        .zip(&verified)
        .map(|((from, proposed, score), v)| Candidate {
            from,
            proposed,
            score,
            verified_cost: v.point_cost,
            verified_fraction: v.share,
            proposed_fit: v.fit,
            refined_coarsely: false,
            refined: proposed,
            fitness: 0.0,
            rmse: 0.0,
            match_inliers: 0,
            plane_fit: 0.0,
            free_space: 0.0,
        })
        .collect();
    for (k, r) in refined {
        let r = r?;
        let c = &mut candidates[k];
        c.refined_coarsely = true;
        c.refined = r.transform;
        c.fitness = r.fitness;
        c.rmse = r.rmse;
        c.match_inliers = count_inliers(&c.refined, &corr, &src_w, &tgt_w, tau);
    }
    // The winner: the closest fit of the source on the target's surface after the coarse
    // refinement, with the FPFH matches it explains as a weak second factor. The fit is
    // [`multistart::plane_fit_in`] at half a voxel: a right pose lays the overlap on the
    // target to within the sampling's error, a wrong one that covers as much (a cabinet on
    // the wrong cabinet, one room corner on another) only to within a good part of a voxel.
    // The matches were found without any pose, so they are independent evidence against
    // repeated structure; their fourth root lets them break near-ties without outvoting the
    // fit. Scored offline (the same measure with Open3D's normals) on the two 3DMatch scenes'
    // pairs whose refined candidates hold both a right and a wrong pose, this picks a right
    // one in 149 of 158 (3DMatch) and 185 of 209 (3DLoMatch) against 143 and 159 by coarse
    // fitness times matches; scales of 0.3-1 voxel and roots from the 10th to the 4th are
    // within a few pairs of it. In the search, recall went from 90.2% / 30.3% to 91.1% / 32.8%.
    let fine_poses: Vec<Isometry3<f64>> = chosen.iter().map(|&k| candidates[k].refined).collect();
    let fine = plane_fit_in(
        backend,
        &field,
        &data,
        cs_w,
        ct_w,
        &fine_poses,
        1.5 * voxel,
        PLANE_FIT_SCALE_VOXELS * voxel,
    )?;
    for (&k, f) in chosen.iter().zip(fine) {
        candidates[k].plane_fit = f.fit;
    }
    // Free space (`free_space`'s docs): a wrong pose that lays one large plane on another
    // leaves the rest of the source where the target's sensor saw nothing. Bins of half a
    // voxel at the target's median range, a margin of two voxels (the estimators' inlier
    // distance). On all pairs of the two 3DMatch scenes it gained 22 pairs and lost 10:
    // 3DMatch 97.4% -> 97.6%, 3DLoMatch 54.4% -> 55.8%.
    if let Some(map) = free_space::sensor_of(tgt_d, opts.feature_normals).and_then(|s| {
        let ranges: Vec<f64> = tgt_w
            .iter()
            .map(|p| (glam::DVec3::new(p.x, p.y, p.z) - s).length())
            .collect();
        let median = crate::stats::median(ranges)?;
        free_space::FreeSpace::new(&tgt_w, s, FREE_SPACE_BIN_VOXELS * voxel / median)
    }) {
        let margin = FREE_SPACE_MARGIN_VOXELS * voxel;
        let shares: Vec<f64> = chosen
            .par_iter()
            .map(|&k| map.violation(&src_w, &candidates[k].refined, margin))
            .collect();
        for (&k, v) in chosen.iter().zip(shares) {
            candidates[k].free_space = v;
        }
    }
    let support = |c: &Candidate| match opts.ranking {
        Ranking::PlaneFit => c.plane_fit * match_weight(c.match_inliers) * (1.0 - c.free_space),
        Ranking::Fitness => c.fitness * c.match_inliers as f64,
    };
    let winner = chosen
        .iter()
        .copied()
        .max_by(|&a, &b| {
            let (x, y) = (&candidates[a], &candidates[b]);
            support(x)
                .total_cmp(&support(y))
                .then(x.fitness.total_cmp(&y.fitness))
                .then(y.rmse.total_cmp(&x.rmse))
                .then(b.cmp(&a))
        })
        .unwrap_or(0);
    timings.candidates = ms(t);
    Ok(Searched {
        voxel,
        tau,
        src_w,
        tgt_w,
        corr,
        candidates,
        winner,
        downsampled: [src_d.len(), tgt_d.len()],
    })
}
