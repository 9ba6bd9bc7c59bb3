//! `d2reg.register`, `d2reg.Registration`, `d2reg.Target` and `d2reg.Scores`.

use std::sync::Mutex;

use nalgebra::Isometry3;
use numpy::ndarray::Array1;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use d2reg::global::{register_global_unprepared, GlobalOptions, GlobalRegistration};
use d2reg::pipeline::{prepare_pair, PairPreparation};
use d2reg::{BackendChoice, Metric, RegistrationOptions};

use crate::arrays;
use crate::cloud::cloud_arg;
use crate::errors::{invalid, IntoPy};
use crate::objects::to_object;

/// The options a Python call names, parsed and checked while the GIL is held.
struct Options {
    registration: RegistrationOptions,
    preparation: PairPreparation,
}

fn parse<T: std::str::FromStr<Err = d2reg::Error>>(value: &str, what: &str) -> PyResult<T> {
    value
        .parse()
        .map_err(|e: d2reg::Error| invalid(format!("{what}={value:?}: {}", e.message())))
}

fn positive(v: Option<f64>, what: &str) -> PyResult<Option<f64>> {
    match v {
        Some(x) if !(x > 0.0 && x.is_finite()) => Err(invalid(format!(
            "{what} must be positive and finite, got {x}"
        ))),
        _ => Ok(v),
    }
}

#[allow(clippy::too_many_arguments)]
fn options(
    init: Option<&Bound<'_, PyAny>>,
    metric: &str,
    backend: &str,
    voxel: Option<f64>,
    max_distance: Option<f64>,
    max_iterations: Option<usize>,
    kernel: Option<&str>,
    kernel_scale: Option<f64>,
    threads: Option<usize>,
    keep_zeros: bool,
) -> PyResult<Options> {
    let mut o = RegistrationOptions::default();
    o.metric = parse::<Metric>(metric, "metric")?;
    o.backend = parse::<BackendChoice>(backend, "backend")?;
    if let Some(k) = kernel {
        o.kernel = parse(k, "kernel")?;
    }
    o.kernel_scale = positive(kernel_scale, "kernel_scale")?;
    if o.kernel_scale.is_some() && o.kernel == d2reg::RobustKernel::None {
        return Err(invalid("kernel_scale needs a kernel other than None"));
    }
    o.max_distance = positive(max_distance, "max_distance")?;
    if let Some(n) = max_iterations {
        if n == 0 {
            return Err(invalid("max_iterations must be at least 1, got 0"));
        }
        o.max_iterations = n;
    }
    if threads == Some(0) {
        return Err(invalid("threads must be at least 1, got 0"));
    }
    o.threads = threads;
    if let Some(init) = init {
        o.initial = arrays::pose(init, "init")?;
    }
    let mut preparation = PairPreparation::default();
    preparation.keep_zeros = keep_zeros;
    preparation.voxel = positive(voxel, "voxel")?;
    Ok(Options {
        registration: o,
        preparation,
    })
}

/// The result of a registration: `transform` is `T_target_source` (source coordinates into the
/// target frame), as in Open3D and small_gicp.
#[pyclass(name = "Registration", module = "d2reg", frozen)]
pub struct Registration {
    inner: d2reg::Registration,
    global: Option<GlobalRegistration>,
}

