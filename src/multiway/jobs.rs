//! The pairwise stage as self-contained jobs for other processes (a Ray task, a job array's
//! `d2reg batch`): both scans' files and everything that decides the result, so that any
//! process gives the edge the single-process run gives.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::{
    global_options, initial_of, pairs, prepare_scan, refinement, register_pair, Multiway,
    MultiwayOptions, PairEdge,
};
use crate::cloud::PointCloud;
use crate::error::Error;
use crate::global::GlobalScan;

/// A pose with its exact quaternion and translation (a 4x4 matrix would be re-orthonormalised
/// on the way back), so that a pairwise job registered elsewhere starts from the very pose the
/// single-process run starts from.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExactPose {
    /// Unit quaternion (x, y, z, w).
    pub rotation: [f64; 4],
    /// Translation.
    pub translation: [f64; 3],
}

impl From<&Isometry3<f64>> for ExactPose {
    fn from(t: &Isometry3<f64>) -> Self {
        let q = t.rotation.quaternion().coords;
        let v = t.translation.vector;
        Self {
            rotation: [q[0], q[1], q[2], q[3]],
            translation: [v[0], v[1], v[2]],
        }
    }
}

impl ExactPose {
    /// The isometry, bit for bit the one it was made from.
    pub fn isometry(&self) -> Isometry3<f64> {
        let [x, y, z, w] = self.rotation;
        let [tx, ty, tz] = self.translation;
        Isometry3::from_parts(
            nalgebra::Translation3::new(tx, ty, tz),
            nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(w, x, y, z)),
        )
    }
}

/// One pairwise registration as a self-contained job: both scans' files and everything that
/// decides the result, so that any process (a Ray task, a job array's `d2reg batch`) gives the
/// edge the single-process run gives ([`run_job`]).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PairJob {
    /// Target scan index.
    pub i: usize,
    /// Source scan index.
    pub j: usize,
    /// Index of the edge this job (re)computes in the run's edge list.
    pub edge: usize,
    /// The target scan's file.
    pub target: std::path::PathBuf,
    /// The source scan's file.
    pub source: std::path::PathBuf,
    /// Initial `T_i_j` (`None`: the global search).
    pub initial: Option<ExactPose>,
    /// Metric, as its name.
    pub metric: String,
    /// Backend, as its name.
    pub backend: String,
    /// Voxel of the scans' preparation.
    pub voxel: Option<f64>,
    /// Whether points at (0, 0, 0) are kept.
    pub keep_zeros: bool,
    /// Seed of the global search.
    pub seed: u64,
    /// First stage's correspondence distance (refinement rounds).
    pub initial_max_distance: Option<f64>,
}

/// The jobs of a run's pairwise stage over the scan files `paths` (in [`pairs`] order, edge
/// `k` for the k-th pair), for `opts` (whose loops, initial poses, preparation, metric, backend
/// and seed they carry). `scans` are the clouds of `paths` (only their bounds are used, for
/// `Loops::Overlap`).
pub fn jobs(
    paths: &[std::path::PathBuf],
    scans: &[PointCloud],
    opts: &MultiwayOptions,
) -> Result<Vec<PairJob>, Error> {
    let todo = pairs(scans, opts.loops, opts.initial_poses.as_deref())?;
    Ok(todo
        .into_iter()
        .enumerate()
        .map(|(edge, (i, j))| job(paths, i, j, edge, initial_of(opts, i, j), opts))
        .collect())
}

/// The jobs of a refinement round of `m` (see [`refinement`]).
pub fn refinement_jobs(
    paths: &[std::path::PathBuf],
    m: &Multiway,
    opts: &MultiwayOptions,
) -> (MultiwayOptions, Vec<PairJob>) {
    let r = refinement(m, opts);
    let jobs = r
        .pairs
        .iter()
        .map(|&(k, t)| {
            let e = &m.edges[k].edge;
            job(paths, e.i, e.j, k, Some(t), &r.options)
        })
        .collect();
    (r.options, jobs)
}

