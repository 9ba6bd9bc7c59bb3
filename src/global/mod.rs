//! Global registration: an initial pose for inputs that are badly aligned (any rotation, large
//! offsets), followed by the ordinary refinement in the field.
//!
//! ```text
//! source, target ─ voxel downsample ─ normals (toward each cloud's centroid) ─┬─ FPFH ─ mutual NN ─ RANSAC (3-point Kabsch) ─┐
//!                                                                              └─ SO(3) grid scored in one batch on the field ┴─ candidates
//! candidates ─ coarse refinement on the downsampled clouds (parallel) ─ best fitness ─ refinement on the full clouds (register_with)
//! ```
//! The result says which stage produced the winning initial pose ([`InitialFrom`]).
//!
//! **Determinism.** Downsampling, normals and FPFH depend only on each point's neighbourhood;
//! RANSAC draws iteration `i` from ChaCha8 stream `i` of the seed; every parallel map is gathered
//! in order and every ranking breaks ties by index. So the same inputs, options and seed give
//! bit-identical results on the same backend, whatever the thread count of the CPU backend.

pub mod fpfh;
pub mod multistart;
pub mod ransac;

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

/// Downsampled points beyond which the global search warns that it will be slow. The default
/// voxel leaves about 1,400 points of a Stanford bunny scan (0.8 s for `register --global` on
/// bun315 → bun000, 2 cores) and 440 of the LiDAR pair; 7,000 bunny points took 4 s and 21,000
/// took 23 s.
pub const GLOBAL_POINTS_WARN: usize = 10_000;

pub use fpfh::{compute_fpfh, match_descriptors, Fpfh};
pub use multistart::{score_rotations, so3_grid};
pub use ransac::{ransac, Hypothesis, RansacOptions};

/// The most rotations [`GlobalOptions::rotations`] may ask for.
pub const MAX_GLOBAL_ROTATIONS: usize = 1 << 20;

/// The most samples [`GlobalOptions::ransac_iterations`] may ask for.
pub const MAX_RANSAC_ITERATIONS: usize = 100_000_000;

/// Which global searches run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GlobalMethod {
    /// Both; the better candidate wins.
    #[default]
    Both,
    /// FPFH + RANSAC only.
    FpfhRansac,
    /// The SO(3) multi-start only.
    Multistart,
}

impl std::str::FromStr for GlobalMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "both" => Ok(Self::Both),
            // `fpfh_ransac` is how the JSON and the text output name it.
            "fpfh" | "fpfh-ransac" | "fpfh_ransac" | "ransac" => Ok(Self::FpfhRansac),
            "multistart" => Ok(Self::Multistart),
            _ => Err(format!(
                "unknown global method '{s}' (expected both, fpfh or multistart)"
            )),
        }
    }
}

/// Which stage produced the initial pose of the refinement.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialFrom {
    /// FPFH correspondences and RANSAC.
    FpfhRansac,
    /// The SO(3) multi-start.
    Multistart,
}

/// Options of [`register_global`].
#[derive(Clone, Debug)]
pub struct GlobalOptions {
    /// The searches to run.
    pub method: GlobalMethod,
    /// Voxel size of the downsampled clouds the searches use; `None`: 1/50 of the target's
    /// bounding-box diagonal.
    pub voxel: Option<f64>,
    /// FPFH radius in voxels (Open3D's examples use 5).
    pub feature_radius_voxels: f64,
    /// RANSAC samples.
    pub ransac_iterations: usize,
    /// RANSAC inlier distance in voxels.
    pub inlier_distance_voxels: f64,
    /// Rotations of the multi-start grid.
    pub rotations: usize,
    /// Candidates kept from each search for the coarse refinement.
    pub candidates: usize,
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
            ransac_iterations: 20_000,
            inlier_distance_voxels: 1.5,
            rotations: 1024,
            candidates: 4,
            seed: 0,
            registration: RegistrationOptions::default(),
        }
    }
}

