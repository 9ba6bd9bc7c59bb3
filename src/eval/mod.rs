//! The 3DMatch registration benchmark protocol (Zeng et al., CVPR 2017), over any directory in
//! its layout, so that a user can reproduce the numbers on the scenes in `shared/data` or on
//! the whole benchmark:
//!
//! ```text
//! DIR/fragments/<scene>/cloud_bin_<k>.ply
//! DIR/benchmarks/<3DMatch|3DLoMatch>/<scene>/gt.log   (and gt.info, optional)
//! ```
//!
//! Each `gt.log` pair `(i, j)` registers source `cloud_bin_j` to target `cloud_bin_i` with
//! [`crate::global::register_global_unprepared`] (no initial pose; the target prepared beside
//! the search, as `d2reg register --global` does). A pair **succeeds** when the rotation error is at most 15° and
//! the translation error at most 30 cm (the registration recall of Deep Global Registration,
//! Predator and GeoTransformer). Beside it, the original protocol's criterion: with
//! `E = T_gt⁻¹ T_est`, `e = (t_E, q_E)` (translation and the vector part of E's unit
//! quaternion), the RMSE `√(eᵀ Σ e / Σ₀₀)` over the pair's information matrix `Σ` from
//! `gt.info` (`Σ₀₀` is its point count), a success at most 0.2 m. The matches are rated
//! against the ground truth too: the share of them that the true pose maps within 10 cm
//! (the benchmark's inlier ratio).
//!
//! Times are everything but reading the files: the target's normals and curvatures, the
//! global search and the refinement.

pub mod gtlog;

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Isometry3, UnitQuaternion};
use serde::Serialize;
use thiserror::Error;

use crate::backend::Backend;
use crate::error::Error;
use crate::global::{register_global_unprepared, GlobalOptions, GlobalTimings, InitialFrom};
use crate::stats::median;
pub use gtlog::{read_gt_info, read_gt_log, GtInfo, GtPair};

/// Errors of the benchmark's files and layout, each naming the file (and line).
#[derive(Debug, Error)]
pub enum EvalError {
    /// A file could not be read.
    #[error("{file}: {message}")]
    Io {
        /// The file.
        file: String,
        /// What failed.
        message: String,
    },
    /// A malformed line of a `gt.log` or `gt.info`.
    #[error("{file}:{line}: {problem}")]
    Parse {
        /// The file.
        file: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong, with the value.
        problem: String,
    },
    /// A pair list without pairs.
    #[error("{file}: no pairs in this file")]
    Empty {
        /// The file.
        file: String,
    },
    /// A fragment that a pair names is not there.
    #[error("{file}: missing, and pair ({i}, {j}) of {list} names it")]
    MissingFragment {
        /// The fragment file looked for.
        file: String,
        /// The pair's target index.
        i: usize,
        /// The pair's source index.
        j: usize,
        /// The `gt.log` that lists the pair.
        list: String,
    },
    /// The directory is not in the benchmark's layout, or the filters leave nothing.
    #[error("{dir}: {why}")]
    Layout {
        /// The directory.
        dir: String,
        /// What is missing.
        why: String,
    },
}

/// The two pair lists of the benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Benchmark {
    /// Pairs overlapping by more than 30%.
    #[serde(rename = "3DMatch")]
    ThreeDMatch,
    /// Pairs overlapping by 10-30%.
    #[serde(rename = "3DLoMatch")]
    ThreeDLoMatch,
}

impl Benchmark {
    /// The folder name under `benchmarks/`.
    pub fn dir_name(self) -> &'static str {
        match self {
            Self::ThreeDMatch => "3DMatch",
            Self::ThreeDLoMatch => "3DLoMatch",
        }
    }
}

impl std::fmt::Display for Benchmark {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.dir_name())
    }
}

/// Success thresholds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Criteria {
    /// Largest rotation error of a success, degrees.
    pub rotation_deg: f64,
    /// Largest translation error of a success, metres.
    pub translation: f64,
    /// Largest RMSE of a success under the original protocol, metres.
    pub rmse: f64,
    /// Distance within which the true pose maps a correct match, metres.
    pub match_inlier: f64,
}

impl Default for Criteria {
    fn default() -> Self {
        Self {
            rotation_deg: 15.0,
            translation: 0.3,
            rmse: 0.2,
            match_inlier: 0.1,
        }
    }
}

/// Rotation error (degrees) and translation error between an estimate and the ground truth:
/// `arccos((tr(R_gtᵀ R) − 1)/2)` and `‖t − t_gt‖`.
pub fn pose_errors(estimate: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    let r = truth.rotation.inverse() * estimate.rotation;
    let te = (estimate.translation.vector - truth.translation.vector).norm();
    (r.angle().to_degrees(), te)
}

