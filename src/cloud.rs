//! The point cloud: f32 working coordinates relative to an f64 origin, plus optional normals,
//! principal-curvature frames and named scalar attributes.
//!
//! Why an f64 origin: georeferenced scans carry coordinates such as UTM northings of 4,500,000 m,
//! where an f32 has a resolution of 0.5 m. Every per-point computation (CPU and GPU) runs in f32
//! on coordinates relative to `origin`, which keeps sub-millimetre precision for clouds up to a
//! few kilometres across; poses and reductions are kept in f64.

use std::sync::Arc;

use bytemuck::{Pod, Zeroable};
use glam::{DVec3, Vec3};

use crate::error::Error;

/// Principal curvatures and directions of the surface at one point, in the frame of its normal.
///
/// `k1 >= k2` (signed, in 1/length units). A positive curvature means the surface bends toward
/// `+n` (the centre of curvature lies on the side the normal points to). `e1`, `e2` are unit
/// principal directions, orthogonal to each other and to the normal.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Curvature {
    /// Larger principal curvature.
    pub k1: f32,
    /// Smaller principal curvature.
    pub k2: f32,
    /// Principal direction of `k1`.
    pub e1: [f32; 3],
    /// Principal direction of `k2`.
    pub e2: [f32; 3],
}

/// A named per-point scalar attribute (intensity, red, green, blue, ...), kept through
/// reading, preprocessing and writing.
#[derive(Clone, Debug, PartialEq)]
pub struct Attribute {
    /// Property name as in the source file (e.g. `intensity`, `scalar_intensity`, `red`).
    pub name: String,
    /// One value per point.
    pub values: Vec<f32>,
}

/// A point cloud in f32 working coordinates relative to an f64 origin.
///
/// Invariant: every per-point array has `len()` entries and every position is finite.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    origin: DVec3,
    positions: Vec<Vec3>,
    normals: Option<Vec<Vec3>>,
    curvatures: Option<Vec<Curvature>>,
    attributes: Vec<Attribute>,
    viewpoint: Option<DVec3>,
    /// The nearest-neighbour graph a surface pass found on these positions, kept for the
    /// registration's model (see [`NeighborCache`]).
    pub(crate) neighbors: NeighborCache,
}

/// For every point, its [`crate::field::MODEL_NEIGHBORS`] nearest other points, as the normal
/// estimation found them: the registration's model needs exactly that graph, and finding it again
/// cost as much as the rest of the model's packing. Derived data: it takes no part in equality,
/// and anything that moves or reorders the positions drops it.
///
/// (The one place `cloud` names `field`: the graph's width is the model's. Kept rather than
/// moving the constant, since the cache exists only to hand the model its graph.)
#[derive(Clone, Default)]
pub(crate) struct NeighborCache(pub Option<Arc<Vec<[u32; crate::field::MODEL_NEIGHBORS]>>>);

impl PartialEq for NeighborCache {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for NeighborCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.0 {
            Some(rows) => write!(f, "NeighborCache({} rows)", rows.len()),
            None => write!(f, "NeighborCache(none)"),
        }
    }
}

/// Largest coordinate magnitude accepted, by the cloud's constructors and the readers
/// ([`crate::io::MAX_COORD`] is the same constant): Earth-centred coordinates in millimetres stay
/// well inside, and f64 still resolves 0.1 mm here. Beyond it a centroid origin would leave the
/// f32 working coordinates without precision or overflow them.
pub const MAX_COORD: f64 = 1.0e12;

/// How many points a constructor dropped because a coordinate was NaN or infinite.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FiniteReport {
    /// Points dropped for a non-finite coordinate (or, where the constructor says so, one
    /// beyond ±[`MAX_COORD`]).
    pub dropped: usize,
}

/// What the filtering constructors ([`PointCloud::from_world`],
/// [`PointCloud::from_f32_filtered`]) return: the cloud of the points kept, where each came
/// from, and how many were dropped.
#[derive(Clone, Debug)]
pub struct Filtered {
    /// The points kept.
    pub cloud: PointCloud,
    /// For each point of [`Self::cloud`], its index in the input (ascending), so that callers
    /// can carry other per-point data along.
    pub kept: Vec<usize>,
    /// How many points were dropped.
    pub report: FiniteReport,
}

