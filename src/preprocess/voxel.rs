//! Voxel-grid downsampling: one point per occupied voxel, at the centroid of its members.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::cloud::{Attribute, PointCloud};
use crate::error::Error;

/// Largest voxel index magnitude accepted along an axis. Far below `i64::MAX` so that index
/// differences and the linear key cannot overflow, far above any grid that fits in memory.
const MAX_INDEX: f64 = (1u64 << 62) as f64;

/// Downsamples `cloud` to the centroids of the occupied cubic voxels of side `voxel` (working
/// units, i.e. metres for metric data).
///
/// The grid is aligned to world coordinates (voxel `i` along x covers
/// `[i * voxel, (i + 1) * voxel)` in the world frame), so two clouds in the same frame share a
/// grid whatever their origins. Every output point is the mean of its voxel's members:
/// positions and every named attribute are averaged (in f64). Normals are summed and
/// renormalised; in a voxel where they cancel (a thin wall seen from both sides: the sum is
/// shorter than 1e-3 per member), the normal of the member closest to the centroid is kept,
/// because a cloud's normals are all present or all absent. Curvature frames are dropped:
/// averaging frames is meaningless, re-estimate them on the downsampled cloud. The viewpoint
/// and origin are kept.
///
/// Output order is by voxel key (z, then y, then x index), so it is deterministic and
/// independent of the number of threads. An empty cloud gives an empty cloud.
///
/// # Errors
/// [`Error::InvalidInput`], naming the value, if `voxel` is not finite and positive, or is so
/// small that a voxel index or the number of cells in the bounding grid would overflow 64 bits.
pub fn voxel_downsample(cloud: &PointCloud, voxel: f64) -> Result<PointCloud, Error> {
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(Error::InvalidInput(format!(
            "voxel size must be finite and positive, got {voxel:?}"
        )));
    }
    if cloud.is_empty() {
        let mut out = cloud.clone();
        out.set_curvatures(None)?;
        return Ok(out);
    }
    let grid = VoxelGrid::of(cloud, voxel)?;
    // A stable sort by key: members of a voxel stay in original order, which fixes the
    // summation order. Keys of a grid of at most 2^32 voxels (a LiDAR sweep at 0.1 m has about
    // 2^24) are sorted as u32: half the radix passes and half the bytes moved.
    let (order, starts) = if grid.cells <= 1 << 32 {
        sorted_runs(&grid, cloud, |k| k as u32)
    } else {
        sorted_runs(&grid, cloud, |k| k)
    };
    // Voxel v's members are order[starts[v]..starts[v + 1]].
    let members = |w: &[u32]| {
        order[w[0] as usize..w[1] as usize]
            .iter()
            .map(|&i| i as usize)
    };
    let count = |w: &[u32]| (w[1] - w[0]) as f64;
    let pts = cloud.positions();
    let positions: Vec<Vec3> = starts
        .par_windows(2)
        .map(|r| {
            let s = members(r).fold(DVec3::ZERO, |s, i| s + pts[i].as_dvec3());
            (s / count(r)).as_vec3()
        })
        .collect();
    let normals = cloud.normals().map(|nrm| {
        starts
            .par_windows(2)
            .zip(&positions)
            .map(|(r, c)| {
                let s = members(r).fold(DVec3::ZERO, |s, i| s + nrm[i].as_dvec3());
                if s.length() > 1e-3 * count(r) {
                    s.normalize().as_vec3()
                } else {
                    // First member at the smallest distance: deterministic tie-break.
                    let best = members(r)
                        .min_by(|&a, &b| {
                            pts[a]
                                .distance_squared(*c)
                                .total_cmp(&pts[b].distance_squared(*c))
                        })
                        .unwrap_or(r[0] as usize);
                    nrm[best]
                }
            })
            .collect::<Vec<Vec3>>()
    });
    let attributes: Vec<Attribute> = cloud
        .attributes()
        .iter()
        .map(|a| Attribute {
            name: a.name.clone(),
            values: starts
                .par_windows(2)
                .map(|r| {
                    let s: f64 = members(r).map(|i| a.values[i] as f64).sum();
                    (s / count(r)) as f32
                })
                .collect(),
        })
        .collect();
    let mut out = PointCloud::new(cloud.origin(), positions)?;
    out.set_normals(normals)?;
    for a in attributes {
        out.set_attribute(&a.name, a.values)?;
    }
    out.set_viewpoint(cloud.viewpoint());
    log::debug!(
        "voxel downsample at {voxel}: {} -> {} points",
        cloud.len(),
        out.len()
    );
    Ok(out)
}

/// The point indices ordered by voxel key (stable), and where each run of equal keys starts
/// in that order (one entry per occupied voxel, then the number of points). `narrow` turns a
/// key into the sort's key type.
///
/// The keys are made with the indices they sort, straight from the positions: no array of
/// voxel coordinates or wide keys is kept (on a 65k-point scan those were 2 MB of fresh memory
/// per call, whose page faults cost more than recomputing a floor).
fn sorted_runs<K: radsort::Key + Copy + Eq + Send>(
    grid: &VoxelGrid,
    cloud: &PointCloud,
    narrow: impl Fn(u64) -> K + Sync,
) -> (Vec<u32>, Vec<u32>) {
    let mut order: Vec<(K, u32)> = cloud
        .positions()
        .par_iter()
        .enumerate()
        .map(|(i, p)| (narrow(grid.key(*p)), i as u32))
        .collect();
    radsort::sort_by_key(&mut order, |o| o.0);
    let mut starts: Vec<u32> = Vec::with_capacity(order.len() / 2 + 2);
    starts.push(0);
    for i in 1..order.len() {
        if order[i].0 != order[i - 1].0 {
            starts.push(i as u32);
        }
    }
    starts.push(order.len() as u32);
    (order.into_iter().map(|o| o.1).collect(), starts)
}