/// The original protocol's RMSE of an estimate (see the module docs).
pub fn protocol_rmse(
    estimate: &Isometry3<f64>,
    truth: &Isometry3<f64>,
    information: &[[f64; 6]; 6],
) -> f64 {
    let e = truth.inverse() * estimate;
    let q: UnitQuaternion<f64> = e.rotation;
    // The quaternion with w ≥ 0, so that a small error has a small vector part.
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    let v = [
        e.translation.vector.x,
        e.translation.vector.y,
        e.translation.vector.z,
        s * q.i,
        s * q.j,
        s * q.k,
    ];
    let mut p = 0.0;
    for (a, row) in information.iter().enumerate() {
        for (b, x) in row.iter().enumerate() {
            p += v[a] * x * v[b];
        }
    }
    let n = information[0][0];
    if n > 0.0 {
        (p / n).max(0.0).sqrt()
    } else {
        f64::NAN
    }
}

/// One pair to register.
#[derive(Clone, Debug, PartialEq)]
pub struct PairSpec {
    /// The scene (folder name).
    pub scene: String,
    /// The pair list it comes from.
    pub benchmark: Benchmark,
    /// Target fragment index.
    pub i: usize,
    /// Source fragment index.
    pub j: usize,
    /// `T_target_source`.
    pub truth: Isometry3<f64>,
    /// The pair's information matrix, when `gt.info` has it.
    pub information: Option<[[f64; 6]; 6]>,
    /// Source fragment file.
    pub source: PathBuf,
    /// Target fragment file.
    pub target: PathBuf,
}

/// Which pairs [`discover`] lists.
#[derive(Clone, Debug, Default)]
pub struct Selection {
    /// Pair lists (empty: both).
    pub benchmarks: Vec<Benchmark>,
    /// Scenes by folder name (empty: every scene).
    pub scenes: Vec<String>,
    /// At most this many pairs per scene and list, spread evenly over the list (reproducible
    /// subsets); `None`: all.
    pub limit: Option<usize>,
}

fn subdirs(dir: &Path) -> Result<Vec<String>, EvalError> {
    let rd = std::fs::read_dir(dir).map_err(|e| EvalError::Io {
        file: dir.display().to_string(),
        message: e.to_string(),
    })?;
    let mut out: Vec<String> = rd
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().to_str().map(str::to_owned))
        .collect();
    out.sort();
    Ok(out)
}

/// Lists the pairs of `dir` (the layout of the module docs) that `selection` asks for, each
/// checked to have its two fragments, in order: list, scene, `gt.log` order.
///
/// # Errors
/// [`EvalError::Layout`] when `benchmarks/` is missing, an asked-for scene or list is not
/// there, or nothing is left; the errors of [`read_gt_log`] and [`read_gt_info`]; and
/// [`EvalError::MissingFragment`] for a fragment a pair names that is not there.
pub fn discover(dir: impl AsRef<Path>, selection: &Selection) -> Result<Vec<PairSpec>, EvalError> {
    let dir = dir.as_ref();
    let layout = |why: String| EvalError::Layout {
        dir: dir.display().to_string(),
        why,
    };
    let bench_dir = dir.join("benchmarks");
    if !bench_dir.is_dir() {
        return Err(layout(
            "no benchmarks/ folder (expected benchmarks/<3DMatch|3DLoMatch>/<scene>/gt.log \
             and fragments/<scene>/cloud_bin_<k>.ply)"
                .into(),
        ));
    }
    let lists = if selection.benchmarks.is_empty() {
        vec![Benchmark::ThreeDMatch, Benchmark::ThreeDLoMatch]
    } else {
        selection.benchmarks.clone()
    };
    let mut out = Vec::new();
    for b in lists {
        let bdir = bench_dir.join(b.dir_name());
        if !bdir.is_dir() {
            if selection.benchmarks.is_empty() {
                continue;
            }
            return Err(layout(format!("no benchmarks/{} folder", b.dir_name())));
        }
        let present = subdirs(&bdir)?;
        for s in &selection.scenes {
            if !present.contains(s) {
                return Err(layout(format!(
                    "scene '{s}' is not in benchmarks/{} (it has: {})",
                    b.dir_name(),
                    present.join(", ")
                )));
            }
        }
        for scene in present {
            if !selection.scenes.is_empty() && !selection.scenes.contains(&scene) {
                continue;
            }
            let log = bdir.join(&scene).join("gt.log");
            let pairs = read_gt_log(&log)?;
            let info_path = bdir.join(&scene).join("gt.info");
            let infos = if info_path.is_file() {
                read_gt_info(&info_path)?
            } else {
                Vec::new()
            };
            let chosen: Vec<&GtPair> = match selection.limit {
                Some(n) if n < pairs.len() => (0..n).map(|k| &pairs[k * pairs.len() / n]).collect(),
                _ => pairs.iter().collect(),
            };
            for p in chosen {
                let frag = |k: usize| {
                    dir.join("fragments")
                        .join(&scene)
                        .join(format!("cloud_bin_{k}.ply"))
                };
                let (source, target) = (frag(p.j), frag(p.i));
                for f in [&source, &target] {
                    if !f.is_file() {
                        return Err(EvalError::MissingFragment {
                            file: f.display().to_string(),
                            i: p.i,
                            j: p.j,
                            list: log.display().to_string(),
                        });
                    }
                }
                out.push(PairSpec {
                    scene: scene.clone(),
                    benchmark: b,
                    i: p.i,
                    j: p.j,
                    truth: p.transform,
                    information: infos
                        .iter()
                        .find(|x| x.i == p.i && x.j == p.j)
                        .map(|x| x.information),
                    source,
                    target,
                });
            }
        }
    }
    if out.is_empty() {
        return Err(layout("no pairs selected".into()));
    }
    Ok(out)
}

