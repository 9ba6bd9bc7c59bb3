//! Multiway registration from Python: the whole run in this process (`multiway`), or its parts
//! for an executor that spreads the pairwise stage (`multiway_jobs`, `run_job` / `run_jobs`,
//! `multiway_solve`, `MultiwayResult.refinement_jobs` / `solve_refined`; the package's
//! `d2reg.multiway(..., executor="ray")` drives them). Jobs and edges cross processes as JSON
//! strings, whose floats round-trip exactly, so every executor gives the same edges and poses.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyDict;

use d2reg::multiway::{self as mw, Loops, Multiway, MultiwayOptions, PairEdge};
use d2reg::{BackendChoice, Metric};

use crate::arrays;
use crate::cloud::cloud_arg;
use crate::errors::{invalid, IntoPy};
use crate::objects::to_object;

#[allow(clippy::too_many_arguments)]
fn options(
    loops: &str,
    initial_poses: Option<&Bound<'_, PyAny>>,
    voxel: Option<f64>,
    min_fitness: f64,
    refine: usize,
    metric: &str,
    backend: &str,
    threads: Option<usize>,
    seed: u64,
    tau: Option<f64>,
    keep_zeros: bool,
) -> PyResult<MultiwayOptions> {
    let mut o = MultiwayOptions::default();
    o.loops = loops
        .parse::<Loops>()
        .map_err(|e| invalid(format!("loops={loops:?}: {}", e.message())))?;
    if let Some(p) = initial_poses {
        o.initial_poses = Some(arrays::poses(p, "initial_poses")?);
    }
    o.preparation.voxel = voxel;
    o.preparation.keep_zeros = keep_zeros;
    if !(0.0..=1.0).contains(&min_fitness) {
        return Err(invalid(format!(
            "min_fitness must be within [0, 1], got {min_fitness}"
        )));
    }
    o.min_fitness = min_fitness;
    o.refine = refine;
    o.registration.metric = metric
        .parse::<Metric>()
        .map_err(|e| invalid(format!("metric={metric:?}: {}", e.message())))?;
    o.registration.backend = backend
        .parse::<BackendChoice>()
        .map_err(|e| invalid(format!("backend={backend:?}: {}", e.message())))?;
    if threads == Some(0) {
        return Err(invalid("threads must be at least 1, got 0"));
    }
    o.registration.threads = threads;
    o.seed = seed;
    o.tau = tau;
    Ok(o)
}

/// The result of a multiway registration: `poses` (`T_world_scan` 4x4 arrays, None for a
/// scan left out; world is the frame of each component's first scan), `components`,
/// `left_out`, `edges` (every registered pair with its fate: kept, low_fitness, cycle,
/// line_process, unverified), `tau` and `timings_ms`.
#[pyclass(name = "MultiwayResult", module = "d2reg", frozen)]
pub struct MultiwayResult {
    inner: Multiway,
    opts: MultiwayOptions,
}

#[pymethods]
impl MultiwayResult {
    /// `T_world_scan` per scan (4x4 float64), None for a scan left out.
    #[getter]
    fn poses<'py>(&self, py: Python<'py>) -> Vec<Option<Bound<'py, numpy::PyArray2<f64>>>> {
        self.inner
            .poses
            .iter()
            .map(|p| p.as_ref().map(|t| arrays::matrix4(py, t)))
            .collect()
    }
    /// Connected components of the kept edges, the largest first.
    #[getter]
    fn components(&self) -> Vec<Vec<usize>> {
        self.inner.components.clone()
    }
    /// Scans that overlap no other.
    #[getter]
    fn left_out(&self) -> Vec<usize> {
        self.inner.left_out.clone()
    }
    /// Every registered pair and its fate, as dicts.
    #[getter]
    fn edges<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.edges)
    }
    /// The distance scale of the line process and the cycle test.
    #[getter]
    fn tau(&self) -> f64 {
        self.inner.tau
    }
    /// Milliseconds: prepare, pairs, graph.
    #[getter]
    fn timings_ms<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.timings)
    }
    /// Everything as one dict (the fields of `d2reg multiway --json`).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner)
    }
    /// The jobs of a refinement round (JSON strings for `run_job`), for the scan files `paths`.
    fn refinement_jobs(&self, paths: Vec<PathBuf>) -> PyResult<Vec<String>> {
        check_paths(&paths, self.inner.poses.len())?;
        let (_, jobs) = mw::refinement_jobs(&paths, &self.inner, &self.opts);
        jobs.iter().map(to_json).collect()
    }
    /// Solves again with the refinement round's options, over `edges` (every edge of the run,
    /// JSON strings, the refined ones replaced by `run_job`'s results).
    fn solve_refined(&self, py: Python<'_>, edges: Vec<String>) -> PyResult<MultiwayResult> {
        let edges = parse_edges(&edges)?;
        let r = mw::refinement(&self.inner, &self.opts);
        let n = self.inner.poses.len();
        let inner = py.detach(|| mw::solve(n, edges, &r.options)).py()?;
        Ok(MultiwayResult {
            inner,
            opts: r.options,
        })
    }
    fn __repr__(&self) -> String {
        let kept = self
            .inner
            .edges
            .iter()
            .filter(|e| e.fate == mw::EdgeFate::Kept)
            .count();
        format!(
            "MultiwayResult({} scans, {} components, {} left out, {kept} of {} edges kept)",
            self.inner.poses.len(),
            self.inner.components.len(),
            self.inner.left_out.len(),
            self.inner.edges.len()
        )
    }
}

