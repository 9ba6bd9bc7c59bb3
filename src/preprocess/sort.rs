//! Spatial (Morton / Z-order) sorting, so that points that are close in space are close in
//! memory. The registration's per-point loop looks up a voxel grid for every point; visiting
//! points in Z-order keeps consecutive look-ups in the same cache lines (measured about 1.5-2x on
//! the CPU and GPU probe kernels, see the design guide).

use glam::Vec3;
use rayon::prelude::*;

use crate::cloud::PointCloud;
use crate::error::Error;

/// Bits per axis of a Morton code (3 x 21 = 63 bits fit in a `u64`).
const MORTON_BITS: u32 = 21;

/// Spreads the low 21 bits of `x` so that bit `i` moves to bit `3 i`.
fn spread_bits(x: u64) -> u64 {
    let mut x = x & 0x1f_ffff;
    x = (x | x << 32) & 0x001f_0000_0000_ffff;
    x = (x | x << 16) & 0x001f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

/// The Morton code of the integer cell `(ix, iy, iz)` (each below 2^21).
pub fn morton3(ix: u32, iy: u32, iz: u32) -> u64 {
    spread_bits(ix as u64) | spread_bits(iy as u64) << 1 | spread_bits(iz as u64) << 2
}

/// The order (a permutation of `0..points.len()`) that visits `points` along the Z-order curve
/// of cells of size `cell`. The cell is enlarged if the cloud's extent would need more than
/// 2^21 cells along an axis. Ties (points in the same cell) keep their original order, so the
/// result does not depend on the number of threads.
pub(crate) fn morton_order(points: &[Vec3], cell: f32) -> Vec<usize> {
    let Some(first) = points.first() else {
        return Vec::new();
    };
    let (lo, hi) = points
        .iter()
        .fold((*first, *first), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
    let extent = (hi - lo).max_element() as f64;
    let max_cells = ((1u64 << MORTON_BITS) - 1) as f64;
    let cell = (cell as f64).max(extent / max_cells).max(f64::MIN_POSITIVE);
    let inv = 1.0 / cell;
    let lo = lo.as_dvec3();
    let mut keyed: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let c = ((p.as_dvec3() - lo) * inv)
                .floor()
                .clamp(glam::DVec3::ZERO, glam::DVec3::splat(max_cells));
            (morton3(c.x as u32, c.y as u32, c.z as u32), i as u32)
        })
        .collect();
    // Stable by key: points of one cell keep their original order.
    radsort::sort_by_key(&mut keyed, |k| k.0);
    keyed.into_iter().map(|(_, i)| i as usize).collect()
}

/// Sorts a cloud along the Z-order curve, at the finest resolution a 63-bit code allows over
/// the cloud's extent (2^21 cells per axis).
///
/// Returns the sorted cloud (every attribute carried along) and the permutation `perm`, with
/// `sorted.positions()[i] == cloud.positions()[perm[i]]`. A cloud of fewer than two points is
/// returned unchanged.
///
/// (Cells of one point spacing gave the same locality, but estimating the spacing took a k-d
/// tree and a nearest-neighbour query per point: more than the sort itself.)
pub fn spatial_sort(cloud: &PointCloud) -> (PointCloud, Vec<usize>) {
    // A zero cell is replaced by the smallest cell that covers the extent.
    let perm = morton_order(cloud.positions(), 0.0);
    (cloud.gather(&perm), perm)
}

/// [`spatial_sort`] with an explicit cell size (working units).
///
/// Returns [`Error::InvalidInput`] if `cell` is not finite and positive.
pub fn spatial_sort_with_cell(
    cloud: &PointCloud,
    cell: f32,
) -> Result<(PointCloud, Vec<usize>), Error> {
    if !(cell.is_finite() && cell > 0.0) {
        return Err(Error::InvalidInput(format!(
            "spatial sort cell size must be finite and positive, got {cell}"
        )));
    }
    let perm = morton_order(cloud.positions(), cell);
    Ok((cloud.gather(&perm), perm))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_interleaves_bits() {
        assert_eq!(morton3(1, 0, 0), 0b001);
        assert_eq!(morton3(0, 1, 0), 0b010);
        assert_eq!(morton3(0, 0, 1), 0b100);
        assert_eq!(morton3(3, 0, 0), 0b001_001);
        let m = (1u32 << 21) - 1;
        assert_eq!(morton3(m, m, m), (1u64 << 63) - 1);
    }
}