#[pymethods]
impl Registration {
    /// `T_target_source` as a 4x4 float64 array.
    #[getter]
    fn transform<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::matrix4(py, &self.inner.transform)
    }
    /// True if the last stage converged with correspondences.
    #[getter]
    fn converged(&self) -> bool {
        self.inner.converged
    }
    /// Why the last stage stopped: "small_step", "small_cost_change", "no_decrease",
    /// "iteration_cap" or "no_correspondences".
    #[getter]
    fn reason<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.reason)
    }
    /// Iterations over all stages.
    #[getter]
    fn iterations(&self) -> usize {
        self.inner.iterations
    }
    /// Share of source points with a correspondence within the last stage's distance.
    #[getter]
    fn fitness(&self) -> f64 {
        self.inner.fitness
    }
    /// RMS distance of those correspondences.
    #[getter]
    fn rmse(&self) -> f64 {
        self.inner.rmse
    }
    /// The 6x6 information matrix H at the result, rotation first, in the field frame
    /// (`field_center`); see `information_about`.
    #[getter]
    fn information<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let h = &self.inner.information;
        arrays::matrix(py, (6, 6), |i, j| h[(i, j)])
    }
    /// H for left increments about the world point `center` (`[0, 0, 0]`: of the transform
    /// itself), as a pose graph wants it.
    fn information_about<'py>(
        &self,
        py: Python<'py>,
        center: [f64; 3],
    ) -> Bound<'py, PyArray2<f64>> {
        let h = self.inner.information_about(center);
        arrays::matrix(py, (6, 6), |i, j| h[(i, j)])
    }
    /// World point about which `information` is expressed (the target's centroid).
    #[getter]
    fn field_center(&self) -> [f64; 3] {
        self.inner.field_center
    }
    /// The eigen-analysis of H: `eigenvalues`, `condition`, `weak_directions`.
    #[getter]
    fn degeneracy<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.degeneracy)
    }
    /// What ran it: `kind` ("cpu", "gpu"), `threads`, `adapter`, `software`, `fallback`.
    #[getter]
    fn backend<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.backend)
    }
    /// Milliseconds: `preprocess`, `field`, `register`, `total`.
    #[getter]
    fn timings_ms<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.timings)
    }
    /// Every iteration: stage, cost, inliers, steps, damping, accepted.
    #[getter]
    fn history<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.history)
    }
    /// The schedule's stages as they ran.
    #[getter]
    fn stages<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.stages)
    }
    /// The metric used.
    #[getter]
    fn metric<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_object(py, &self.inner.metric)
    }
    /// The global search's report (`global_search=True`), or None: `initial_from`,
    /// `initial` (4x4), `winner`, `candidates`, `correspondences`, `inliers`, `confidence`,
    /// `voxel`, `downsampled`, `timings`.
    #[getter]
    fn global_search<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        let Some(g) = &self.global else {
            return Ok(None);
        };
        let d = to_object(py, g)?;
        if let Ok(d) = d.cast::<PyDict>() {
            // The nested registration is this object itself.
            d.del_item("registration").ok();
            d.set_item("initial", arrays::matrix4(py, &g.initial))?;
        }
        Ok(Some(d))
    }
    /// Everything as one dict (the fields of the CLI's `--json`).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = to_object(py, &self.inner)?;
        if let Some(g) = self.global_search(py)? {
            d.set_item("global", g)?;
        }
        Ok(d)
    }
    fn __repr__(&self) -> String {
        let r = &self.inner;
        let (rot, trans) = d2reg::se3::magnitude(&r.transform);
        format!(
            "Registration(converged={}, reason={:?}, iterations={}, fitness={:.4}, rmse={:.6}, \
             rotation={:.4} deg, translation={:.6}, backend={:?}{})",
            if r.converged { "True" } else { "False" },
            serde_json::to_value(r.reason)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default(),
            r.iterations,
            r.fitness,
            r.rmse,
            rot.to_degrees(),
            trans,
            r.backend.kind,
            if self.global.is_some() {
                ", global_search=True"
            } else {
                ""
            }
        )
    }
}