impl PointCloud {
    /// A cloud from working coordinates relative to `origin`.
    ///
    /// Returns [`Error::InvalidInput`] if a position is not finite (use
    /// [`PointCloud::from_world`] to filter instead).
    pub fn new(origin: DVec3, positions: Vec<Vec3>) -> Result<Self, Error> {
        if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "point {i} has a non-finite coordinate {:?}",
                positions[i]
            )));
        }
        if !origin.is_finite() {
            return Err(Error::InvalidInput(format!(
                "origin {origin:?} is not finite"
            )));
        }
        // The readers' limit on world coordinates (`io::MAX_COORD`): beyond it the f32 working
        // coordinates keep no useful precision, and near f32::MAX their differences (extents,
        // bounds, grid keys) overflow.
        let limit = MAX_COORD;
        if let Some(i) = positions
            .iter()
            .position(|p| (origin + p.as_dvec3()).abs().max_element() > limit)
        {
            return Err(Error::InvalidInput(format!(
                "point {i} (origin {origin:?} + {:?}) has a world coordinate beyond ±{limit:e}",
                positions[i]
            )));
        }
        Ok(Self {
            origin,
            positions,
            ..Default::default()
        })
    }

    /// A cloud from f64 world coordinates. Points with a non-finite coordinate, or one beyond
    /// ±[`MAX_COORD`] (the readers' limit, past which the f32 working coordinates
    /// keep no useful precision), are dropped and counted; the origin is chosen as the rounded
    /// centroid of the kept points so that the f32 working coordinates stay small.
    ///
    /// Returns the cloud, the indices (into `points`) of the points kept, so that callers can
    /// carry other per-point data along, and the count dropped.
    pub fn from_world(points: &[[f64; 3]]) -> Filtered {
        let limit = MAX_COORD;
        let kept: Vec<usize> = (0..points.len())
            .filter(|&i| points[i].iter().all(|c| c.is_finite() && c.abs() <= limit))
            .collect();
        let origin = choose_origin(kept.iter().map(|&i| DVec3::from(points[i])));
        let positions = kept
            .iter()
            .map(|&i| (DVec3::from(points[i]) - origin).as_vec3())
            .collect();
        let report = FiniteReport {
            dropped: points.len() - kept.len(),
        };
        Filtered {
            cloud: Self {
                origin,
                positions,
                ..Default::default()
            },
            kept,
            report,
        }
    }

    /// A cloud from f32 coordinates that are already in working units (origin zero), dropping
    /// points with a non-finite coordinate or one beyond ±[`MAX_COORD`]. Returns the
    /// kept indices and the count dropped.
    pub fn from_f32_filtered(points: &[[f32; 3]]) -> Filtered {
        let limit = MAX_COORD as f32;
        let kept: Vec<usize> = (0..points.len())
            .filter(|&i| points[i].iter().all(|c| c.is_finite() && c.abs() <= limit))
            .collect();
        let positions = kept.iter().map(|&i| Vec3::from(points[i])).collect();
        let report = FiniteReport {
            dropped: points.len() - kept.len(),
        };
        Filtered {
            cloud: Self {
                positions,
                ..Default::default()
            },
            kept,
            report,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// True if the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The f64 origin that working coordinates are relative to.
    pub fn origin(&self) -> DVec3 {
        self.origin
    }

    /// Working coordinates (relative to [`origin`](Self::origin)).
    pub fn positions(&self) -> &[Vec3] {
        &self.positions
    }

    /// Mutable working coordinates. Callers must keep them finite.
    pub fn positions_mut(&mut self) -> &mut [Vec3] {
        self.neighbors = NeighborCache::default();
        &mut self.positions
    }

    /// The world (f64) coordinates of point `i`.
    pub fn world(&self, i: usize) -> DVec3 {
        self.origin + self.positions[i].as_dvec3()
    }

    /// Every point's world (f64) coordinates as plain arrays, the inverse of
    /// [`Self::from_world`] (up to the f32 rounding of the working coordinates), for callers
    /// that keep points as `[f64; 3]` rather than glam vectors.
    pub fn world_points(&self) -> Vec<[f64; 3]> {
        (0..self.len()).map(|i| self.world(i).to_array()).collect()
    }

    /// Unit normals, if present.
    pub fn normals(&self) -> Option<&[Vec3]> {
        self.normals.as_deref()
    }

    /// Principal curvature frames, if present.
    pub fn curvatures(&self) -> Option<&[Curvature]> {
        self.curvatures.as_deref()
    }

    /// Named scalar attributes.
    pub fn attributes(&self) -> &[Attribute] {
        &self.attributes
    }

    /// The attribute called `name`, if present.
    pub fn attribute(&self, name: &str) -> Option<&[f32]> {
        self.attributes
            .iter()
            .find(|a| a.name == name)
            .map(|a| a.values.as_slice())
    }

    /// The sensor position recorded with the cloud (PCD `VIEWPOINT`), in world coordinates.
    pub fn viewpoint(&self) -> Option<DVec3> {
        self.viewpoint
    }

    /// Sets the recorded sensor position (world coordinates).
    pub fn set_viewpoint(&mut self, viewpoint: Option<DVec3>) {
        self.viewpoint = viewpoint;
    }

    /// Sets (or clears) the normals. Errors if the length does not match.
    pub fn set_normals(&mut self, normals: Option<Vec<Vec3>>) -> Result<(), Error> {
        self.check_len("normals", normals.as_ref().map(Vec::len))?;
        self.normals = normals;
        Ok(())
    }

    /// Sets (or clears) the curvature frames. Errors if the length does not match.
    pub fn set_curvatures(&mut self, curvatures: Option<Vec<Curvature>>) -> Result<(), Error> {
        self.check_len("curvatures", curvatures.as_ref().map(Vec::len))?;
        self.curvatures = curvatures;
        Ok(())
    }

    /// Adds or replaces a named attribute. Errors if the length does not match.
    pub fn set_attribute(&mut self, name: &str, values: Vec<f32>) -> Result<(), Error> {
        self.check_len(name, Some(values.len()))?;
        match self.attributes.iter_mut().find(|a| a.name == name) {
            Some(a) => a.values = values,
            None => self.attributes.push(Attribute {
                name: name.to_string(),
                values,
            }),
        }
        Ok(())
    }

    /// Appends attributes whose names are known to be new and distinct (a reader's columns,
    /// checked for duplicates there): no per-name search, which is quadratic over thousands
    /// of columns. Errors, changing nothing, if a length does not match.
    pub(crate) fn append_attributes(&mut self, attributes: Vec<Attribute>) -> Result<(), Error> {
        for a in &attributes {
            self.check_len(&a.name, Some(a.values.len()))?;
        }
        self.attributes.extend(attributes);
        Ok(())
    }

    fn check_len(&self, what: &str, len: Option<usize>) -> Result<(), Error> {
        match len {
            Some(n) if n != self.len() => Err(Error::InvalidInput(format!(
                "{what} has {n} entries for a cloud of {} points",
                self.len()
            ))),
            _ => Ok(()),
        }
    }

    /// A new cloud with the points at `indices` (in that order), every attribute carried along.
    /// An index may repeat.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] naming the first index that is not below [`Self::len`].
    pub fn select(&self, indices: &[usize]) -> Result<PointCloud, Error> {
        if let Some((k, &i)) = indices.iter().enumerate().find(|(_, &i)| i >= self.len()) {
            return Err(Error::InvalidInput(format!(
                "select: index {i} (entry {k}) is out of range for a cloud of {} points",
                self.len()
            )));
        }
        Ok(self.gather(indices))
    }

    /// [`Self::select`] for indices the caller derived from this cloud's own range (filters,
    /// sorts, samples), which need no check; panics on an index out of range.
    pub(crate) fn gather(&self, indices: &[usize]) -> PointCloud {
        // In parallel (a gather per array, in order): the zero filter and the spatial sorts
        // select whole scans, and each gather is a pass over megabytes.
        fn pick<T: Copy + Send + Sync>(v: &[T], indices: &[usize]) -> Vec<T> {
            use rayon::prelude::*;
            indices
                .par_iter()
                .with_min_len(4096)
                .map(|&i| v[i])
                .collect()
        }
        PointCloud {
            origin: self.origin,
            positions: pick(&self.positions, indices),
            normals: self.normals.as_ref().map(|n| pick(n, indices)),
            curvatures: self.curvatures.as_ref().map(|c| pick(c, indices)),
            attributes: self
                .attributes
                .iter()
                .map(|a| Attribute {
                    name: a.name.clone(),
                    values: pick(&a.values, indices),
                })
                .collect(),
            viewpoint: self.viewpoint,
            neighbors: NeighborCache::default(),
        }
    }

    /// Moves the origin to `origin`, rewriting working coordinates so that world coordinates
    /// are unchanged (up to f32 rounding of the new working coordinates).
    pub fn rebase(&mut self, origin: DVec3) {
        // Shift in f64 per point so that the rounding of the shift is not added to every point.
        let delta = self.origin - origin;
        if delta == DVec3::ZERO {
            return;
        }
        for p in &mut self.positions {
            *p = (p.as_dvec3() + delta).as_vec3();
        }
        self.origin = origin;
        self.neighbors = NeighborCache::default();
    }

    /// The cloud moved by a rigid motion `t` of world coordinates (`x ↦ t x`), normals and
    /// curvature directions rotated with it. The origin moves with the cloud's centroid so that
    /// working coordinates stay small; positions are transformed in f64.
    pub fn transformed(&self, t: &nalgebra::Isometry3<f64>) -> PointCloud {
        let o = self.origin;
        let c = self.centroid().unwrap_or(Vec3::ZERO).as_dvec3() + o;
        let moved = t * nalgebra::Point3::new(c.x, c.y, c.z);
        let new_origin = if moved.coords.abs().max() < 1.0e4 {
            DVec3::ZERO
        } else {
            DVec3::new(moved.x, moved.y, moved.z).round()
        };
        let r = t.rotation;
        let rot = |v: Vec3| {
            let w = r * nalgebra::Vector3::new(v.x as f64, v.y as f64, v.z as f64);
            Vec3::new(w.x as f32, w.y as f32, w.z as f32)
        };
        let positions = self
            .positions
            .iter()
            .map(|p| {
                let w = o + p.as_dvec3();
                let m = t * nalgebra::Point3::new(w.x, w.y, w.z);
                (DVec3::new(m.x, m.y, m.z) - new_origin).as_vec3()
            })
            .collect();
        PointCloud {
            origin: new_origin,
            positions,
            normals: self
                .normals
                .as_ref()
                .map(|n| n.iter().map(|v| rot(*v)).collect()),
            curvatures: self.curvatures.as_ref().map(|cs| {
                cs.iter()
                    .map(|c| Curvature {
                        e1: rot(Vec3::from(c.e1)).to_array(),
                        e2: rot(Vec3::from(c.e2)).to_array(),
                        ..*c
                    })
                    .collect()
            }),
            attributes: self.attributes.clone(),
            viewpoint: self.viewpoint.map(|v| {
                let m = t * nalgebra::Point3::new(v.x, v.y, v.z);
                DVec3::new(m.x, m.y, m.z)
            }),
            neighbors: NeighborCache::default(),
        }
    }

    /// Axis-aligned bounding box of the working coordinates, `None` for an empty cloud.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        let first = *self.positions.first()?;
        Some(
            self.positions
                .iter()
                .fold((first, first), |(lo, hi), p| (lo.min(*p), hi.max(*p))),
        )
    }

    /// [`Self::bounds`] in world coordinates.
    pub fn world_bounds(&self) -> Option<(DVec3, DVec3)> {
        let (lo, hi) = self.bounds()?;
        Some((lo.as_dvec3() + self.origin, hi.as_dvec3() + self.origin))
    }

    /// Centroid of the working coordinates (f64 accumulation), `None` for an empty cloud.
    pub fn centroid(&self) -> Option<Vec3> {
        if self.is_empty() {
            return None;
        }
        let s = self
            .positions
            .iter()
            .fold(DVec3::ZERO, |s, p| s + p.as_dvec3());
        Some((s / self.len() as f64).as_vec3())
    }
}