fn to_json<T: serde::Serialize>(v: &T) -> PyResult<String> {
    serde_json::to_string(v).map_err(|e| crate::errors::Error::new_err(e.to_string()))
}

fn parse_edges(edges: &[String]) -> PyResult<Vec<PairEdge>> {
    edges
        .iter()
        .enumerate()
        .map(|(k, e)| serde_json::from_str(e).map_err(|err| invalid(format!("edges[{k}]: {err}"))))
        .collect()
}

fn check_paths(paths: &[PathBuf], n: usize) -> PyResult<()> {
    if paths.len() != n {
        return Err(invalid(format!("{} paths for {n} scans", paths.len())));
    }
    Ok(())
}

/// Registers `scans` (paths, arrays or PointClouds) into one map in this process.
#[pyfunction]
#[pyo3(signature = (
    scans, *, loops = "all", initial_poses = None, voxel = None, min_fitness = 0.3, refine = 1,
    metric = "quadric", backend = "auto", threads = None, seed = 0, tau = None, keep_zeros = false
))]
#[allow(clippy::too_many_arguments)]
pub fn multiway(
    py: Python<'_>,
    scans: Vec<Bound<'_, PyAny>>,
    loops: &str,
    initial_poses: Option<&Bound<'_, PyAny>>,
    voxel: Option<f64>,
    min_fitness: f64,
    refine: usize,
    metric: &str,
    backend: &str,
    threads: Option<usize>,
    seed: u64,
    tau: Option<f64>,
    keep_zeros: bool,
) -> PyResult<MultiwayResult> {
    let opts = options(
        loops,
        initial_poses,
        voxel,
        min_fitness,
        refine,
        metric,
        backend,
        threads,
        seed,
        tau,
        keep_zeros,
    )?;
    let clouds = scans
        .iter()
        .enumerate()
        .map(|(k, s)| cloud_arg(py, s, &format!("scans[{k}]")).map(|c| (*c).clone()))
        .collect::<PyResult<Vec<_>>>()?;
    let inner = py
        .detach(|| {
            d2reg::cpu::in_pool(opts.registration.threads, || {
                mw::register_scans(&clouds, &opts, &|_, _| {})
            })?
        })
        .py()?;
    Ok(MultiwayResult { inner, opts })
}

