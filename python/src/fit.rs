//! `d2reg.fit_closed_curve`: a closed B-spline fitted to planar points in the squared distance
//! (the library's `fit::fit_curve`, as `d2reg fit curve` runs it), optionally enclosing them.

use numpy::ndarray::Array2;
use numpy::PyArray2;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use d2reg::fit::{self, init, FitOptions};
use nalgebra::Vector2;

use crate::arrays;
use crate::errors::{invalid, IntoPy};
use crate::objects::to_object;

/// Fits a closed (periodic) B-spline of `control_points` control points and `degree` to the
/// `(N, 2)` points, from the ellipse of their principal axes scaled by `scale` (or a circle),
/// with the error term `method` ("sdm", "tdm" or "pdm"), and, with `enclose` ("outer" or
/// "inner"), every point kept on one side of the curve (a quadratic programme per step).
/// Returns a dict: `control` (`(n, 2)`), `knots`, `degree`, `samples` (`(samples, 2)` points
/// on the fit), `rms_distance`, `max_distance`, `iterations`, `stop` and `history`.
#[pyfunction]
#[pyo3(signature = (
    points, *, control_points = 24, degree = 3, method = "sdm", enclose = None,
    smoothing = None, max_iterations = None, init_shape = "ellipse", scale = 1.2, samples = 400
))]
#[allow(clippy::too_many_arguments)]
pub fn fit_closed_curve<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    control_points: usize,
    degree: usize,
    method: &str,
    enclose: Option<&str>,
    smoothing: Option<f64>,
    max_iterations: Option<usize>,
    init_shape: &str,
    scale: f64,
    samples: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let pts: Vec<Vector2<f64>> = arrays::planar(points, "points")?;
    let mut opts = FitOptions::default();
    opts.method = method
        .parse()
        .map_err(|e: d2reg::Error| invalid(format!("method={method:?}: {}", e.message())))?;
    opts.enclose = enclose
        .map(|e| {
            e.parse()
                .map_err(|err: d2reg::Error| invalid(format!("enclose={e:?}: {}", err.message())))
        })
        .transpose()?;
    if let Some(s) = smoothing {
        opts.smoothing = s;
    }
    if let Some(n) = max_iterations {
        opts.max_iterations = n;
    }
    let shape = match init_shape {
        "ellipse" => init::InitShape::Ellipse,
        "circle" => init::InitShape::Circle,
        s => {
            return Err(invalid(format!(
                "init_shape={s:?}: expected \"ellipse\" or \"circle\""
            )))
        }
    };
    if !(scale > 0.0 && scale.is_finite()) {
        return Err(invalid(format!("scale must be positive, got {scale}")));
    }
    let result = py
        .detach(|| -> Result<fit::CurveFit<2>, d2reg::Error> {
            let start = init::closed_curve_from_data(&pts, shape, scale, control_points, degree)?;
            fit::fit_curve(&pts, &start, &[], &opts)
        })
        .py()?;
    let curve = &result.curve;
    let out = PyDict::new(py);
    let control = &curve.control;
    out.set_item(
        "control",
        PyArray2::from_owned_array(
            py,
            Array2::from_shape_fn((control.len(), 2), |(i, j)| control[i][j]),
        ),
    )?;
    out.set_item("knots", curve.knots.knots().to_vec())?;
    out.set_item("degree", curve.knots.degree())?;
    let pts_on = curve.sample(samples.max(3));
    out.set_item(
        "samples",
        PyArray2::from_owned_array(
            py,
            Array2::from_shape_fn((pts_on.len(), 2), |(i, j)| pts_on[i].1[j]),
        ),
    )?;
    let last = result.history.last();
    out.set_item("rms_distance", last.map(|h| h.rms_distance))?;
    out.set_item("max_distance", last.map(|h| h.max_distance))?;
    out.set_item("iterations", result.history.len().saturating_sub(1))?;
    out.set_item("stop", to_object(py, &result.stop)?)?;
    out.set_item("history", to_object(py, &result.history)?)?;
    Ok(out.into_any())
}
