//! Free space seen by the target's sensor: a candidate pose that puts source points in front
//! of the target's surface, where the target's sensor looked through empty space, is
//! contradicted by the target itself. Fused room fragments make this a strong test of the
//! wrong poses that lay a large plane on a large plane (a floor on a floor, a wall on a wall)
//! and leave the rest of the source floating in the room.
//!
//! The target's points are binned by direction from the sensor (azimuth and elevation about
//! the axis from the sensor to the target's centroid), each bin keeping its nearest range: a
//! depth map of what the sensor saw first. A source point whose bin holds a range is *seen*;
//! it lies in free space when it is nearer the sensor than that range by more than `margin`.
//! Points in empty bins or behind the surface say nothing (occluded, or outside the view).
//!
//! The test needs the sensor where it stood: [`sensor_of`] takes it only when it lies outside
//! the target's bounding box, as a camera's does (RGB-D frames and the fragments fused from
//! them). A sensor inside the box may be a LiDAR's, or the origin inside an object scan, where
//! rays from it mean nothing; the search then does without the test.

use glam::DVec3;
use nalgebra::{Isometry3, Point3};

use crate::cloud::PointCloud;

use super::FeatureNormals;

/// The sensor of `target` for the free-space test: the point its feature normals face
/// ([`FeatureNormals::toward`]) when that lies outside its bounding box; `None` otherwise.
pub fn sensor_of(target: &PointCloud, normals: FeatureNormals) -> Option<DVec3> {
    if normals != FeatureNormals::Sensor {
        return None;
    }
    let (lo, hi) = target.world_bounds()?;
    let s = normals.toward(target);
    (s.clamp(lo, hi) != s).then_some(s)
}

/// The target's depth map from its sensor.
pub struct FreeSpace {
    sensor: DVec3,
    /// Orthonormal frame: `forward` toward the target's centroid, `right`, `up`.
    axes: [DVec3; 3],
    /// Angular size of a bin (radians).
    bin: f64,
    /// First bin's indices and the grid's size.
    lo: [i64; 2],
    size: [usize; 2],
    /// Nearest range per bin (infinite: empty).
    range: Vec<f64>,
}

impl FreeSpace {
    /// The depth map of `target` (world points) seen from `sensor`, with bins of `bin`
    /// radians. `None` for an empty target, a target at the sensor, or a bin that is not
    /// positive.
    pub fn new(target: &[Point3<f64>], sensor: DVec3, bin: f64) -> Option<Self> {
        if target.is_empty() || !(bin > 0.0 && bin.is_finite()) {
            return None;
        }
        let n = target.len() as f64;
        let c = target
            .iter()
            .fold(DVec3::ZERO, |s, p| s + DVec3::new(p.x, p.y, p.z))
            / n;
        let forward = (c - sensor).try_normalize()?;
        let helper = if forward.y.abs() < 0.9 {
            DVec3::Y
        } else {
            DVec3::X
        };
        let right = helper.cross(forward).normalize();
        let up = forward.cross(right);
        let mut map = Self {
            sensor,
            axes: [forward, right, up],
            bin,
            lo: [0; 2],
            size: [0; 2],
            range: Vec::new(),
        };
        let cells: Vec<([i64; 2], f64)> = target.iter().filter_map(|p| map.cell(p)).collect();
        let (mut lo, mut hi) = ([i64::MAX; 2], [i64::MIN; 2]);
        for (c, _) in &cells {
            for a in 0..2 {
                lo[a] = lo[a].min(c[a]);
                hi[a] = hi[a].max(c[a]);
            }
        }
        if cells.is_empty() {
            return None;
        }
        map.lo = lo;
        map.size = [(hi[0] - lo[0] + 1) as usize, (hi[1] - lo[1] + 1) as usize];
        map.range = vec![f64::INFINITY; map.size[0] * map.size[1]];
        for (c, r) in cells {
            let k = map.index(c).unwrap_or(0);
            map.range[k] = map.range[k].min(r);
        }
        Some(map)
    }

    /// The bin of `p` and its range from the sensor; `None` at the sensor.
    fn cell(&self, p: &Point3<f64>) -> Option<([i64; 2], f64)> {
        let d = DVec3::new(p.x, p.y, p.z) - self.sensor;
        let r = d.length();
        if !(r > 0.0) {
            return None;
        }
        let [f, rt, up] = self.axes;
        let (x, y, z) = (d.dot(rt), d.dot(up), d.dot(f));
        let azimuth = x.atan2(z);
        let elevation = y.atan2(x.hypot(z));
        Some((
            [
                (azimuth / self.bin).floor() as i64,
                (elevation / self.bin).floor() as i64,
            ],
            r,
        ))
    }