/// Registers `source` to `target` (arrays, `PointCloud`s or paths) exactly as
/// `d2reg register SOURCE TARGET` does with the same options, with the GIL released.
#[pyfunction]
#[pyo3(signature = (
    source, target, *, init = None, metric = "quadric", backend = "auto", voxel = None,
    max_distance = None, max_iterations = None, kernel = None, kernel_scale = None,
    threads = None, global_search = false, global_normals = "sensor", seed = None,
    keep_zeros = false
))]
#[allow(clippy::too_many_arguments)]
pub fn register(
    py: Python<'_>,
    source: &Bound<'_, PyAny>,
    target: &Bound<'_, PyAny>,
    init: Option<&Bound<'_, PyAny>>,
    metric: &str,
    backend: &str,
    voxel: Option<f64>,
    max_distance: Option<f64>,
    max_iterations: Option<usize>,
    kernel: Option<&str>,
    kernel_scale: Option<f64>,
    threads: Option<usize>,
    global_search: bool,
    global_normals: &str,
    seed: Option<u64>,
    keep_zeros: bool,
) -> PyResult<Registration> {
    let normals = parse::<d2reg::global::FeatureNormals>(global_normals, "global_normals")?;
    let o = options(
        init,
        metric,
        backend,
        voxel,
        max_distance,
        max_iterations,
        kernel,
        kernel_scale,
        threads,
        keep_zeros,
    )?;
    if global_search && init.is_some() {
        return Err(invalid(
            "init and global_search=True: the global search finds its own initial pose (the \
             command line warns and ignores --init; here the call is refused)",
        ));
    }
    let source = cloud_arg(py, source, "source")?;
    let target = cloud_arg(py, target, "target")?;
    let (inner, global) = py
        .detach(|| {
            let opts = &o.registration;
            d2reg::cpu::in_pool(opts.threads, || {
                // With the global search the target's normals and curvatures are estimated
                // beside it (`register_global_unprepared`), as the command line does.
                let pair = prepare_pair(
                    &source,
                    &target,
                    if global_search {
                        Metric::Point
                    } else {
                        opts.metric
                    },
                    &o.preparation,
                    ["source", "target"],
                )?;
                if global_search {
                    let mut backend = d2reg::make_backend(opts.backend, opts.threads)?;
                    let mut g = GlobalOptions::default();
                    g.seed = seed.unwrap_or(0);
                    g.feature_normals = normals;
                    g.registration = opts.clone();
                    let (mut r, _) = register_global_unprepared(
                        backend.as_mut(),
                        &pair.source,
                        &pair.target,
                        &g,
                    )?;
                    r.registration.timings.preprocess += pair.milliseconds;
                    r.registration.timings.total += pair.milliseconds;
                    Ok((r.registration.clone(), Some(r)))
                } else {
                    let mut r = d2reg::register_prepared(&pair.source, &pair.target, opts)?;
                    r.timings.preprocess += pair.milliseconds;
                    r.timings.total += pair.milliseconds;
                    Ok((r, None))
                }
            })?
        })
        .py()?;
    Ok(Registration { inner, global })
}

/// Scores of `K` poses from `Target.score`: `cost` (the last stage's truncated cost, lower is
/// better), `inliers` and `fitness`, each a `(K,)` array in the order of the poses.
#[pyclass(name = "Scores", module = "d2reg", frozen)]
pub struct Scores {
    scores: Vec<d2reg::PoseScore>,
}

#[pymethods]
impl Scores {
    /// `(K,)` float64 truncated costs.
    #[getter]
    fn cost<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_owned_array(py, Array1::from_iter(self.scores.iter().map(|s| s.cost)))
    }
    /// `(K,)` int64 inlier counts.
    #[getter]
    fn inliers<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_owned_array(
            py,
            Array1::from_iter(self.scores.iter().map(|s| s.inliers as i64)),
        )
    }
    /// `(K,)` float64 inlier shares.
    #[getter]
    fn fitness<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_owned_array(py, Array1::from_iter(self.scores.iter().map(|s| s.fitness)))
    }
    fn __len__(&self) -> usize {
        self.scores.len()
    }
    fn __repr__(&self) -> String {
        let best = self
            .scores
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.cost.total_cmp(&b.1.cost));
        match best {
            Some((i, s)) => format!(
                "Scores({} poses, best {i}: cost={:.6}, fitness={:.4})",
                self.scores.len(),
                s.cost,
                s.fitness
            ),
            None => "Scores(0 poses)".into(),
        }
    }
}

/// A target prepared once (normals, curvatures, every stage's field) for registering many
/// sources and scoring many poses.
#[pyclass(name = "Target", module = "d2reg", frozen)]
pub struct Target {
    prepared: Mutex<d2reg::PreparedTarget>,
    preparation: PairPreparation,
}

