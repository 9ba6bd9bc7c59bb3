//! `d2reg.estimate_cameras`: the maximum-likelihood relative poses of depth cameras that watch
//! one moving object (the library's `cameras::ml::estimate`, as `d2reg cameras estimate
//! --method ml` runs it), from an observation file.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use d2reg::cameras::{filter, ml, MlOptions, Noise, Observations};

use crate::arrays;
use crate::errors::{invalid, IntoPy};

/// Estimates every camera's pose from the observation file `observations` (CSV with the
/// header step,camera,x,y,depth, as `d2reg cameras simulate` writes it) with the cameras'
/// noise (`sigma_depth` in metres, `sigma_image` in normalised image units) and an optional
/// robust kernel ("huber" or "cauchy", scale in standard deviations). Returns a dict: `poses`
/// (camera-0-from-camera-c 4x4 arrays), `relative` (every pair i < j: `i`, `j`, `transform`
/// ⁱT_j and its 6x6 `covariance`), `cost`, `initial_cost`, `iterations`, `converged`.
#[pyfunction]
#[pyo3(signature = (observations, *, sigma_depth, sigma_image, robust = "none", robust_scale = 3.0))]
pub fn estimate_cameras<'py>(
    py: Python<'py>,
    observations: PathBuf,
    sigma_depth: f64,
    sigma_image: f64,
    robust: &str,
    robust_scale: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let noise = Noise {
        sigma_image,
        sigma_depth,
    };
    noise
        .check()
        .map_err(|e| invalid(d2reg::Error::from(e).message()))?;
    let robust = match robust {
        "none" => ml::Robust::None,
        "huber" => ml::Robust::Huber(robust_scale),
        "cauchy" => ml::Robust::Cauchy(robust_scale),
        other => {
            return Err(invalid(format!(
                "robust={other:?}: expected \"none\", \"huber\" or \"cauchy\""
            )))
        }
    };
    let opts = MlOptions::default().noise(noise).robust(robust);
    let sol = py
        .detach(|| -> Result<ml::MlSolution, d2reg::Error> {
            let obs = Observations::read(&observations, None)?;
            obs.check_connected()?;
            Ok(ml::estimate(&obs, &opts)?)
        })
        .py()?;
    let out = PyDict::new(py);
    let poses: Vec<_> = sol.poses.iter().map(|t| arrays::matrix4(py, t)).collect();
    out.set_item("poses", poses)?;
    let rel = PyList::empty(py);
    for (i, j) in filter::pairs(sol.poses.len()) {
        let r = sol.relative(i, j);
        let d = PyDict::new(py);
        d.set_item("i", i)?;
        d.set_item("j", j)?;
        d.set_item("transform", arrays::matrix4(py, &r.transform))?;
        let c = r.covariance;
        d.set_item("covariance", arrays::matrix(py, (6, 6), |a, b| c[(a, b)]))?;
        rel.append(d)?;
    }
    out.set_item("relative", rel)?;
    out.set_item("cost", sol.cost)?;
    out.set_item("initial_cost", sol.initial_cost)?;
    out.set_item("iterations", sol.iterations)?;
    out.set_item("converged", sol.converged)?;
    Ok(out.into_any())
}