/// `x.floor()`, without a libm call on the x86-64 baseline (which has no rounding instruction):
/// below 2^52 in magnitude the truncating conversion is exact; beyond, and for NaN, `f64::floor`.
#[inline]
fn floor(x: f64) -> f64 {
    if x.abs() < 4.5e15 {
        let t = x as i64 as f64;
        if t > x {
            t - 1.0
        } else if t == x {
            x
        } else {
            t
        }
    } else {
        x.floor()
    }
}

/// The bounding grid of a cloud's occupied voxels: linear keys `ix + nx * (iy + ny * iz)`
/// relative to its lowest corner, and the number of voxels in it.
struct VoxelGrid {
    origin: DVec3,
    inv: f64,
    lo: glam::I64Vec3,
    nx: u64,
    ny: u64,
    cells: u64,
}

impl VoxelGrid {
    /// The grid of `cloud`'s voxels of side `voxel`; an error when its indices or its number
    /// of voxels would overflow 64 bits.
    fn of(cloud: &PointCloud, voxel: f64) -> Result<Self, Error> {
        let origin = cloud.origin();
        let inv = 1.0 / voxel;
        let index = |p: Vec3| DVec3::from(((origin + p.as_dvec3()) * inv).to_array().map(floor));
        // The index is non-decreasing in each coordinate (the f32 to f64 conversion is exact;
        // the sum, the product by a positive factor and the floor are monotonic), so the
        // lowest and highest indices are those of the bounding box's corners: one floor per
        // axis instead of one per point.
        let (lo, hi) = cloud.bounds().unwrap_or_default();
        let (lo, hi) = (index(lo), index(hi));
        if !(lo.is_finite() && hi.is_finite())
            || lo.min_element() < -MAX_INDEX
            || hi.max_element() > MAX_INDEX
        {
            let corner = |v: DVec3| format!("({}, {}, {})", v.x, v.y, v.z);
            return Err(Error::InvalidInput(format!(
                "voxel size {voxel:?} is too small: voxel indices of the cloud (world bounds {} to {}) overflow 64 bits",
                corner(origin + cloud.bounds().map_or(Vec3::ZERO, |b| b.0).as_dvec3()),
                corner(origin + cloud.bounds().map_or(Vec3::ZERO, |b| b.1).as_dvec3()),
            )));
        }
        let dims = (hi - lo) + DVec3::ONE;
        let (nx, ny, nz) = (dims.x as u64, dims.y as u64, dims.z as u64);
        let Some(cells) = nx.checked_mul(ny).and_then(|v| v.checked_mul(nz)) else {
            return Err(Error::InvalidInput(format!(
                "voxel size {voxel:?} is too small: the grid of {nx}x{ny}x{nz} voxels overflows a 64-bit key"
            )));
        };
        Ok(Self {
            origin,
            inv,
            lo: lo.as_i64vec3(),
            nx,
            ny,
            cells,
        })
    }

    /// The key of the voxel holding the working position `p`.
    #[inline]
    fn key(&self, p: Vec3) -> u64 {
        let c = (self.origin + p.as_dvec3()) * self.inv;
        let d = [c.x, c.y, c.z].map(floor_i64);
        let d = (d[0] - self.lo.x, d[1] - self.lo.y, d[2] - self.lo.z);
        d.0 as u64 + self.nx * (d.1 as u64 + self.ny * d.2 as u64)
    }
}

/// `x.floor() as i64` for a finite `x` below 2^63 in magnitude (what a key's coordinate is,
/// once [`VoxelGrid::of`] has checked the bounds), without a branch: the truncation is exact
/// for integral values (every `x` from 2^52 on) and one too high for negative fractions.
#[inline]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    t - ((t as f64) > x) as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_floor_equals_floor() {
        for &x in &[
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999_999,
            -2.000_001,
            1e15 + 0.5,
            -1e15 - 0.5,
            4.6e15,
            -9e18,
            1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ] {
            assert_eq!(floor(x).to_bits(), x.floor().to_bits(), "{x}");
        }
        assert!(floor(f64::NAN).is_nan());
        for &x in &[
            0.0,
            -0.0,
            0.5,
            -0.5,
            -1.0,
            2.999_999,
            -2.000_001,
            1e15 + 0.5,
            -4.6e18,
            9e18,
        ] {
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
        let mut v = 0.123_f64;
        for _ in 0..10_000 {
            v = (v * 7919.0 + 0.37) % 2e6 - 1e6;
            assert_eq!(floor(v).to_bits(), v.floor().to_bits(), "{v}");
            assert_eq!(floor_i64(v), v.floor() as i64, "{v}");
        }
    }
}
