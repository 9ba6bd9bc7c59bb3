//! The paper's evaluation grid: σ_depth ∈ {0.2, 0.4, 1.0} m × σ_image ∈ {0.05, 0.1, 0.2}, the
//! errors of the relative poses to camera 0 after M = 250, 500, 750, 1000 steps (checkpoints of
//! one 1000-step run per seed), for the particle filter with and without the three-camera
//! constraint, the maximum-likelihood estimator, and the weighted Kabsch start it refines.

use rayon::prelude::*;
use serde::Serialize;

use super::error::CamerasError;
use super::eval::{mean_error, PoseError};
use super::filter::{FilterOptions, LikelihoodEngine, ParticleFilter};
use super::ml::{self, MlOptions};
use super::sensor::Noise;
use super::sim::{simulate, SimOptions};

/// The paper's σ_depth values, metres.
pub const SIGMA_DEPTHS: [f64; 3] = [0.2, 0.4, 1.0];
/// The paper's σ_image values.
pub const SIGMA_IMAGES: [f64; 3] = [0.05, 0.1, 0.2];
/// The paper's checkpoints, steps.
pub const CHECKPOINTS: [usize; 4] = [250, 500, 750, 1000];

/// What to run.
///
/// `#[non_exhaustive]`: outside d2reg start from `TableOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub struct TableOptions {
    /// Seeds per cell for the two filters (seeds 1..=K).
    pub filter_seeds: usize,
    /// Seeds per cell for ML and Kabsch (seeds 1..=K; the first `filter_seeds` are the filters').
    pub ml_seeds: usize,
    /// Particles per pair.
    pub particles: usize,
    /// σ_depth values.
    pub sigma_depths: Vec<f64>,
    /// σ_image values.
    pub sigma_images: Vec<f64>,
    /// Checkpoints (steps); the run is as long as the largest.
    pub checkpoints: Vec<usize>,
}

impl Default for TableOptions {
    fn default() -> Self {
        Self {
            filter_seeds: 5,
            ml_seeds: 20,
            particles: 2000,
            sigma_depths: SIGMA_DEPTHS.to_vec(),
            sigma_images: SIGMA_IMAGES.to_vec(),
            checkpoints: CHECKPOINTS.to_vec(),
        }
    }
}

crate::options::setters!(TableOptions {
    filter_seeds: usize,
    ml_seeds: usize,
    particles: usize,
    sigma_depths: Vec<f64>,
    sigma_images: Vec<f64>,
    checkpoints: Vec<usize>,
} optional {
});

/// The estimators of the table.
pub const ESTIMATORS: [&str; 4] = ["pf", "pf_no_constraint", "ml", "kabsch"];

/// One estimator's errors in one cell at one checkpoint, over seeds.
#[derive(Clone, Debug, Serialize)]
pub struct CellResult {
    /// `pf`, `pf_no_constraint`, `ml` or `kabsch`.
    pub estimator: String,
    /// σ_depth, metres.
    pub sigma_depth: f64,
    /// σ_image.
    pub sigma_image: f64,
    /// Steps.
    pub steps: usize,
    /// Per seed: the mean over cameras j ≥ 1 of the errors of `⁰T_j` (`None` where a pose was
    /// not estimated yet).
    pub per_seed: Vec<Option<PoseError>>,
    /// Median over seeds of the position error, mm.
    pub median_position_mm: f64,
    /// Median over seeds of the z-axis error, degrees.
    pub median_z_axis_deg: f64,
    /// Smallest and largest position error over seeds, mm.
    pub range_position_mm: [f64; 2],
    /// Smallest and largest z-axis error over seeds, degrees.
    pub range_z_axis_deg: [f64; 2],
    /// Mean wall time per step (filters) or per solve (ML, Kabsch), milliseconds.
    pub ms: f64,
}

fn median(v: Vec<f64>) -> f64 {
    crate::stats::median(v).unwrap_or(f64::NAN)
}

fn summarise(
    estimator: &str,
    noise: Noise,
    steps: usize,
    per_seed: Vec<Option<PoseError>>,
    ms: f64,
) -> CellResult {
    let pos: Vec<f64> = per_seed.iter().flatten().map(|e| e.position_mm).collect();
    let z: Vec<f64> = per_seed.iter().flatten().map(|e| e.z_axis_deg).collect();
    let range = |v: &[f64]| {
        [
            v.iter().cloned().fold(f64::INFINITY, f64::min),
            v.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        ]
    };
    CellResult {
        estimator: estimator.into(),
        sigma_depth: noise.sigma_depth,
        sigma_image: noise.sigma_image,
        steps,
        range_position_mm: range(&pos),
        range_z_axis_deg: range(&z),
        median_position_mm: median(pos),
        median_z_axis_deg: median(z),
        per_seed,
        ms,
    }
}

