//! `d2reg.funnel`: the convergence funnel of `d2reg funnel` (which starts around a known truth
//! converge), as a dict of the command line's `--json` fields.

use pyo3::prelude::*;

use d2reg::funnel::{run_funnel, FunnelOptions, FunnelResult, Sweep};
use d2reg::pipeline::{prepare_cloud, PairPreparation};
use d2reg::{BackendChoice, Metric};

use crate::arrays;
use crate::cloud::cloud_arg;
use crate::errors::{invalid, IntoPy};
use crate::objects::to_object;

/// Runs the funnel of `source` onto `target` around `truth` (4x4 `T_target_source`) for each
/// of `metrics`, with the GIL released, and returns its report: the starts, and per metric the
/// results, the success rate, the rate by angle and the grid. `metrics` defaults to all three,
/// `angles` to `[60.0]` (xz-ry: the largest angle; so3: the angles to sample).
#[pyfunction]
#[pyo3(signature = (
    source, target, truth, *, metrics = None, sweep = "xz-ry", grid = 15, angles = None,
    max_translation = 0.05, starts = None,
    seed = 0, rotation_tolerance = 0.5, translation_tolerance = 1e-3, backend = "cpu",
    threads = None, voxel = None
))]
#[allow(clippy::too_many_arguments)]
pub fn funnel<'py>(
    py: Python<'py>,
    source: &Bound<'py, PyAny>,
    target: &Bound<'py, PyAny>,
    truth: &Bound<'py, PyAny>,
    metrics: Option<Vec<String>>,
    sweep: &str,
    grid: usize,
    angles: Option<Vec<f64>>,
    max_translation: f64,
    starts: Option<usize>,
    seed: u64,
    rotation_tolerance: f64,
    translation_tolerance: f64,
    backend: &str,
    threads: Option<usize>,
    voxel: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let truth = arrays::pose(truth, "truth")?;
    // None: every metric, and the command line's largest angle of 60 degrees.
    let metrics = metrics.unwrap_or_else(|| vec!["point".into(), "plane".into(), "quadric".into()]);
    let angles = angles.unwrap_or_else(|| vec![60.0]);
    let metrics = metrics
        .iter()
        .map(|m| {
            m.parse::<Metric>()
                .map_err(|e| invalid(format!("metrics: {m:?}: {}", e.message())))
        })
        .collect::<PyResult<Vec<Metric>>>()?;
    if let Some(a) = angles.iter().find(|a| !(a.is_finite() && **a >= 0.0)) {
        return Err(invalid(format!(
            "angles: {a} is not a non-negative number of degrees"
        )));
    }
    let sweep = match sweep {
        "xz-ry" => {
            if angles.len() != 1 {
                return Err(invalid(format!(
                    "angles: the xz-ry sweep takes one largest angle, got {}",
                    angles.len()
                )));
            }
            Sweep::XzRy {
                n: grid,
                max_translation,
                max_angle_deg: angles[0],
                directions: starts.unwrap_or(2),
            }
        }
        "so3" => Sweep::So3 {
            angles_deg: angles,
            starts: starts.unwrap_or(20),
            max_translation,
            seed,
        },
        s => {
            return Err(invalid(format!(
                "sweep: unknown sweep {s:?} (expected \"xz-ry\" or \"so3\")"
            )))
        }
    };
    let choice: BackendChoice = backend
        .parse()
        .map_err(|e: d2reg::Error| invalid(format!("backend={backend:?}: {}", e.message())))?;
    if threads == Some(0) {
        return Err(invalid("threads must be at least 1, got 0"));
    }
    let mut preparation = PairPreparation::default();
    preparation.voxel = voxel;
    let mut opts = FunnelOptions::default();
    opts.metrics = metrics;
    opts.sweep = sweep;
    opts.rotation_tolerance_deg = rotation_tolerance;
    opts.translation_tolerance = translation_tolerance;
    opts.threads = threads;
    let source = cloud_arg(py, source, "source")?;
    let target = cloud_arg(py, target, "target")?;
    let result: FunnelResult = py
        .detach(|| {
            let (source, _) = prepare_cloud(&source, &preparation, "source")?;
            let (mut target, _) = prepare_cloud(&target, &preparation, "target")?;
            // The target prepared for every metric at once, in their order, as the CLI does.
            for &m in &opts.metrics {
                d2reg::registration::prepare_target(&mut target, m)?;
            }
            let mut backend = d2reg::make_backend(choice, threads)?;
            run_funnel(backend.as_mut(), &source, &target, &truth, &opts)
        })
        .py()?;
    to_object(py, &result)
}
