//! NumPy arrays in and out: `(N, 3)` points of either float dtype and any memory order, 4x4
//! poses, and the matrices and vectors of the results. Shapes and dtypes are checked here, with
//! messages that name the argument and what it got.

use nalgebra::Isometry3;
use numpy::ndarray::{Array2, ArrayView2};
use numpy::prelude::*;
use numpy::{PyArray2, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArray};
use pyo3::prelude::*;

use crate::errors::invalid;

/// A shape as Python prints it: `(5, 2)`.
fn shape(a: &Bound<'_, PyUntypedArray>) -> String {
    let dims: Vec<String> = a.shape().iter().map(|d| d.to_string()).collect();
    match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    }
}

/// `obj` as a NumPy array (`numpy.asarray` for lists and other array-likes), without a copy
/// when it already is one.
fn as_ndarray<'py>(obj: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyUntypedArray>> {
    if let Ok(a) = obj.cast::<PyUntypedArray>() {
        return Ok(a.clone());
    }
    let a = obj.py().import("numpy")?.call_method1("asarray", (obj,))?;
    Ok(a.cast_into::<PyUntypedArray>()?)
}

fn dtype_name(a: &Bound<'_, PyUntypedArray>) -> String {
    a.dtype().to_string()
}

/// A validated `(N, 3)` float array named `what` ("points", "normals").
fn float_rows<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Bound<'py, PyUntypedArray>> {
    let a = as_ndarray(obj)
        .map_err(|e| invalid(format!("{what} must be an (N, 3) float array: {e}")))?;
    if a.ndim() != 2 || a.shape()[1] != 3 {
        return Err(invalid(format!(
            "{what} must have shape (N, 3), got {}",
            shape(&a)
        )));
    }
    let dtype = a.dtype();
    if dtype.kind() != b'f' || !matches!(dtype.itemsize(), 4 | 8) {
        return Err(invalid(format!(
            "{what} must be a float32 or float64 array, got dtype {}",
            dtype_name(&a)
        )));
    }
    Ok(a)
}

/// The rows of a view as `[T; 3]`: a C-ordered array in place (no copy), any other layout
/// (Fortran order, a strided view) copied row by row.
fn with_rows<T: bytemuck::Pod + numpy::Element, R>(
    v: ArrayView2<'_, T>,
    f: impl FnOnce(&[[T; 3]]) -> R,
) -> R {
    // `as_slice` is the whole array in row-major order (C order), 3 values per row.
    if let Some(rows) = v
        .as_slice()
        .and_then(|flat| bytemuck::try_cast_slice(flat).ok())
    {
        return f(rows);
    }
    let rows: Vec<[T; 3]> = v.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect();
    f(&rows)
}