/// A candidate initial pose and what its coarse refinement gave.
#[derive(Clone, Debug, Serialize)]
pub struct Candidate {
    /// The search that proposed it.
    pub from: InitialFrom,
    /// Its pose before the coarse refinement.
    #[serde(serialize_with = "ser_iso")]
    pub proposed: Isometry3<f64>,
    /// RANSAC inliers, or the multi-start truncated cost.
    pub score: f64,
    /// Its pose after the coarse refinement.
    #[serde(serialize_with = "ser_iso")]
    pub refined: Isometry3<f64>,
    /// Fitness of the coarse refinement (share of downsampled source points matched).
    pub fitness: f64,
    /// RMSE of the coarse refinement.
    pub rmse: f64,
}

/// Milliseconds per part of [`register_global`].
#[derive(Clone, Debug, Default, Serialize)]
pub struct GlobalTimings {
    /// Downsampling and normals.
    pub preprocess: f64,
    /// FPFH descriptors and matching.
    pub features: f64,
    /// RANSAC.
    pub ransac: f64,
    /// The multi-start scoring.
    pub multistart: f64,
    /// Coarse refinement of the candidates.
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
    /// Every candidate, in the order proposed (RANSAC first).
    pub candidates: Vec<Candidate>,
    /// Index of the winner in `candidates`.
    pub winner: usize,
    /// FPFH correspondences found.
    pub correspondences: usize,
    /// Voxel size used.
    pub voxel: f64,
    /// Points of the downsampled source and target.
    pub downsampled: [usize; 2],
    /// Timings (ms).
    pub timings: GlobalTimings,
}