fn job(
    paths: &[std::path::PathBuf],
    i: usize,
    j: usize,
    edge: usize,
    initial: Option<Isometry3<f64>>,
    opts: &MultiwayOptions,
) -> PairJob {
    PairJob {
        i,
        j,
        edge,
        target: paths[i].clone(),
        source: paths[j].clone(),
        initial: initial.as_ref().map(ExactPose::from),
        metric: opts.registration.metric.to_string(),
        backend: match opts.registration.backend {
            crate::BackendChoice::Auto => "auto",
            crate::BackendChoice::Cpu => "cpu",
            crate::BackendChoice::Gpu => "gpu",
        }
        .into(),
        voxel: opts.preparation.voxel,
        keep_zeros: opts.preparation.keep_zeros,
        seed: opts.seed,
        initial_max_distance: opts.registration.initial_max_distance,
    }
}

/// Runs `job` in this process with `threads` threads: reads both scans, prepares them as
/// [`super::prepare_scans`] does and registers them ([`register_pair`]).
pub fn run_job(job: &PairJob, threads: Option<usize>) -> Result<PairEdge, Error> {
    run_jobs(std::slice::from_ref(job), threads)?
        .pop()
        .ok_or_else(|| Error::InvalidInput("a job gave no edge".into()))
}

/// Runs `jobs` in this process, in order, with `threads` threads, reading and preparing each
/// scan once however many of them name it. A Ray task or a `d2reg batch` shard given many
/// pairs then pays for preparing its scans (at most every scan once, as the single-process run
/// does, and holding them as it does), not for twice its pairs: on a 60-fragment 3DMatch scene
/// one job at a time prepares 3,540 scans for 1,770 pairs. Each edge is the one [`run_job`]
/// gives, since a prepared scan depends on its file and the job's preparation and metric only.
pub fn run_jobs(jobs: &[PairJob], threads: Option<usize>) -> Result<Vec<PairEdge>, Error> {
    crate::cpu::in_pool(threads, || {
        // Prepared scans, and the index of each (file, voxel, zeros, metric) among them.
        let mut prepared: Vec<PointCloud> = Vec::new();
        // Each prepared scan's part of the global search, made when a job first needs it.
        let mut global: Vec<Option<GlobalScan>> = Vec::new();
        let mut index = std::collections::HashMap::new();
        let mut edges = Vec::with_capacity(jobs.len());
        for job in jobs {
            let opts = job_options(job, threads)?;
            let mut slot = |path: &std::path::PathBuf| -> Result<usize, Error> {
                let key = (
                    path.clone(),
                    job.voxel.map(f64::to_bits),
                    job.keep_zeros,
                    job.metric.clone(),
                );
                if let Some(&k) = index.get(&key) {
                    return Ok(k);
                }
                let cloud = crate::io::read(path)?.cloud;
                prepared.push(prepare_scan(&cloud, &opts, &path.display().to_string())?);
                global.push(None);
                index.insert(key, prepared.len() - 1);
                Ok(prepared.len() - 1)
            };
            let (t, s) = (slot(&job.target)?, slot(&job.source)?);
            if job.initial.is_none() {
                for k in [t, s] {
                    if global[k].is_none() {
                        global[k] = Some(GlobalScan::new(&prepared[k], &global_options(&opts))?);
                    }
                }
            }
            let initial = job.initial.map(|p| p.isometry());
            let mut edge = register_pair(&prepared, &global, t, s, initial, &opts)?;
            edge.i = job.i;
            edge.j = job.j;
            edge.odometry = job.j == job.i + 1;
            edges.push(edge);
        }
        Ok(edges)
    })?
}

/// The options [`run_job`] registers `job` with.
fn job_options(job: &PairJob, threads: Option<usize>) -> Result<MultiwayOptions, Error> {
    let mut opts = MultiwayOptions::default();
    opts.preparation.voxel = job.voxel;
    opts.preparation.keep_zeros = job.keep_zeros;
    opts.seed = job.seed;
    opts.registration.metric = job
        .metric
        .parse()
        .map_err(|e: Error| e.context(format!("job metric {:?}", job.metric)))?;
    opts.registration.backend = job
        .backend
        .parse()
        .map_err(|e: Error| e.context(format!("job backend {:?}", job.backend)))?;
    opts.registration.threads = threads;
    opts.registration.initial_max_distance = job.initial_max_distance;
    Ok(opts)
}
