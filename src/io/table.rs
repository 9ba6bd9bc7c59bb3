//! The format-neutral intermediate every reader produces: named columns of numbers. One
//! function turns it into a [`PointCloud`], so that the rules (which names are normals, what
//! becomes an attribute, how non-finite points are dropped) live in one place.

use glam::{DVec3, Vec3};

use super::error::ReadErrorKind;
use crate::cloud::{Curvature, PointCloud, MAX_COORD};

/// One column of values, kept in the narrowest type that holds the file's values exactly.
#[derive(Debug)]
pub(crate) enum ColumnData {
    /// Values from float32 fields and integers of up to 16 bits (exact in f32).
    F32(Vec<f32>),
    /// Values from float64 fields and 32/64-bit integers.
    F64(Vec<f64>),
}

impl ColumnData {
    fn len(&self) -> usize {
        match self {
            ColumnData::F32(v) => v.len(),
            ColumnData::F64(v) => v.len(),
        }
    }

    fn get(&self, i: usize) -> f64 {
        match self {
            ColumnData::F32(v) => f64::from(v[i]),
            ColumnData::F64(v) => v[i],
        }
    }

    fn into_f32(self) -> Vec<f32> {
        match self {
            ColumnData::F32(v) => v,
            ColumnData::F64(v) => v.into_iter().map(|x| x as f32).collect(),
        }
    }
}

/// A named column.
#[derive(Debug)]
pub(crate) struct Column {
    pub name: String,
    pub data: ColumnData,
}

/// Names that become normals, in x, y, z order.
const NORMAL_NAMES: [[&str; 3]; 2] = [["nx", "ny", "nz"], ["normal_x", "normal_y", "normal_z"]];
/// Names of a curvature frame, as [`super::write_ply`] and [`super::write_pcd`] write them.
pub(crate) const CURVATURE_NAMES: [&str; 8] =
    ["k1", "k2", "e1x", "e1y", "e1z", "e2x", "e2y", "e2z"];

/// Coordinates at or beyond this magnitude go through the f64 path so that the cloud gets a
/// non-zero origin (same threshold as `PointCloud::from_world`).
const LARGE: f32 = 1.0e4;

/// Builds the cloud from columns (all of the same length). Returns the cloud and the number of
/// points dropped for a non-finite coordinate.
pub(crate) fn assemble(
    mut columns: Vec<Column>,
    packed: Option<Vec<Vec3>>,
) -> Result<(PointCloud, usize), ReadErrorKind> {
    // A set, not a scan of the earlier names: a PCD field with COUNT 1000000 makes a million
    // columns from a one-point file, and the scan was a minutes-long quadratic loop.
    let mut seen = std::collections::HashSet::with_capacity(columns.len());
    if let Some(c) = columns.iter().find(|c| !seen.insert(c.name.as_str())) {
        return Err(ReadErrorKind::DuplicateField {
            field: c.name.clone(),
        });
    }
    let xyz = match packed {
        Some(p) => Xyz::Packed(p),
        None => {
            let mut xyz = Vec::with_capacity(3);
            for name in ["x", "y", "z"] {
                match columns.iter().position(|c| c.name == name) {
                    Some(i) => xyz.push(columns.remove(i).data),
                    None => return Err(ReadErrorKind::MissingField { field: name.into() }),
                }
            }
            Xyz::Columns(xyz)
        }
    };
    let normals = NORMAL_NAMES.iter().find_map(|names| {
        let found: Vec<usize> = names
            .iter()
            .filter_map(|n| columns.iter().position(|c| c.name == *n))
            .collect();
        (found.len() == 3).then_some(*names)
    });
    let normals = normals.map(|names| (names, names.map(|n| take_f32(&mut columns, n))));
    let has_curv = CURVATURE_NAMES
        .iter()
        .all(|n| columns.iter().any(|c| c.name == *n));
    let curv = has_curv.then(|| CURVATURE_NAMES.map(|n| take_f32(&mut columns, n)));

    let n = match &xyz {
        Xyz::Packed(p) => p.len(),
        Xyz::Columns(c) => c[0].len(),
    };
    if n == 0 {
        return Err(ReadErrorKind::Empty);
    }
    // Every reader fills every column once per record; checking it here means that the
    // indexing below cannot go out of bounds whatever a reader does.
    let ragged = |name: &str, found: usize| ReadErrorKind::CountMismatch {
        line: 0,
        what: format!("values of field `{name}` (columns of unequal length)"),
        expected: n as u64,
        found: found as u64,
    };
    if let Xyz::Columns(c) = &xyz {
        if let Some((k, col)) = c.iter().enumerate().find(|(_, col)| col.len() != n) {
            return Err(ragged(["x", "y", "z"][k], col.len()));
        }
    }
    if let Some(c) = columns.iter().find(|c| c.data.len() != n) {
        return Err(ragged(&c.name, c.data.len()));
    }
    for (names, arrays) in normals
        .iter()
        .map(|(nm, a)| (&nm[..], &a[..]))
        .chain(curv.iter().map(|a| (&CURVATURE_NAMES[..], &a[..])))
    {
        if let Some((k, a)) = arrays.iter().enumerate().find(|(_, a)| a.len() != n) {
            return Err(ragged(names[k], a.len()));
        }
    }
    let (mut cloud, kept) = positions(xyz)?;
    if cloud.is_empty() {
        return Err(ReadErrorKind::AllInvalid { points: n });
    }
    let dropped = n - cloud.len();
    // `kept` is None when every point was kept: per-point arrays are moved, not copied.
    let pick = |v: Vec<f32>| -> Vec<f32> {
        match &kept {
            None => v,
            Some(k) => k.iter().map(|&i| v[i]).collect(),
        }
    };
    // Lengths were checked above, so the setters cannot fail.
    let len_err = |e: crate::Error| ReadErrorKind::CountMismatch {
        line: 0,
        what: e.to_string(),
        expected: n as u64,
        found: 0,
    };
    if let Some((_, [x, y, z])) = normals {
        let (x, y, z) = (pick(x), pick(y), pick(z));
        let v = x
            .iter()
            .zip(&y)
            .zip(&z)
            .map(|((&x, &y), &z)| Vec3::new(x, y, z))
            .collect();
        cloud.set_normals(Some(v)).map_err(len_err)?;
    }
    if let Some(c) = curv {
        let c = c.map(pick);
        let v = (0..cloud.len())
            .map(|i| Curvature {
                k1: c[0][i],
                k2: c[1][i],
                e1: [c[2][i], c[3][i], c[4][i]],
                e2: [c[5][i], c[6][i], c[7][i]],
            })
            .collect();
        cloud.set_curvatures(Some(v)).map_err(len_err)?;
    }
    // The names are unique (checked above): appended at once, not looked up one by one.
    let attributes = columns
        .into_iter()
        .map(|c| crate::cloud::Attribute {
            values: pick(c.data.into_f32()),
            name: c.name,
        })
        .collect();
    cloud.append_attributes(attributes).map_err(len_err)?;
    Ok((cloud, dropped))
}