fn ser_iso<S: serde::Serializer>(t: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
    se3::to_matrix(t).serialize(s)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The downsampled cloud the global searches use: voxel centroids with PCA normals pointed
/// toward the cloud's centroid. That orientation moves with the cloud, so both clouds of a pair
/// get the same convention however they are posed (the sign matters to FPFH and is irrelevant
/// to the plane metric).
pub fn prepare_features_cloud(cloud: &PointCloud, voxel: f64) -> Result<PointCloud, Error> {
    let mut d = voxel_downsample(cloud, voxel)?;
    let c = d.centroid().unwrap_or(Vec3::ZERO).as_dvec3() + d.origin();
    estimate_normals(
        &mut d,
        &NormalOptions {
            neighborhood: Neighborhood::Auto,
            orientation: crate::preprocess::Orientation::Viewpoint(c),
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

/// Registers `source` to `target` without an initial guess: FPFH + RANSAC and/or the SO(3)
/// multi-start propose candidates, each is refined coarsely on the downsampled clouds (the one
/// with the highest fitness wins), and the winner is refined on the full clouds with
/// `opts.registration` through `backend`. The target must carry what the metric needs (see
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
    // Every part (features, RANSAC, scoring, candidates, refinement) on one pool of
    // `opts.registration.threads`.
    crate::cpu::in_pool(opts.registration.threads, || {
        register_global_here(backend, source, target, opts)
    })?
}

fn register_global_here(
    backend: &mut dyn Backend,
    source: &PointCloud,
    target: &PointCloud,
    opts: &GlobalOptions,
) -> Result<GlobalRegistration, Error> {
    let t_total = Instant::now();
    let mut timings = GlobalTimings::default();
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
    if opts.candidates == 0 {
        return Err(Error::InvalidInput(
            "global registration needs at least 1 candidate per search".into(),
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
    ] {
        if v > most {
            return Err(Error::InvalidInput(format!(
                "global {name}: {v} asked, at most {most}"
            )));
        }
    }
    crate::registration::check_cloud(source, "source")?;
    crate::registration::check_cloud(target, "target")?;
    let voxel = match opts.voxel {
        Some(v) if v > 0.0 && v.is_finite() => v,
        Some(v) => {
            return Err(Error::InvalidInput(format!(
                "global voxel size must be positive, got {v}"
            )))
        }
        None => {
            let (lo, hi) = target.bounds().unwrap_or_default();
            (hi - lo).length() as f64 / 50.0
        }
    };
    let t = Instant::now();
    let src_d = prepare_features_cloud(source, voxel)?;
    let tgt_d = prepare_features_cloud(target, voxel)?;
    crate::registration::check_cloud(&src_d, "downsampled source")?;
    crate::registration::check_cloud(&tgt_d, "downsampled target")?;
    timings.preprocess = ms(t);
    // The default voxel leaves a few thousand points; the features, their matching and the
    // multi-start scoring grow with the count (superlinearly for the features, whose radius is
    // a number of voxels), so a tiny voxel is slow without being wrong: say so up front.
    let most = src_d.len().max(tgt_d.len());
    if most > GLOBAL_POINTS_WARN {
        log::warn!(
            "global search on {} source and {} target points (voxel {voxel}): this can take \
             a long time; a larger global voxel (default: 1/50 of the target's diagonal) is \
             faster",
            src_d.len(),
            tgt_d.len()
        );
    }

    let mut proposals: Vec<(InitialFrom, Isometry3<f64>, f64)> = Vec::new();
    let mut correspondences = 0;
    if opts.method != GlobalMethod::Multistart {
        let t = Instant::now();
        let radius = (opts.feature_radius_voxels * voxel) as f32;
        let fs = compute_fpfh(&src_d, radius, 100)?;
        let ft = compute_fpfh(&tgt_d, radius, 100)?;
        let corr = match_descriptors(&fs, &ft, 30);
        correspondences = corr.len();
        timings.features = ms(t);
        let t = Instant::now();
        let hyps = ransac(
            &world_points(&src_d),
            &world_points(&tgt_d),
            &corr,
            &RansacOptions {
                iterations: opts.ransac_iterations,
                inlier_distance: opts.inlier_distance_voxels * voxel,
                edge_similarity: 0.9,
                min_edge: 2.0 * voxel,
                seed: opts.seed,
                keep: opts.candidates,
            },
        )?;
        timings.ransac = ms(t);
        log::debug!(
            "global: {} correspondences, {} RANSAC hypotheses",
            corr.len(),
            hyps.len()
        );
        proposals.extend(
            hyps.into_iter()
                .map(|h| (InitialFrom::FpfhRansac, h.transform, h.inliers as f64)),
        );
    }
    if opts.method != GlobalMethod::FpfhRansac {
        let t = Instant::now();
        let (lo, hi) = tgt_d.bounds().unwrap_or_default();
        let extent = (hi - lo).length() as f64;
        let cs = src_d.centroid().unwrap_or(Vec3::ZERO);
        let data: Vec<Vec3> = src_d.positions().iter().map(|p| *p - cs).collect();
        let model = Arc::new(Model::from_cloud(&tgt_d)?);
        let scored = score_rotations(
            backend,
            model,
            &data,
            world_centroid(&src_d),
            world_centroid(&tgt_d),
            &so3_grid(opts.rotations.max(1)),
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

    // Coarse refinement of every candidate on the downsampled clouds, in parallel, with the
    // point-to-plane metric and a common final distance so that fitness values compare.
    let t = Instant::now();
    let coarse_opts = RegistrationOptions {
        metric: Metric::Plane,
        max_distance: Some(1.5 * voxel),
        max_field_bytes: opts.registration.max_field_bytes,
        ..Default::default()
    };
    let prepared = Prepared::new(backend, &src_d, &tgt_d, &coarse_opts)?;
    let refined: Vec<Result<Registration, Error>> = proposals
        .par_iter()
        .map(|(_, init, _)| prepared.register(init))
        .collect();
    let mut candidates = Vec::with_capacity(proposals.len());
    for ((from, proposed, score), r) in proposals.into_iter().zip(refined) {
        let r = r?;
        candidates.push(Candidate {
            from,
            proposed,
            score,
            refined: r.transform,
            fitness: r.fitness,
            rmse: r.rmse,
        });
    }
    let winner = (0..candidates.len())
        .max_by(|&a, &b| {
            let (x, y) = (&candidates[a], &candidates[b]);
            x.fitness
                .total_cmp(&y.fitness)
                .then(y.rmse.total_cmp(&x.rmse))
                .then(b.cmp(&a))
        })
        .unwrap_or(0);
    timings.candidates = ms(t);

    let t = Instant::now();
    let initial = candidates[winner].refined;
    let ropts = RegistrationOptions {
        initial,
        ..opts.registration.clone()
    };
    let registration = register_with(backend, source, target, &ropts)?;
    timings.refine = ms(t);
    timings.total = ms(t_total);
    Ok(GlobalRegistration {
        registration,
        initial_from: candidates[winner].from,
        initial,
        candidates,
        winner,
        correspondences,
        voxel,
        downsampled: [src_d.len(), tgt_d.len()],
        timings,
    })
}