/// The errors of one seed's run: per estimator, per checkpoint; and the time.
struct SeedRun {
    errors: Vec<Vec<Option<PoseError>>>,
    ms: Vec<f64>,
}

fn run_seed(
    noise: Noise,
    seed: u64,
    opts: &TableOptions,
    with_filters: bool,
) -> Result<SeedRun, CamerasError> {
    let steps = opts.checkpoints.iter().copied().max().unwrap_or(0);
    let (obs, truth) = simulate(&SimOptions { steps, noise, seed })?;
    let mut errors = vec![vec![None; opts.checkpoints.len()]; ESTIMATORS.len()];
    let mut ms = vec![0.0; ESTIMATORS.len()];
    // Rows up to each checkpoint (rows are the steps at which someone saw the object).
    let rows_before = |m: usize| obs.steps.iter().take_while(|&&s| (s as usize) < m).count();
    if with_filters {
        for (e, beta) in [(0usize, 0.01), (1, 0.0)] {
            let fo = FilterOptions {
                particles: opts.particles,
                beta,
                noise,
                seed,
                ..Default::default()
            };
            let mut pf = ParticleFilter::new(obs.n_cameras, fo, LikelihoodEngine::Cpu)?;
            let t0 = std::time::Instant::now();
            let mut done = 0;
            for (c, &m) in opts.checkpoints.iter().enumerate() {
                let upto = rows_before(m);
                for row in &obs.at[done..upto] {
                    pf.step(row)?;
                }
                done = upto;
                errors[e][c] = mean_error(&pf.poses_from_zero(), &truth);
            }
            ms[e] = t0.elapsed().as_secs_f64() * 1e3 / obs.at.len().max(1) as f64;
        }
    }
    let mo = MlOptions {
        noise,
        ..Default::default()
    };
    for (c, &m) in opts.checkpoints.iter().enumerate() {
        let part = obs.first(rows_before(m));
        let t0 = std::time::Instant::now();
        let init = ml::initial_poses(&part, &noise);
        let t1 = std::time::Instant::now();
        let Ok(init) = init else { continue };
        let sol = ml::refine(&part, &init, &mo);
        let t2 = std::time::Instant::now();
        errors[3][c] = mean_error(&init.iter().map(|p| Some(*p)).collect::<Vec<_>>(), &truth);
        if let Ok(sol) = sol {
            errors[2][c] = mean_error(
                &sol.poses.iter().map(|p| Some(*p)).collect::<Vec<_>>(),
                &truth,
            );
        }
        if c + 1 == opts.checkpoints.len() {
            ms[3] = (t1 - t0).as_secs_f64() * 1e3;
            ms[2] = (t2 - t0).as_secs_f64() * 1e3;
        }
    }
    Ok(SeedRun { errors, ms })
}

/// Runs the grid: every cell, every seed (in parallel over seeds), every estimator. `progress`
/// is called after each cell with (cells done, cells).
///
/// # Errors
/// Those of the simulator and the estimators (options out of range).
pub fn run_table(
    opts: &TableOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<CellResult>, CamerasError> {
    let seeds = opts.filter_seeds.max(opts.ml_seeds);
    let cells: Vec<Noise> = opts
        .sigma_depths
        .iter()
        .flat_map(|&sd| {
            opts.sigma_images.iter().map(move |&si| Noise {
                sigma_image: si,
                sigma_depth: sd,
            })
        })
        .collect();
    let mut out = Vec::new();
    for (k, &noise) in cells.iter().enumerate() {
        let runs: Vec<SeedRun> = (1..=seeds as u64)
            .into_par_iter()
            .map(|seed| run_seed(noise, seed, opts, seed as usize <= opts.filter_seeds))
            .collect::<Result<_, _>>()?;
        for (e, name) in ESTIMATORS.iter().enumerate() {
            let used: Vec<&SeedRun> = runs
                .iter()
                .enumerate()
                .filter(|(s, _)| e >= 2 || *s < opts.filter_seeds)
                .filter(|(s, _)| e < 2 || *s < opts.ml_seeds)
                .map(|(_, r)| r)
                .collect();
            if used.is_empty() {
                continue;
            }
            let ms = used.iter().map(|r| r.ms[e]).sum::<f64>() / used.len() as f64;
            for (c, &m) in opts.checkpoints.iter().enumerate() {
                let per: Vec<Option<PoseError>> = used.iter().map(|r| r.errors[e][c]).collect();
                out.push(summarise(name, noise, m, per, ms));
            }
        }
        progress(k + 1, cells.len());
    }
    Ok(out)
}