/// What one pair gave.
#[derive(Clone, Debug, Serialize)]
pub struct PairResult {
    /// The scene.
    pub scene: String,
    /// The pair list.
    pub benchmark: Benchmark,
    /// Target fragment index.
    pub i: usize,
    /// Source fragment index.
    pub j: usize,
    /// Rotation error and translation error within the thresholds.
    pub success: bool,
    /// Rotation error, degrees.
    pub rotation_error_deg: f64,
    /// Translation error, metres.
    pub translation_error: f64,
    /// The original protocol's RMSE, when `gt.info` has the pair.
    pub rmse: Option<f64>,
    /// Everything but reading the files, ms.
    pub time_ms: f64,
    /// The stage that produced the initial pose.
    pub initial_from: Option<InitialFrom>,
    /// [`crate::global::GlobalRegistration::confidence`].
    pub confidence: f64,
    /// FPFH matches used.
    pub matches: usize,
    /// Share of the matches that the true pose maps within [`Criteria::match_inlier`].
    pub match_inlier_ratio: f64,
    /// The estimate, `T_target_source`, row-major.
    pub transform: [[f64; 4]; 4],
    /// Voxel of the global search.
    pub voxel: f64,
    /// For each candidate of the global search (in its order): which search proposed it,
    /// whether its proposed pose is within the success thresholds, whether it was refined and
    /// its coarse fitness. Tells a failure of the estimators (no right candidate) from one of
    /// the verification (a right one lost).
    pub candidates: Vec<CandidateCheck>,
    /// Milliseconds per part of the global search.
    pub global_timings: Option<GlobalTimings>,
    /// The error, for a pair that failed to run (counted as a failure).
    pub error: Option<String>,
}

/// A global candidate checked against the ground truth.
#[derive(Clone, Debug, Serialize)]
pub struct CandidateCheck {
    /// The search that proposed it.
    pub from: InitialFrom,
    /// Its proposed pose is within the thresholds.
    pub right: bool,
    /// Truncated cost in the field (lower is better).
    pub verified_cost: f64,
    /// Whether it was refined coarsely.
    pub refined: bool,
    /// Its coarsely refined pose is within the thresholds.
    pub refined_right: bool,
    /// Coarse fitness (0 if not refined).
    pub fitness: f64,
    /// FPFH matches within the inlier distance at the refined pose.
    pub match_inliers: usize,
    /// [`crate::global::Candidate::proposed_fit`].
    pub proposed_fit: f64,
    /// [`crate::global::Candidate::plane_fit`] (0 if not refined).
    pub plane_fit: f64,
    /// [`crate::global::Candidate::free_space`] (0 if not refined or not tested).
    pub free_space: f64,
    /// Its coarsely refined pose (the proposed one if not refined), `T_target_source`,
    /// row-major.
    pub transform: [[f64; 4]; 4],
}