impl Target {
    fn source(&self, py: Python<'_>, source: &Bound<'_, PyAny>) -> PyResult<d2reg::PointCloud> {
        let cloud = cloud_arg(py, source, "source")?;
        let prep = self.preparation.clone();
        py.detach(|| d2reg::pipeline::prepare_cloud(&cloud, &prep, "source"))
            .map(|(c, _)| c)
            .py()
    }
}

#[pymethods]
impl Target {
    #[new]
    #[pyo3(signature = (
        target, *, metric = "quadric", backend = "auto", voxel = None, max_distance = None,
        max_iterations = None, kernel = None, kernel_scale = None, threads = None,
        keep_zeros = false
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        target: &Bound<'_, PyAny>,
        metric: &str,
        backend: &str,
        voxel: Option<f64>,
        max_distance: Option<f64>,
        max_iterations: Option<usize>,
        kernel: Option<&str>,
        kernel_scale: Option<f64>,
        threads: Option<usize>,
        keep_zeros: bool,
    ) -> PyResult<Self> {
        let o = options(
            None,
            metric,
            backend,
            voxel,
            max_distance,
            max_iterations,
            kernel,
            kernel_scale,
            threads,
            keep_zeros,
        )?;
        let cloud = cloud_arg(py, target, "target")?;
        let prepared = py
            .detach(|| {
                d2reg::cpu::in_pool(o.registration.threads, || {
                    let (t, _) = d2reg::pipeline::prepare_cloud(&cloud, &o.preparation, "target")?;
                    d2reg::PreparedTarget::new(&t, &o.registration)
                })?
            })
            .py()?;
        Ok(Self {
            prepared: Mutex::new(prepared),
            preparation: o.preparation,
        })
    }

    /// Registers `source` (array, `PointCloud` or path) from `init` (4x4, default identity).
    #[pyo3(signature = (source, *, init = None))]
    fn register(
        &self,
        py: Python<'_>,
        source: &Bound<'_, PyAny>,
        init: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Registration> {
        let initial = match init {
            Some(i) => arrays::pose(i, "init")?,
            None => Isometry3::identity(),
        };
        let source = self.source(py, source)?;
        let inner = py.detach(|| self.lock().register(&source, &initial)).py()?;
        Ok(Registration {
            inner,
            global: None,
        })
    }

    /// Scores every pose of `poses` (`(K, 4, 4)`, `T_target_source`) of `source` in one batched
    /// call.
    fn score(
        &self,
        py: Python<'_>,
        source: &Bound<'_, PyAny>,
        poses: &Bound<'_, PyAny>,
    ) -> PyResult<Scores> {
        let poses = arrays::poses(poses, "poses")?;
        let source = self.source(py, source)?;
        let scores = py.detach(|| self.lock().score(&source, &poses)).py()?;
        Ok(Scores { scores })
    }

    /// The prepared target cloud (with its normals).
    #[getter]
    fn cloud(&self) -> crate::cloud::PointCloud {
        crate::cloud::PointCloud {
            inner: std::sync::Arc::new(self.lock().target().clone()),
        }
    }

    /// What runs the registrations (as `Registration.backend`).
    #[getter]
    fn backend<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let report = self.lock().backend();
        to_object(py, &report)
    }

    /// Milliseconds the preparation took: `preprocess`, `field`.
    #[getter]
    fn timings_ms<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let t = self.lock().timings().clone();
        to_object(py, &t)
    }

    fn __repr__(&self) -> String {
        let p = self.lock();
        format!(
            "Target({} points, metric={:?}, backend={:?}, {:.1} MiB of fields)",
            p.target().len(),
            p.options().metric.to_string(),
            p.backend().kind,
            p.field_bytes() as f64 / (1024.0 * 1024.0)
        )
    }
}

impl Target {
    /// The prepared target; a registration that panicked mid-way leaves it usable (its state
    /// between calls is only the fields, which calls read).
    fn lock(&self) -> std::sync::MutexGuard<'_, d2reg::PreparedTarget> {
        self.prepared.lock().unwrap_or_else(|p| p.into_inner())
    }
}