/// The cloud of an `(N, 3)` float array named `what`. Every row must be a point the library
/// keeps (finite, within ±`MAX_COORD`): one that is not is refused by index and value, never
/// dropped silently.
pub fn cloud(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<d2reg::PointCloud> {
    let a = float_rows(obj, what)?;
    let n = a.shape()[0];
    let (cloud, first_bad) = if a.dtype().itemsize() == 8 {
        let r: PyReadonlyArray2<f64> = a.extract()?;
        with_rows(r.as_array(), |rows| {
            let d2reg::cloud::Filtered { cloud: c, kept, .. } = d2reg::PointCloud::from_world(rows);
            let bad = first_missing(&kept, n).map(|i| format!("{:?}", rows[i]));
            (c, bad.map(|v| (first_missing(&kept, n).unwrap_or(0), v)))
        })
    } else {
        let r: PyReadonlyArray2<f32> = a.extract()?;
        with_rows(r.as_array(), |rows| {
            let d2reg::cloud::Filtered { cloud: c, kept, .. } =
                d2reg::PointCloud::from_f32_filtered(rows);
            let bad = first_missing(&kept, n).map(|i| format!("{:?}", rows[i]));
            (c, bad.map(|v| (first_missing(&kept, n).unwrap_or(0), v)))
        })
    };
    if let Some((i, value)) = first_bad {
        return Err(invalid(format!(
            "{what}[{i}] = {value} is not finite or beyond +-{:e}, the largest coordinate \
             d2reg accepts",
            d2reg::io::MAX_COORD
        )));
    }
    Ok(cloud)
}

/// The first index in `0..n` that the ascending `kept` lacks.
fn first_missing(kept: &[usize], n: usize) -> Option<usize> {
    if kept.len() == n {
        return None;
    }
    Some(
        kept.iter()
            .enumerate()
            .find(|(k, &i)| *k != i)
            .map_or(kept.len(), |(k, _)| k),
    )
}

/// `(N, 3)` normals named `what`, all finite.
pub fn normals(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<glam::Vec3>> {
    let a = float_rows(obj, what)?;
    let v: Vec<glam::Vec3> = if a.dtype().itemsize() == 8 {
        let r: PyReadonlyArray2<f64> = a.extract()?;
        with_rows(r.as_array(), |rows| {
            rows.iter()
                .map(|p| glam::DVec3::from(*p).as_vec3())
                .collect()
        })
    } else {
        let r: PyReadonlyArray2<f32> = a.extract()?;
        with_rows(r.as_array(), |rows| {
            rows.iter().map(|p| glam::Vec3::from(*p)).collect()
        })
    };
    if let Some(i) = v.iter().position(|p| !p.is_finite()) {
        return Err(invalid(format!("{what}[{i}] = {:?} is not finite", v[i])));
    }
    Ok(v)
}

/// `(N, 2)` finite float points named `what` (planar data: a section, a floor plan slice).
pub fn planar(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<nalgebra::Vector2<f64>>> {
    let a = as_ndarray(obj)
        .map_err(|e| invalid(format!("{what} must be an (N, 2) float array: {e}")))?;
    if a.ndim() != 2 || a.shape()[1] != 2 || a.dtype().kind() != b'f' {
        return Err(invalid(format!(
            "{what} must be an (N, 2) float array, got shape {} dtype {}",
            shape(&a),
            dtype_name(&a)
        )));
    }
    let a = a.call_method1("astype", ("float64",))?;
    let r: PyReadonlyArray2<f64> = a.extract()?;
    let v = r.as_array();
    let out: Vec<nalgebra::Vector2<f64>> = v
        .rows()
        .into_iter()
        .map(|r| nalgebra::Vector2::new(r[0], r[1]))
        .collect();
    if let Some(i) = out
        .iter()
        .position(|p| !(p.x.is_finite() && p.y.is_finite()))
    {
        return Err(invalid(format!("{what}[{i}] = {:?} is not finite", out[i])));
    }
    Ok(out)
}

/// A 4x4 rigid transform named `what`, as an isometry (the rotation block checked as in the
/// library's `se3::from_matrix`).
pub fn pose(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Isometry3<f64>> {
    let a = as_ndarray(obj).map_err(|e| invalid(format!("{what} must be a 4x4 array: {e}")))?;
    if a.shape() != [4, 4] {
        return Err(invalid(format!(
            "{what} must have shape (4, 4), got {}",
            shape(&a)
        )));
    }
    let a = a.call_method1("astype", ("float64",))?;
    let r: PyReadonlyArray2<f64> = a.extract()?;
    let v = r.as_array();
    let m: [[f64; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| v[[i, j]]));
    matrix_pose(&m, what)
}

fn matrix_pose(m: &[[f64; 4]; 4], what: &str) -> PyResult<Isometry3<f64>> {
    if let Some(v) = m.iter().flatten().find(|v| !v.is_finite()) {
        return Err(invalid(format!("{what} holds a non-finite entry ({v})")));
    }
    d2reg::se3::from_matrix(m, 1e-4).map_err(|e| invalid(format!("{what}: {}", e.message())))
}

/// `K` 4x4 transforms from a `(K, 4, 4)` array (or one `(4, 4)`).
pub fn poses(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<Isometry3<f64>>> {
    let a =
        as_ndarray(obj).map_err(|e| invalid(format!("{what} must be a (K, 4, 4) array: {e}")))?;
    if a.ndim() == 2 {
        return Ok(vec![pose(a.as_any(), what)?]);
    }
    if a.ndim() != 3 || a.shape()[1..] != [4, 4] {
        return Err(invalid(format!(
            "{what} must have shape (K, 4, 4), got {}",
            shape(&a)
        )));
    }
    let a = a.call_method1("astype", ("float64",))?;
    let r: PyReadonlyArray3<f64> = a.extract()?;
    let v = r.as_array();
    (0..v.shape()[0])
        .map(|k| {
            let m: [[f64; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| v[[k, i, j]]));
            matrix_pose(&m, &format!("{what}[{k}]"))
        })
        .collect()
}

/// A 4x4 float64 array of `t`.
pub fn matrix4<'py>(py: Python<'py>, t: &Isometry3<f64>) -> Bound<'py, PyArray2<f64>> {
    let m = d2reg::se3::to_matrix(t);
    let a = Array2::from_shape_fn((4, 4), |(i, j)| m[i][j]);
    PyArray2::from_owned_array(py, a)
}

/// An `n x m` float64 array from a row accessor.
pub fn matrix<'py>(
    py: Python<'py>,
    shape: (usize, usize),
    at: impl Fn(usize, usize) -> f64,
) -> Bound<'py, PyArray2<f64>> {
    PyArray2::from_owned_array(py, Array2::from_shape_fn(shape, |(i, j)| at(i, j)))
}