    fn index(&self, c: [i64; 2]) -> Option<usize> {
        let (u, v) = (c[0] - self.lo[0], c[1] - self.lo[1]);
        if u < 0 || v < 0 || u as usize >= self.size[0] || v as usize >= self.size[1] {
            return None;
        }
        Some(u as usize * self.size[1] + v as usize)
    }

    /// The share of the seen points of `source` (world points, moved by `pose`) that lie in
    /// free space by more than `margin`; 0 when none is seen.
    pub fn violation(&self, source: &[Point3<f64>], pose: &Isometry3<f64>, margin: f64) -> f64 {
        let (mut seen, mut free) = (0usize, 0usize);
        for p in source {
            let Some((c, r)) = self.cell(&(pose * p)) else {
                continue;
            };
            let Some(depth) = self.index(c).map(|k| self.range[k]) else {
                continue;
            };
            if depth.is_finite() {
                seen += 1;
                free += usize::from(r < depth - margin);
            }
        }
        if seen == 0 {
            0.0
        } else {
            free as f64 / seen as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wall 3 m in front of the sensor. A copy of it at the wall's place is not in free
    /// space, the same copy 1 m nearer the sensor is (every point), one behind the wall is
    /// not (occluded), one beside the view is not seen at all.
    #[test]
    fn points_in_front_of_the_seen_surface_are_in_free_space() {
        let wall: Vec<Point3<f64>> = (0..40)
            .flat_map(|i| {
                (0..40).map(move |j| Point3::new(i as f64 * 0.05 - 1.0, j as f64 * 0.05 - 1.0, 3.0))
            })
            .collect();
        let map = FreeSpace::new(&wall, DVec3::ZERO, 0.01).unwrap();
        let at = |dz: f64, dx: f64| map.violation(&wall, &Isometry3::translation(dx, 0.0, dz), 0.1);
        assert_eq!(at(0.0, 0.0), 0.0);
        assert!(at(-1.0, 0.0) > 0.95, "{}", at(-1.0, 0.0));
        assert_eq!(at(0.5, 0.0), 0.0);
        assert_eq!(at(0.0, 10.0), 0.0);
        // Half the copy slid sideways over the wall's edge: only the part still in view counts,
        // and it is in front of nothing but the wall it stands on.
        assert_eq!(at(0.0, 1.0), 0.0);
    }

    /// No depth map without points, from a sensor at the target's centroid, or with a bin
    /// that is not positive.
    #[test]
    fn a_depth_map_needs_points_away_from_the_sensor_and_a_positive_bin() {
        let p = vec![Point3::new(0.0, 0.0, 2.0)];
        assert!(FreeSpace::new(&[], DVec3::ZERO, 0.01).is_none());
        assert!(FreeSpace::new(&p, DVec3::new(0.0, 0.0, 2.0), 0.01).is_none());
        assert!(FreeSpace::new(&p, DVec3::ZERO, 0.0).is_none());
        assert!(FreeSpace::new(&p, DVec3::ZERO, f64::NAN).is_none());
        assert!(FreeSpace::new(&p, DVec3::ZERO, 0.01).is_some());
    }

    /// The sensor of a camera frame (the origin, outside the data's box) is taken; the origin
    /// inside an object scan, or a centroid convention, is not.
    #[test]
    fn the_sensor_is_taken_only_outside_the_target() {
        // 2 m across, 1.5 m in front of the origin (within the box's diagonal: the sensor rule
        // of `FeatureNormals::toward`).
        let patch: Vec<glam::Vec3> = (0..100)
            .map(|k| {
                glam::Vec3::new(
                    (k % 10) as f32 * 0.2 - 1.0,
                    (k / 10) as f32 * 0.2 - 1.0,
                    1.5,
                )
            })
            .collect();
        let frame = PointCloud::new(DVec3::ZERO, patch.clone()).unwrap();
        assert_eq!(sensor_of(&frame, FeatureNormals::Sensor), Some(DVec3::ZERO));
        assert_eq!(sensor_of(&frame, FeatureNormals::Centroid), None);
        let around: Vec<glam::Vec3> = patch
            .iter()
            .map(|p| glam::Vec3::new(p.x, p.y, -0.25))
            .chain(patch.iter().map(|p| glam::Vec3::new(p.x, p.y, 0.25)))
            .collect();
        let object = PointCloud::new(DVec3::ZERO, around).unwrap();
        assert_eq!(sensor_of(&object, FeatureNormals::Sensor), None);
    }
}