fn take_f32(columns: &mut Vec<Column>, name: &str) -> Vec<f32> {
    match columns.iter().position(|c| c.name == name) {
        Some(i) => columns.remove(i).data.into_f32(),
        None => Vec::new(),
    }
}

/// Positions as a reader delivers them.
enum Xyz {
    /// Float32 positions decoded in one pass.
    Packed(Vec<Vec3>),
    /// Three columns x, y, z.
    Columns(Vec<ColumnData>),
}

/// Builds the positions. Float32 coordinates of moderate size take a fast path (origin zero,
/// the vector moved into the cloud, no per-point index list); everything else goes through
/// f64 world coordinates and `PointCloud::from_world`. Returns the kept indices when points
/// were dropped.
fn positions(xyz: Xyz) -> Result<(PointCloud, Option<Vec<usize>>), ReadErrorKind> {
    let pts = match xyz {
        Xyz::Packed(p) => Some(p),
        Xyz::Columns(c) => match c.as_slice() {
            [ColumnData::F32(x), ColumnData::F32(y), ColumnData::F32(z)] => Some(
                x.iter()
                    .zip(y)
                    .zip(z)
                    .map(|((&x, &y), &z)| Vec3::new(x, y, z))
                    .collect(),
            ),
            _ => {
                return from_world(
                    (0..c[0].len())
                        .map(|i| [c[0].get(i), c[1].get(i), c[2].get(i)])
                        .collect(),
                )
            }
        },
    };
    let pts: Vec<Vec3> = pts.unwrap_or_default();
    if pts
        .iter()
        .all(|p| p.is_finite() && p.abs().max_element() < LARGE)
    {
        // `new` only refuses non-finite positions, excluded just above.
        return PointCloud::new(DVec3::ZERO, pts)
            .map(|c| (c, None))
            .map_err(|_| ReadErrorKind::AllInvalid { points: 0 });
    }
    from_world(pts.iter().map(|p| p.as_dvec3().to_array()).collect())
}

fn from_world(world: Vec<[f64; 3]>) -> Result<(PointCloud, Option<Vec<usize>>), ReadErrorKind> {
    for (point, p) in world.iter().enumerate() {
        if let Some(&value) = p.iter().find(|c| c.is_finite() && c.abs() > MAX_COORD) {
            return Err(ReadErrorKind::CoordinateOutOfRange {
                point,
                value,
                limit: MAX_COORD,
            });
        }
    }
    let crate::cloud::Filtered {
        cloud,
        kept,
        report,
    } = PointCloud::from_world(&world);
    Ok((cloud, (report.dropped > 0).then_some(kept)))
}