/// Registers one pair as the module docs describe.
///
/// # Errors
/// Only reading the fragments: a registration that fails is a failed pair, with its error.
pub fn evaluate_pair(
    backend: &mut dyn Backend,
    pair: &PairSpec,
    opts: &GlobalOptions,
    criteria: &Criteria,
) -> Result<PairResult, Error> {
    let source = crate::io::read(&pair.source)?.cloud;
    let target = crate::io::read(&pair.target)?.cloud;
    let t = Instant::now();
    // The target's preparation for the final refinement runs beside the search.
    let run = register_global_unprepared(backend, &source, &target, opts).map(|(g, _)| g);
    let time_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut out = PairResult {
        scene: pair.scene.clone(),
        benchmark: pair.benchmark,
        i: pair.i,
        j: pair.j,
        success: false,
        rotation_error_deg: f64::NAN,
        translation_error: f64::NAN,
        rmse: None,
        time_ms,
        initial_from: None,
        confidence: 0.0,
        matches: 0,
        match_inlier_ratio: 0.0,
        transform: crate::se3::to_matrix(&Isometry3::identity()),
        voxel: 0.0,
        candidates: Vec::new(),
        global_timings: None,
        error: None,
    };
    match run {
        Ok(g) => {
            let est = g.registration.transform;
            let (re, te) = pose_errors(&est, &pair.truth);
            out.success = re <= criteria.rotation_deg && te <= criteria.translation;
            out.rotation_error_deg = re;
            out.translation_error = te;
            out.rmse = pair
                .information
                .as_ref()
                .map(|info| protocol_rmse(&est, &pair.truth, info));
            out.initial_from = Some(g.initial_from);
            out.confidence = g.confidence;
            out.matches = g.match_points.len();
            let d2 = criteria.match_inlier * criteria.match_inlier;
            let good = g
                .match_points
                .iter()
                .filter(|[s, t]| (pair.truth * s - t).norm_squared() <= d2)
                .count();
            out.match_inlier_ratio = good as f64 / g.match_points.len().max(1) as f64;
            out.transform = crate::se3::to_matrix(&est);
            out.voxel = g.voxel;
            out.candidates = g
                .candidates
                .iter()
                .map(|c| {
                    let (re, te) = pose_errors(&c.proposed, &pair.truth);
                    let (rr, tr) = pose_errors(&c.refined, &pair.truth);
                    CandidateCheck {
                        refined_right: rr <= criteria.rotation_deg && tr <= criteria.translation,
                        from: c.from,
                        right: re <= criteria.rotation_deg && te <= criteria.translation,
                        verified_cost: c.verified_cost,
                        refined: c.refined_coarsely,
                        fitness: c.fitness,
                        match_inliers: c.match_inliers,
                        proposed_fit: c.proposed_fit,
                        plane_fit: c.plane_fit,
                        free_space: c.free_space,
                        transform: crate::se3::to_matrix(&c.refined),
                    }
                })
                .collect();
            out.global_timings = Some(g.timings.clone());
        }
        Err(e) => out.error = Some(e.to_string()),
    }
    Ok(out)
}

/// The results of one scene and list, or of one list over all scenes (`scene` = "all").
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// The scene, or "all".
    pub scene: String,
    /// The pair list.
    pub benchmark: Benchmark,
    /// Pairs run.
    pub pairs: usize,
    /// Successes.
    pub successes: usize,
    /// Registration recall, successes / pairs.
    pub recall: f64,
    /// Share of the pairs with information matrices whose protocol RMSE is within the
    /// threshold (`None` without `gt.info`).
    pub rmse_recall: Option<f64>,
    /// Median rotation error of the successes, degrees.
    pub median_rotation_error_deg: Option<f64>,
    /// Median translation error of the successes, metres.
    pub median_translation_error: Option<f64>,
    /// Median time per pair, ms.
    pub median_time_ms: f64,
    /// Median share of correct matches.
    pub median_match_inlier_ratio: f64,
    /// Pairs that failed to run.
    pub errors: usize,
}

fn summary(scene: &str, benchmark: Benchmark, rs: &[&PairResult], criteria: &Criteria) -> Summary {
    let successes: Vec<&&PairResult> = rs.iter().filter(|r| r.success).collect();
    let with_info: Vec<f64> = rs.iter().filter_map(|r| r.rmse).collect();
    let rmse_recall = (!with_info.is_empty()).then(|| {
        with_info.iter().filter(|&&x| x <= criteria.rmse).count() as f64 / with_info.len() as f64
    });
    Summary {
        scene: scene.into(),
        benchmark,
        pairs: rs.len(),
        successes: successes.len(),
        recall: successes.len() as f64 / rs.len().max(1) as f64,
        rmse_recall,
        median_rotation_error_deg: median(successes.iter().map(|r| r.rotation_error_deg).collect()),
        median_translation_error: median(successes.iter().map(|r| r.translation_error).collect()),
        median_time_ms: median(rs.iter().map(|r| r.time_ms).collect()).unwrap_or(0.0),
        median_match_inlier_ratio: median(rs.iter().map(|r| r.match_inlier_ratio).collect())
            .unwrap_or(0.0),
        errors: rs.iter().filter(|r| r.error.is_some()).count(),
    }
}

