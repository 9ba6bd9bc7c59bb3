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
    let (keys, cells) = voxel_keys(cloud, voxel)?;
    // A stable sort by key: members of a voxel stay in original order, which fixes the
    // summation order. Keys of a grid of at most 2^32 voxels (a LiDAR sweep at 0.1 m has about
    // 2^24) are sorted as u32: half the radix passes and half the bytes moved.
    let (order, runs) = if cells <= 1 << 32 {
        sorted_runs(keys.into_iter().map(|k| k as u32).collect())
    } else {
        sorted_runs(keys)
    };
    let members = |r: &(usize, usize)| order[r.0..r.1].iter().map(|&i| i as usize);
    let pts = cloud.positions();
    let positions: Vec<Vec3> = runs
        .par_iter()
        .map(|r| {
            let s = members(r).fold(DVec3::ZERO, |s, i| s + pts[i].as_dvec3());
            (s / (r.1 - r.0) as f64).as_vec3()
        })
        .collect();
    let normals = cloud.normals().map(|nrm| {
        runs.par_iter()
            .zip(&positions)
            .map(|(r, c)| {
                let s = members(r).fold(DVec3::ZERO, |s, i| s + nrm[i].as_dvec3());
                if s.length() > 1e-3 * (r.1 - r.0) as f64 {
                    s.normalize().as_vec3()
                } else {
                    // First member at the smallest distance: deterministic tie-break.
                    let best = members(r)
                        .min_by(|&a, &b| {
                            pts[a]
                                .distance_squared(*c)
                                .total_cmp(&pts[b].distance_squared(*c))
                        })
                        .unwrap_or(r.0);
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
            values: runs
                .par_iter()
                .map(|r| {
                    let s: f64 = members(r).map(|i| a.values[i] as f64).sum();
                    (s / (r.1 - r.0) as f64) as f32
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

/// The point indices ordered by key (stable), and the runs of equal keys in that order.
fn sorted_runs<K: radsort::Key + Copy + Eq>(keys: Vec<K>) -> (Vec<u32>, Vec<(usize, usize)>) {
    let mut order: Vec<(K, u32)> = keys
        .into_iter()
        .enumerate()
        .map(|(i, k)| (k, i as u32))
        .collect();
    radsort::sort_by_key(&mut order, |o| o.0);
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut start = 0;
    for i in 1..=order.len() {
        if i == order.len() || order[i].0 != order[start].0 {
            runs.push((start, i));
            start = i;
        }
    }
    (order.into_iter().map(|o| o.1).collect(), runs)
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

/// Linear voxel keys `ix + nx * (iy + ny * iz)` over the bounding grid of occupied indices, and
/// the number of voxels in that grid.
fn voxel_keys(cloud: &PointCloud, voxel: f64) -> Result<(Vec<u64>, u64), Error> {
    let origin = cloud.origin();
    let inv = 1.0 / voxel;
    let idx: Vec<DVec3> = cloud
        .positions()
        .par_iter()
        .map(|p| ((origin + p.as_dvec3()) * inv).to_array().map(floor).into())
        .collect();
    let (lo, hi) = idx
        .iter()
        .fold((idx[0], idx[0]), |(lo, hi), c| (lo.min(*c), hi.max(*c)));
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
    let ilo = lo.as_i64vec3();
    let keys = idx
        .par_iter()
        .map(|c| {
            let d = c.as_i64vec3() - ilo;
            d.x as u64 + nx * (d.y as u64 + ny * d.z as u64)
        })
        .collect();
    Ok((keys, cells))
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
        let mut v = 0.123_f64;
        for _ in 0..10_000 {
            v = (v * 7919.0 + 0.37) % 2e6 - 1e6;
            assert_eq!(floor(v).to_bits(), v.floor().to_bits(), "{v}");
        }
    }
}
