//! `d2reg.PointCloud`, `d2reg.read` and `d2reg.write`.

use std::path::PathBuf;
use std::sync::Arc;

use numpy::ndarray::Array2;
use numpy::PyArray2;
use pyo3::prelude::*;

use crate::arrays;
use crate::errors::{invalid, IntoPy};

/// A point cloud: float64 world coordinates (kept as float32 offsets from a float64 origin, so
/// georeferenced scans keep their precision), with optional normals.
#[pyclass(name = "PointCloud", module = "d2reg", frozen)]
pub struct PointCloud {
    /// Shared, so that passing a cloud to a call does not copy it.
    pub inner: Arc<d2reg::PointCloud>,
}

impl PointCloud {
    /// A cloud from `(N, 3)` points and optional `(N, 3)` normals.
    pub fn from_arrays(
        points: &Bound<'_, PyAny>,
        normals: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let mut cloud = arrays::cloud(points, "points")?;
        if let Some(nrm) = normals {
            let v = arrays::normals(nrm, "normals")?;
            if v.len() != cloud.len() {
                return Err(invalid(format!(
                    "normals has {} rows but points has {}",
                    v.len(),
                    cloud.len()
                )));
            }
            cloud.set_normals(Some(v)).py()?;
        }
        Ok(Self {
            inner: Arc::new(cloud),
        })
    }
}

#[pymethods]
impl PointCloud {
    #[new]
    #[pyo3(signature = (points, normals = None))]
    fn new(points: &Bound<'_, PyAny>, normals: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        Self::from_arrays(points, normals)
    }

    /// `(N, 3)` float64 world coordinates (a new array).
    #[getter]
    fn points<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let c = &self.inner;
        let o = c.origin();
        let p = c.positions();
        let a = Array2::from_shape_fn((p.len(), 3), |(i, j)| o[j] + p[i][j] as f64);
        PyArray2::from_owned_array(py, a)
    }

    /// `(N, 3)` float32 unit normals, or None.
    #[getter]
    fn normals<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f32>>> {
        self.inner.normals().map(|n| {
            let a = Array2::from_shape_fn((n.len(), 3), |(i, j)| n[i][j]);
            PyArray2::from_owned_array(py, a)
        })
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }

    fn __repr__(&self) -> String {
        let c = &self.inner;
        let bounds = c
            .bounds()
            .map(|(lo, hi)| {
                let o = c.origin();
                let (lo, hi) = (o + lo.as_dvec3(), o + hi.as_dvec3());
                format!(
                    ", bounds=[({:.4}, {:.4}, {:.4}), ({:.4}, {:.4}, {:.4})]",
                    lo.x, lo.y, lo.z, hi.x, hi.y, hi.z
                )
            })
            .unwrap_or_default();
        format!(
            "PointCloud({} points{}{})",
            c.len(),
            if c.normals().is_some() {
                ", with normals"
            } else {
                ""
            },
            bounds
        )
    }
}

/// A path argument: `str` or any `os.PathLike`.
pub fn path_arg(obj: &Bound<'_, PyAny>) -> Option<PathBuf> {
    obj.extract::<PathBuf>().ok()
}

/// A cloud argument: a `PointCloud`, an `(N, 3)` array, or a path to read. Paths are read with
/// the GIL released.
pub fn cloud_arg(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    what: &str,
) -> PyResult<Arc<d2reg::PointCloud>> {
    if let Ok(c) = obj.cast::<PointCloud>() {
        return Ok(c.get().inner.clone());
    }
    if obj.is_instance_of::<pyo3::types::PyString>() || obj.hasattr("__fspath__")? {
        let path = path_arg(obj).ok_or_else(|| invalid(format!("{what}: not a path")))?;
        return py
            .detach(|| d2reg::io::read(&path).map(|l| Arc::new(l.cloud)))
            .map_err(|e| crate::errors::to_py(e.into()));
    }
    PointCloud::from_arrays(obj, None)
        .map(|c| c.inner)
        .map_err(|e| invalid(format!("{what}: {}", e.value(py))))
}

/// Reads a point cloud file (PLY, PCD, XYZ/CSV text, LAS/LAZ), with its normals when it has
/// them. Points with a non-finite coordinate are left out, with a `UserWarning` that counts
/// them (as the command line warns).
#[pyfunction]
pub fn read(py: Python<'_>, path: PathBuf) -> PyResult<PointCloud> {
    let loaded = py
        .detach(|| d2reg::io::read(&path))
        .map_err(|e| crate::errors::to_py(e.into()))?;
    if loaded.dropped > 0 {
        let message = format!(
            "{}: {} points with a non-finite coordinate are left out",
            path.display(),
            loaded.dropped
        );
        let message = std::ffi::CString::new(message).unwrap_or_default();
        let category = py.get_type::<pyo3::exceptions::PyUserWarning>();
        PyErr::warn(py, category.as_any(), &message, 1)?;
    }
    Ok(PointCloud {
        inner: Arc::new(loaded.cloud),
    })
}

/// Writes `cloud` to `path`, as PLY (binary) or PCD (binary) by the extension. The file is
/// written to a temporary name and renamed, so an existing file is replaced only by a whole
/// new one.
#[pyfunction]
pub fn write(py: Python<'_>, path: PathBuf, cloud: &Bound<'_, PyAny>) -> PyResult<()> {
    let cloud = cloud_arg(py, cloud, "cloud")?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    py.detach(|| match ext.as_deref() {
        Some("ply") => d2reg::io::write_ply(&path, &cloud).map_err(d2reg::Error::from),
        Some("pcd") => d2reg::io::write_pcd(&path, &cloud, d2reg::io::PcdEncoding::Binary)
            .map_err(d2reg::Error::from),
        _ => Err(d2reg::Error::InvalidInput(format!(
            "{}: unknown extension (expected .ply or .pcd)",
            path.display()
        ))),
    })
    .py()
}