/// Summaries per list and scene, then per list over every scene (`scene` = "all").
pub fn summarize(results: &[PairResult], criteria: &Criteria) -> Vec<Summary> {
    let mut out = Vec::new();
    for b in [Benchmark::ThreeDMatch, Benchmark::ThreeDLoMatch] {
        let of_b: Vec<&PairResult> = results.iter().filter(|r| r.benchmark == b).collect();
        if of_b.is_empty() {
            continue;
        }
        let mut scenes: Vec<&str> = of_b.iter().map(|r| r.scene.as_str()).collect();
        scenes.dedup();
        for s in scenes {
            let rs: Vec<&PairResult> = of_b.iter().copied().filter(|r| r.scene == s).collect();
            out.push(summary(s, b, &rs, criteria));
        }
        out.push(summary("all", b, &of_b, criteria));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, Vector3};

    fn info(n: f64) -> [[f64; 6]; 6] {
        let mut m = [[0.0; 6]; 6];
        for (k, row) in m.iter_mut().enumerate() {
            row[k] = if k < 3 { n } else { 0.25 * n };
        }
        m
    }

    #[test]
    fn protocol_rmse_of_a_translation_is_its_length() {
        let gt = Isometry3::from_parts(
            Translation3::new(0.3, -0.1, 2.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.2, 0.5, -0.3)),
        );
        // The error E = gt⁻¹ est is a pure translation d.
        let d = Vector3::new(0.03, -0.04, 0.12);
        let est = gt * Translation3::from(d);
        let r = protocol_rmse(&est, &gt, &info(5000.0));
        assert!((r - d.norm()).abs() < 1e-12, "{r}");
        assert!(protocol_rmse(&gt, &gt, &info(10.0)) < 1e-12);
        // A rotation by θ about z: vector part sin(θ/2), weighted 1/4 here.
        let th = 0.2f64;
        let est = gt * UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, th));
        let r = protocol_rmse(&est, &gt, &info(5000.0));
        assert!((r - 0.5 * (th / 2.0).sin()).abs() < 1e-12, "{r}");
    }

    #[test]
    fn pose_errors_measure_rotation_and_translation() {
        let gt = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.4, 0.0)),
        );
        let est = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.5),
            gt.rotation * UnitQuaternion::from_scaled_axis(Vector3::new(0.1, 0.0, 0.0)),
        );
        let (re, te) = pose_errors(&est, &gt);
        assert!((re - 0.1f64.to_degrees()).abs() < 1e-9);
        assert!((te - 0.5).abs() < 1e-12);
    }

    #[test]
    fn summaries_count_successes_and_take_medians_of_them() {
        let r = |scene: &str, ok: bool, re: f64, t: f64| PairResult {
            scene: scene.into(),
            benchmark: Benchmark::ThreeDMatch,
            i: 0,
            j: 1,
            success: ok,
            rotation_error_deg: re,
            translation_error: re / 100.0,
            rmse: Some(if ok { 0.05 } else { 1.0 }),
            time_ms: t,
            initial_from: None,
            confidence: 0.5,
            matches: 10,
            match_inlier_ratio: 0.1,
            transform: [[0.0; 4]; 4],
            voxel: 0.05,
            candidates: Vec::new(),
            global_timings: None,
            error: None,
        };
        let rs = vec![
            r("a", true, 1.0, 10.0),
            r("a", false, 90.0, 20.0),
            r("a", true, 3.0, 30.0),
            r("b", true, 2.0, 40.0),
        ];
        let s = summarize(&rs, &Criteria::default());
        assert_eq!(s.len(), 3);
        assert_eq!(
            (s[0].scene.as_str(), s[0].pairs, s[0].successes),
            ("a", 3, 2)
        );
        assert_eq!(s[0].median_rotation_error_deg, Some(2.0));
        assert_eq!(s[0].median_time_ms, 20.0);
        assert_eq!(s[0].rmse_recall, Some(2.0 / 3.0));
        assert_eq!(
            (s[2].scene.as_str(), s[2].pairs, s[2].successes),
            ("all", 4, 3)
        );
        assert_eq!(s[2].recall, 0.75);
        assert_eq!(s[2].median_rotation_error_deg, Some(2.0));
    }
}