/// The options of the internal calls (`multiway_jobs`, `multiway_solve`) from the keywords
/// `d2reg.multiway` was given, with its defaults; an unknown keyword is refused.
fn options_from(kw: Option<&Bound<'_, PyDict>>) -> PyResult<MultiwayOptions> {
    const KEYS: [&str; 11] = [
        "loops",
        "initial_poses",
        "voxel",
        "min_fitness",
        "refine",
        "metric",
        "backend",
        "threads",
        "seed",
        "tau",
        "keep_zeros",
    ];
    let get = |k: &str| -> PyResult<Option<Bound<'_, PyAny>>> {
        match kw {
            Some(d) => Ok(d.get_item(k)?.filter(|v| !v.is_none())),
            None => Ok(None),
        }
    };
    if let Some(d) = kw {
        for k in d.keys() {
            let k: String = k.extract()?;
            if !KEYS.contains(&k.as_str()) {
                return Err(invalid(format!(
                    "unknown option {k:?} (expected one of {KEYS:?})"
                )));
            }
        }
    }
    let s = |k: &str, default: &str| -> PyResult<String> {
        Ok(get(k)?
            .map(|v| v.extract())
            .transpose()?
            .unwrap_or_else(|| default.into()))
    };
    let initial = get("initial_poses")?;
    options(
        &s("loops", "all")?,
        initial.as_ref(),
        get("voxel")?.map(|v| v.extract()).transpose()?,
        get("min_fitness")?
            .map(|v| v.extract())
            .transpose()?
            .unwrap_or(0.3),
        get("refine")?
            .map(|v| v.extract())
            .transpose()?
            .unwrap_or(1),
        &s("metric", "quadric")?,
        &s("backend", "auto")?,
        get("threads")?.map(|v| v.extract()).transpose()?,
        get("seed")?.map(|v| v.extract()).transpose()?.unwrap_or(0),
        get("tau")?.map(|v| v.extract()).transpose()?,
        get("keep_zeros")?
            .map(|v| v.extract())
            .transpose()?
            .unwrap_or(false),
    )
}

/// The first round's pairwise jobs over the scan files `paths` (JSON strings for `run_job`),
/// for the keywords of `d2reg.multiway`.
#[pyfunction]
#[pyo3(signature = (paths, **options))]
pub fn multiway_jobs(
    py: Python<'_>,
    paths: Vec<PathBuf>,
    options: Option<&Bound<'_, PyDict>>,
) -> PyResult<Vec<String>> {
    let opts = options_from(options)?;
    // Only `Loops::Overlap` looks at the clouds (their bounds); the others need none read.
    let clouds = if opts.loops == Loops::Overlap {
        py.detach(|| {
            paths
                .iter()
                .map(|p| d2reg::io::read(p).map(|l| l.cloud))
                .collect::<Result<Vec<_>, _>>()
        })
        .map_err(|e| crate::errors::to_py(e.into()))?
    } else {
        vec![d2reg::PointCloud::default(); paths.len()]
    };
    let jobs = mw::jobs(&paths, &clouds, &opts).py()?;
    jobs.iter().map(to_json).collect()
}

/// Runs one pairwise job (from `multiway_jobs` or `refinement_jobs`) in this process with the
/// GIL released; returns the edge as a JSON string.
#[pyfunction]
#[pyo3(signature = (job, threads = None))]
pub fn run_job(py: Python<'_>, job: &str, threads: Option<usize>) -> PyResult<String> {
    let job: mw::PairJob = serde_json::from_str(job).map_err(|e| invalid(format!("job: {e}")))?;
    let edge = py.detach(|| mw::run_job(&job, threads)).py()?;
    to_json(&edge)
}

/// Runs several pairwise jobs in this process, in order, with the GIL released, each scan read
/// and prepared once however many of them name it (a Ray task's block of pairs); returns the
/// edges as JSON strings, in the jobs' order.
#[pyfunction]
#[pyo3(signature = (jobs, threads = None))]
pub fn run_jobs(
    py: Python<'_>,
    jobs: Vec<String>,
    threads: Option<usize>,
) -> PyResult<Vec<String>> {
    let jobs: Vec<mw::PairJob> = jobs
        .iter()
        .enumerate()
        .map(|(k, j)| serde_json::from_str(j).map_err(|e| invalid(format!("job {k}: {e}"))))
        .collect::<PyResult<_>>()?;
    let edges = py.detach(|| mw::run_jobs(&jobs, threads)).py()?;
    edges.iter().map(to_json).collect()
}

/// Solves the pose graph of `n` scans over `edges` (JSON strings from `run_job`, in the jobs'
/// order), for the keywords of `d2reg.multiway`.
#[pyfunction]
#[pyo3(signature = (n, edges, **options))]
pub fn multiway_solve(
    py: Python<'_>,
    n: usize,
    edges: Vec<String>,
    options: Option<&Bound<'_, PyDict>>,
) -> PyResult<MultiwayResult> {
    let opts = options_from(options)?;
    let edges = parse_edges(&edges)?;
    let inner = py.detach(|| mw::solve(n, edges, &opts)).py()?;
    Ok(MultiwayResult { inner, opts })
}
