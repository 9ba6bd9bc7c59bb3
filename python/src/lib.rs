//! The extension module `d2reg._d2reg`: the Python face of the d2reg library. The package in
//! `python/d2reg/` re-exports it; `python/d2reg/_d2reg.pyi` types it.
//!
//! Every call that does numeric work (reading, preparing, registering, scoring) releases the
//! GIL (`Python::detach`), so registrations started from several Python threads run in
//! parallel. Inputs are converted to library types while the GIL is held; the work itself sees
//! only Rust data.

// Options are set field by field on their defaults, the one form that keeps compiling when the
// library's option structs are `#[non_exhaustive]`.
#![allow(clippy::field_reassign_with_default)]

mod arrays;
mod cameras;
mod cloud;
mod errors;
mod fit;
mod funnel;
mod multiway;
mod objects;
mod register;

use pyo3::prelude::*;

#[pymodule]
fn _d2reg(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<cloud::PointCloud>()?;
    m.add_class::<register::Registration>()?;
    m.add_class::<register::Target>()?;
    m.add_class::<register::Scores>()?;
    m.add_function(wrap_pyfunction!(cloud::read, m)?)?;
    m.add_function(wrap_pyfunction!(cloud::write, m)?)?;
    m.add_function(wrap_pyfunction!(register::register, m)?)?;
    m.add_function(wrap_pyfunction!(funnel::funnel, m)?)?;
    m.add_function(wrap_pyfunction!(fit::fit_closed_curve, m)?)?;
    m.add_function(wrap_pyfunction!(cameras::estimate_cameras, m)?)?;
    m.add_class::<multiway::MultiwayResult>()?;
    m.add_function(wrap_pyfunction!(multiway::multiway, m)?)?;
    m.add_function(wrap_pyfunction!(multiway::multiway_jobs, m)?)?;
    m.add_function(wrap_pyfunction!(multiway::run_job, m)?)?;
    m.add_function(wrap_pyfunction!(multiway::run_jobs, m)?)?;
    m.add_function(wrap_pyfunction!(multiway::multiway_solve, m)?)?;
    Ok(())
}