/// The rounded centroid of a set of world points: working coordinates stay small, and a round
/// origin keeps written files readable.
fn choose_origin(points: impl Iterator<Item = DVec3>) -> DVec3 {
    let (sum, n) = points.fold((DVec3::ZERO, 0usize), |(s, n), p| (s + p, n + 1));
    if n == 0 {
        return DVec3::ZERO;
    }
    let c = sum / n as f64;
    // Only move the origin when coordinates are large enough for f32 to lose precision.
    if c.abs().max_element() < 1.0e4 {
        DVec3::ZERO
    } else {
        c.round()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coordinates_beyond_max_coord_are_refused_or_dropped_not_made_infinite() {
        // Finite in f64 but not in f32 (1e39), or f32 values whose differences overflow (3e38):
        // the extent turned infinite and the error later named a cell size nobody gave.
        let Filtered {
            cloud: c,
            kept,
            report,
        } = PointCloud::from_world(&[[1e39, 0.0, 0.0], [-1e39, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        assert_eq!((c.len(), kept, report.dropped), (1, vec![2], 2));
        assert!(c.positions().iter().all(|p| p.is_finite()));
        let Filtered {
            cloud: c, report, ..
        } = PointCloud::from_f32_filtered(&[[3e38, 0.0, 0.0], [1.0, 2.0, 3.0]]);
        assert_eq!((c.len(), report.dropped), (1, 1));
        let e = PointCloud::new(DVec3::ZERO, vec![Vec3::ZERO, Vec3::new(3e38, 0.0, 0.0)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("point 1") && e.contains("beyond"), "{e}");
        // The limit is on world coordinates, origin included.
        let e = PointCloud::new(DVec3::splat(1e13), vec![Vec3::ZERO])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("point 0") && e.contains("world coordinate"),
            "{e}"
        );
        assert!(PointCloud::new(DVec3::splat(6e11), vec![Vec3::splat(6e11)]).is_err());
        assert!(PointCloud::new(DVec3::splat(5e11), vec![Vec3::splat(4e11)]).is_ok());
    }

    #[test]
    fn georeferenced_points_keep_submillimetre_precision() {
        let base = [500_000.123_456, 4_500_000.654_321, 200.5];
        let pts: Vec<[f64; 3]> = (0..100)
            .map(|i| {
                [
                    base[0] + i as f64 * 0.0001,
                    base[1] - i as f64 * 0.0003,
                    base[2],
                ]
            })
            .collect();
        let Filtered {
            cloud,
            kept,
            report: rep,
        } = PointCloud::from_world(&pts);
        assert_eq!(rep.dropped, 0);
        assert_eq!(kept.len(), 100);
        let back = cloud.world_points();
        assert_eq!(back.len(), 100);
        assert!(back
            .iter()
            .zip(&pts)
            .all(|(b, p)| (0..3).all(|k| (b[k] - p[k]).abs() < 1e-4)));
        for (i, p) in pts.iter().enumerate() {
            let w = cloud.world(i);
            assert!(
                (w - DVec3::from(*p)).abs().max_element() < 1e-4,
                "{w:?} vs {p:?}"
            );
        }
    }

    #[test]
    fn non_finite_points_are_dropped_and_counted() {
        let pts = [
            [0.0, 0.0, 0.0],
            [f64::NAN, 1.0, 1.0],
            [1.0, f64::INFINITY, 0.0],
            [1.0, 2.0, 3.0],
        ];
        let Filtered {
            cloud,
            kept,
            report: rep,
        } = PointCloud::from_world(&pts);
        assert_eq!(rep.dropped, 2);
        assert_eq!(kept, vec![0, 3]);
        assert_eq!(cloud.len(), 2);
        assert!(PointCloud::new(DVec3::ZERO, vec![Vec3::new(f32::NAN, 0.0, 0.0)]).is_err());
    }

    #[test]
    fn select_carries_attributes_and_lengths_are_checked() {
        let mut c = PointCloud::new(DVec3::ZERO, vec![Vec3::X, Vec3::Y, Vec3::Z]).unwrap();
        c.set_attribute("intensity", vec![1.0, 2.0, 3.0]).unwrap();
        c.set_normals(Some(vec![Vec3::Z; 3])).unwrap();
        assert!(c.set_attribute("bad", vec![1.0]).is_err());
        let s = c.select(&[2, 0]).unwrap();
        assert_eq!(s.positions(), &[Vec3::Z, Vec3::X]);
        assert_eq!(s.attribute("intensity").unwrap(), &[3.0, 1.0]);
        assert_eq!(s.normals().unwrap().len(), 2);
        let e = c.select(&[0, 3]).unwrap_err();
        assert!(
            matches!(&e, Error::InvalidInput(m) if m.contains("index 3") && m.contains("3 points")),
            "{e}"
        );
    }
}
