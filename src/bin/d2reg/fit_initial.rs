//! `d2reg fit ... --initial FILE`: a control net to start from, in the JSON that `--json`
//! writes (so a fit can be refined, or continued with other options), or written by hand:
//! `{"degree": 3, "closed": true, "control_points": [[x, y, z], ...]}` for a curve (knots
//! uniform unless `"knots"` is given), `{"degree": [3, 3], "control_points_shape": [nu, nv],
//! "control_points": [...]}` for a surface (`u` index major; `"knots_u"`, `"knots_v"`
//! optional). Control points are world coordinates (`[x, y]` is `z = 0`).

use std::path::Path;

use d2reg::fit::{BSplineCurve, BSplineSurface, KnotVector};
use d2reg::Error;
use glam::DVec3;
use nalgebra::SVector;
use serde_json::Value;

fn bad(path: &Path, msg: String) -> Error {
    Error::InvalidInput(format!("--initial {}: {msg}", path.display()))
}

fn read(path: &Path, kind: &str) -> Result<Value, Error> {
    let text = d2reg::io::read_small_text(path, 64 << 20).map_err(|e| bad(path, e.to_string()))?;
    let v: Value = serde_json::from_slice(&text).map_err(|e| bad(path, e.to_string()))?;
    match v.get("kind").and_then(Value::as_str) {
        Some(k) if k != kind => Err(bad(path, format!("a {k}, not a {kind}"))),
        _ => Ok(v),
    }
}

fn usize_field(path: &Path, v: &Value, name: &str) -> Result<usize, Error> {
    v.as_u64().map(|d| d as usize).ok_or_else(|| {
        bad(
            path,
            format!("\"{name}\" must be a non-negative integer, got {v}"),
        )
    })
}

fn numbers(path: &Path, v: &Value, name: &str) -> Result<Vec<f64>, Error> {
    let arr = v
        .as_array()
        .ok_or_else(|| bad(path, format!("{name} must be an array of numbers")))?;
    arr.iter()
        .enumerate()
        .map(|(i, x)| {
            x.as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(path, format!("{name}[{i}] is {x}, not a finite number")))
        })
        .collect()
}

fn control_world(path: &Path, v: &Value) -> Result<Vec<DVec3>, Error> {
    let arr = v["control_points"]
        .as_array()
        .ok_or_else(|| bad(path, "\"control_points\" must be an array of points".into()))?;
    arr.iter()
        .enumerate()
        .map(|(i, p)| {
            let c = numbers(path, p, &format!("control_points[{i}]"))?;
            match c.len() {
                2 => Ok(DVec3::new(c[0], c[1], 0.0)),
                3 => Ok(DVec3::new(c[0], c[1], c[2])),
                n => Err(bad(
                    path,
                    format!("control_points[{i}] has {n} coordinates (2 or 3)"),
                )),
            }
        })
        .collect()
}

/// Knots of `n` control points: the given ones (clamped: `n + p + 1`; periodic: the unrolled
/// `n + 2p + 1` that `--json` writes, or the `n + 1` break points), or uniform.
fn knots(
    path: &Path,
    given: Option<&Value>,
    name: &str,
    n: usize,
    degree: usize,
    periodic: bool,
) -> Result<KnotVector, Error> {
    let fit_err = |e: d2reg::fit::FitError| bad(path, format!("\"{name}\": {e}"));
    let Some(k) = given.filter(|k| !k.is_null()) else {
        return if periodic {
            KnotVector::periodic_uniform(n, degree)
        } else {
            KnotVector::clamped_uniform(n, degree)
        }
        .map_err(fit_err);
    };
    let k = numbers(path, k, &format!("\"{name}\""))?;
    if periodic {
        if k.len() == n + 1 {
            return KnotVector::periodic(&k, degree).map_err(fit_err);
        }
        if k.len() == n + 2 * degree + 1 {
            return KnotVector::periodic(&k[degree..=degree + n], degree).map_err(fit_err);
        }
        return Err(bad(
            path,
            format!(
                "\"{name}\" has {} values; a closed curve of {n} control points and degree \
                 {degree} takes {} break points or {} unrolled knots",
                k.len(),
                n + 1,
                n + 2 * degree + 1
            ),
        ));
    }
    if k.len() != n + degree + 1 {
        return Err(bad(
            path,
            format!(
                "\"{name}\" has {} values; {n} control points of degree {degree} take {}",
                k.len(),
                n + degree + 1
            ),
        ));
    }
    KnotVector::clamped(k, degree).map_err(fit_err)
}

/// The curve of `path` in the fit's frame (`to_local`: world to the fit's coordinates).
pub fn curve<const D: usize>(
    path: &Path,
    to_local: &dyn Fn(DVec3) -> SVector<f64, D>,
) -> Result<BSplineCurve<D>, Error> {
    let v = read(path, "curve")?;
    let degree = usize_field(path, &v["degree"], "degree")?;
    let closed = v["closed"].as_bool().unwrap_or(false);
    let control: Vec<SVector<f64, D>> =
        control_world(path, &v)?.into_iter().map(to_local).collect();
    let k = knots(path, v.get("knots"), "knots", control.len(), degree, closed)?;
    BSplineCurve::new(k, control).map_err(|e| bad(path, e.to_string()))
}

/// The surface of `path` in the fit's frame.
pub fn surface(
    path: &Path,
    to_local: &dyn Fn(DVec3) -> SVector<f64, 3>,
) -> Result<BSplineSurface, Error> {
    let v = read(path, "surface")?;
    let (du, dv) = match &v["degree"] {
        Value::Array(a) if a.len() == 2 => (
            usize_field(path, &a[0], "degree[0]")?,
            usize_field(path, &a[1], "degree[1]")?,
        ),
        d => {
            let d = usize_field(path, d, "degree")?;
            (d, d)
        }
    };
    let shape = v["control_points_shape"]
        .as_array()
        .filter(|a| a.len() == 2)
        .ok_or_else(|| bad(path, "\"control_points_shape\" must be [nu, nv]".into()))?;
    let nu = usize_field(path, &shape[0], "control_points_shape[0]")?;
    let nv = usize_field(path, &shape[1], "control_points_shape[1]")?;
    let control: Vec<SVector<f64, 3>> =
        control_world(path, &v)?.into_iter().map(to_local).collect();
    if control.len() != nu * nv {
        return Err(bad(
            path,
            format!("{} control points for a {nu} x {nv} net", control.len()),
        ));
    }
    let ku = knots(path, v.get("knots_u"), "knots_u", nu, du, false)?;
    let kv = knots(path, v.get("knots_v"), "knots_v", nv, dv, false)?;
    BSplineSurface::new(ku, kv, control).map_err(|e| bad(path, e.to_string()))
}
