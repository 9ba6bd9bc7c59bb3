//! The squared distance field of a model cloud: a sparse voxel grid whose cells hold the index
//! of their nearest model point, and the per-point quadratic forms that approximate the squared
//! distance `F` around each model point.
//!
//! **Layout (shared with `shaders/field_build.wgsl` and `shaders/linearize.wgsl`).** The grid is
//! two-level: a dense top grid of bricks of `8³` cells, each entry the slot of an allocated brick
//! or [`EMPTY`]; allocated bricks store one `u32` per cell, the nearest model point's index or
//! [`EMPTY`] ("far"). Only bricks within the band of the surface are allocated, so memory grows
//! with the surface area, not the volume (a LiDAR sweep of 42 m × 58 m × 12 m at 0.1 m needs
//! tens of MB, not 117 MB for a dense grid).
//!
//! **Exactness.** A cell holds the model point nearest to the cell centre among all model
//! points within the band radius `band_cells · cell` of the centre; cells with no model point
//! that near are far. Exact because every point within that radius lies in the
//! `(2·band_cells + 1)³` window of cells that the build searches.
//!
//! Coordinates: model points are stored in the *field frame*: the target's working coordinates
//! minus [`Model::center`] (its centroid), which keeps f32 values small and the rotation part of
//! the normal equations well conditioned.

use std::sync::Arc;

use bytemuck::{Pod, Zeroable};
use glam::{DVec3, Vec3};

use crate::cloud::PointCloud;
use crate::error::{f32_as_f64, Error};
use crate::lanes::{Lane, F8, LANES};
use crate::metric::{quadric_lambda, Metric};

/// Cells per brick side.
pub const BRICK: u32 = 8;
/// Cells per brick.
pub const BRICK_CELLS: u32 = BRICK * BRICK * BRICK;
/// Marker for an unallocated brick or a far cell.
pub const EMPTY: u32 = u32::MAX;
/// Largest band half-width in cells: the build searches `(2b+1)³` cells per band cell, so wide
/// bands use coarser cells instead (see [`FieldOptions`]).
pub const MAX_BAND_CELLS: u32 = 6;

/// One model point as the linearize stage reads it (48 bytes; WGSL `ModelPoint`).
///
/// `e2 = n × e1` is not stored. Without normals `n = 0`; without curvature `k1 = k2 = 0` and `e1`
/// is any unit vector orthogonal to `n`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct ModelPoint {
    /// Position in the field frame.
    pub p: [f32; 3],
    /// Principal curvature along `e1` (positive: bends toward `+n`).
    pub k1: f32,
    /// Unit normal.
    pub n: [f32; 3],
    /// Principal curvature along `e2 = n × e1`.
    pub k2: f32,
    /// First principal direction.
    pub e1: [f32; 3],
    /// Squared radius of the ball around `p` in which `p` is certainly the nearest sample:
    /// `(d_nn / 2)²` with `d_nn` the distance to its nearest other sample (by the triangle
    /// inequality). [`descend`] stops as soon as the query is inside it. (Also pads the struct
    /// to WGSL's 16-byte alignment.)
    pub r2: f32,
}

/// Neighbours per model point in [`Model::rows`].
pub const MODEL_NEIGHBORS: usize = 8;
/// Most descent steps a lookup takes on the neighbour graph.
pub const MAX_DESCENT: u32 = 8;

/// The model: its points packed for the linearize stage, and the frame they are in.
#[derive(Clone, Debug)]
pub struct Model {
    /// Points in the field frame.
    pub points: Vec<ModelPoint>,
    /// For point `i`, its [`MODEL_NEIGHBORS`] nearest other points (padded with `i` itself),
    /// with their positions inline for the CPU descent ([`NeighborRow`]). A cell stores the
    /// point nearest to its centre; a lookup then descends this graph to the sample nearest to
    /// the query itself, so that the foot point does not depend on where `x` lies in its cell.
    /// The GPU reads the indices alone, flattened by [`Model::neighbor_indices`].
    pub rows: Vec<NeighborRow>,
    /// Field frame origin in the target cloud's working coordinates.
    pub center: Vec3,
    /// The target cloud's f64 origin.
    pub origin: DVec3,
    /// True if the points carry normals (needed by the plane and quadric metrics).
    pub has_normals: bool,
    /// True if the points carry curvature frames (needed by the quadric metric).
    pub has_curvature: bool,
}

impl Model {
    /// Packs a target cloud. Normals and curvature frames are taken when present.
    ///
    /// The points are stored in Z-order (Morton order of voxels about one point spacing wide),
    /// not in the cloud's order: the cells of a brick and the neighbours a lookup descends to
    /// then lie in a few cache lines, which is most of the linearize stage's memory traffic.
    pub fn from_cloud(cloud: &PointCloud) -> Result<Self, Error> {
        if cloud.is_empty() {
            return Err(Error::InvalidInput(
                "the model (target) cloud is empty".into(),
            ));
        }
        let (sorted, perm) = crate::preprocess::spatial_sort(cloud);
        // The normal estimation's graph, renumbered into the sorted order, or a new search.
        let neighbors = match &cloud.neighbors.0 {
            Some(rows) if rows.len() == cloud.len() => {
                let mut rank = vec![0u32; perm.len()];
                for (s, &o) in perm.iter().enumerate() {
                    rank[o] = s as u32;
                }
                perm.iter()
                    .flat_map(|&o| rows[o].map(|j| rank[j as usize]))
                    .collect()
            }
            _ => neighbor_graph(sorted.positions()),
        };
        let cloud = &sorted;
        let center = cloud.centroid().unwrap_or(Vec3::ZERO);
        let normals = cloud.normals();
        let curv = cloud.curvatures();
        let points = (0..cloud.len())
            .map(|i| {
                let n = unit(normals.map(|n| n[i]).unwrap_or(Vec3::ZERO));
                let (k1, k2, e1) = match curv {
                    Some(c) => (c[i].k1, c[i].k2, unit(Vec3::from(c[i].e1))),
                    None => (0.0, 0.0, n.any_orthonormal_vector()),
                };
                ModelPoint {
                    p: (cloud.positions()[i] - center).to_array(),
                    k1,
                    n: n.to_array(),
                    k2,
                    e1: e1.to_array(),
                    r2: 0.0,
                }
            })
            .collect::<Vec<ModelPoint>>();
        let mut points = points;
        for (i, m) in points.iter_mut().enumerate() {
            let nn2 = neighbors[i * MODEL_NEIGHBORS..(i + 1) * MODEL_NEIGHBORS]
                .iter()
                .map(|&j| (cloud.positions()[j as usize] - cloud.positions()[i]).length_squared())
                .fold(f32::INFINITY, f32::min);
            // A duplicate sample (distance 0) gives radius 0: always descend from it.
            m.r2 = if nn2.is_finite() { nn2 / 4.0 } else { 0.0 };
        }
        let rows = neighbors
            .chunks_exact(MODEL_NEIGHBORS)
            .map(|nb| {
                let c = |k: usize| std::array::from_fn(|l| points[nb[l] as usize].p[k]);
                NeighborRow {
                    x: c(0),
                    y: c(1),
                    z: c(2),
                    idx: std::array::from_fn(|l| nb[l]),
                }
            })
            .collect();
        Ok(Self {
            points,
            rows,
            center,
            origin: cloud.origin(),
            has_normals: normals.is_some(),
            has_curvature: curv.is_some(),
        })
    }

    /// The median distance from a point to its nearest other point (the definition of
    /// [`crate::preprocess::point_spacing`], over every point), from the certain-nearest radii
    /// the packing already computed; `None` for fewer than two points.
    pub fn spacing(&self) -> Option<f32> {
        if self.points.len() < 2 {
            return None;
        }
        // r2 = (d_nn / 2)², so d_nn = 2 √r2 exactly.
        let mut d: Vec<f32> = self.points.iter().map(|m| 2.0 * m.r2.sqrt()).collect();
        let mid = d.len() / 2;
        Some(*d.select_nth_unstable_by(mid, f32::total_cmp).1)
    }

    /// Memory held by the points and the neighbour graph, in bytes.
    pub fn memory_bytes(&self) -> usize {
        self.points.len() * std::mem::size_of::<ModelPoint>()
            + self.rows.len() * std::mem::size_of::<NeighborRow>()
    }

    /// The neighbour graph's indices, row by row ([`MODEL_NEIGHBORS`] per point): the layout the
    /// GPU reads, built when a field is uploaded.
    pub fn neighbor_indices(&self) -> Vec<u32> {
        self.rows.iter().flat_map(|r| r.idx).collect()
    }

    /// Bounds of the model points in the field frame.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        self.points
            .iter()
            .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), m| {
                let p = Vec3::from(m.p);
                (lo.min(p), hi.max(p))
            })
    }
}

/// `v` scaled to unit length where it is a finite, non-zero vector of another length (a file's
/// normals written with two decimals, or quantised to bytes, are up to a few percent off), else
/// `v` itself: unit vectors keep their bits, and the registration refuses non-finite or zero
/// ones before packing ([`crate::registration`]).
fn unit(v: Vec3) -> Vec3 {
    let l2 = v.length_squared();
    if (l2 - 1.0).abs() > 1e-6 && l2 > 0.0 && l2.is_finite() {
        v / l2.sqrt()
    } else {
        v
    }
}

/// The [`MODEL_NEIGHBORS`]-nearest-neighbour graph of a point set (the k-d tree's batched
/// all-points search, parallel): row i lists point i's nearest others, nearest first.
fn neighbor_graph(points: &[Vec3]) -> Vec<u32> {
    let tree = crate::preprocess::KdTree::new(points);
    let rows = tree.self_knn_map(MODEL_NEIGHBORS + 1, |i, found| {
        // Rows of fewer points than MODEL_NEIGHBORS + 1 are padded with the point itself,
        // which the descent never prefers to its current sample.
        let mut row = [i as u32; MODEL_NEIGHBORS];
        for (slot, n) in row.iter_mut().zip(found.iter().filter(|n| n.index != i)) {
            *slot = n.index as u32;
        }
        (i, row)
    });
    let mut out = vec![0u32; points.len() * MODEL_NEIGHBORS];
    for (i, row) in rows {
        out[i * MODEL_NEIGHBORS..(i + 1) * MODEL_NEIGHBORS].copy_from_slice(&row);
    }
    out
}

/// One row of the neighbour graph for the CPU descent: point i's [`MODEL_NEIGHBORS`] nearest
/// others with their positions inline, coordinate by coordinate (128 bytes, two cache lines).
///
/// The GPU reads the indices and the points' positions; on the CPU one descent step then
/// costs eight dependent scattered loads, so the rows carry the positions and a step is three
/// contiguous eight-lane loads and one vector distance evaluation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(64))]
pub struct NeighborRow {
    /// x of each neighbour.
    pub x: [f32; MODEL_NEIGHBORS],
    /// y of each neighbour.
    pub y: [f32; MODEL_NEIGHBORS],
    /// z of each neighbour.
    pub z: [f32; MODEL_NEIGHBORS],
    /// Index of each neighbour.
    pub idx: [u32; MODEL_NEIGHBORS],
}

/// From model point `start`, walks the neighbour graph towards the sample nearest to `x`, and
/// stops at a local minimum of the distance over the graph: usually the nearest sample, not
/// always (at the LiDAR pair's reference pose 1.2% of the source points within the last
/// stage's distance stop on another sample, median 4 cm farther, where scan rings leave the
/// 8-nearest-neighbour graph few links across them; see ARCHITECTURE.md). Twin of `descend`
/// in `shaders/linearize.wgsl`. Returns the index and its squared distance.
///
/// Each step moves to the neighbour that is strictly closer, ties to the lower index (so both
/// backends choose the same sample), and the walk stops inside the current sample's
/// certain-nearest ball or after [`MAX_DESCENT`] steps. See [`descend_step`].
#[inline(always)]
pub fn descend(model: &Model, x: Vec3, start: u32) -> (u32, f32) {
    let mut best = start;
    let mut bd = Vec3::from(model.points[start as usize].p).distance_squared(x);
    for _ in 0..MAX_DESCENT {
        if !descend_step(model, x, &mut best, &mut bd) {
            break;
        }
    }
    (best, bd)
}

/// One step of the walk to the sample nearest to `x`: from `best` at squared distance `bd`, to
/// the lexicographic minimum of (distance, index) over `best` and its neighbours, unless `x` is
/// inside `best`'s certain-nearest ball (no neighbour can be closer). Returns whether it moved.
/// The neighbours' distances are evaluated eight lanes at a time from [`Model::rows`].
///
/// (A branch-free step, run in lockstep over eight queries, measured slower: on the bunny
/// benchmark a third of the walks stop at the first ball test and two thirds at some ball test,
/// after 0.9 rows per query, and the branch predictor learns that well enough. Reading the
/// current sample's position and radius from a dense 16-byte copy instead of its 48-byte model
/// point was no faster; nor was ending the walk after a move from a sample whose row provably
/// held the nearest sample (query within half the distance to its 8th neighbour: the same
/// results, 7% slower on the bunny benchmark for the extra load and branch per row).)
#[inline(always)]
pub fn descend_step(model: &Model, x: Vec3, best: &mut u32, bd: &mut f32) -> bool {
    let b = *best as usize;
    if *bd < model.points[b].r2 {
        return false;
    }
    let r = &model.rows[b];
    let (dx, dy, dz) = (
        F8(r.x) - F8::splat(x.x),
        F8(r.y) - F8::splat(x.y),
        F8(r.z) - F8::splat(x.z),
    );
    let d = dx * dx + dy * dy + dz * dz;
    let m = d.min_lane();
    if !(m <= *bd) {
        return false;
    }
    let next = d.min_where_eq(m, r.idx);
    if !(m < *bd || next < *best) {
        return false;
    }
    *best = next;
    *bd = m;
    true
}

/// The grid's geometry (48 bytes; WGSL `GridParams`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GridParams {
    /// Corner of cell (0, 0, 0) in the field frame.
    pub lo: [f32; 3],
    /// 1 / cell size.
    pub inv_cell: f32,
    /// Cells along x, y, z (multiples of [`BRICK`]).
    pub dims: [u32; 3],
    /// Cell size.
    pub cell: f32,
    /// Bricks along x, y, z.
    pub bricks: [u32; 3],
    /// Band half-width in cells.
    pub band_cells: u32,
}

/// How to build a field.
///
/// Left exhaustive (a struct literal, no setters), unlike the registration's options: it has
/// no `Default`, since the cell and the band depend on the data and must be given, and the
/// stage API's callers (tests, examples, `Backend::build_field`) always name all three fields.
#[derive(Clone, Copy, Debug)]
pub struct FieldOptions {
    /// Cell size (model units).
    pub cell: f32,
    /// Distance from the surface within which cells are exact (clamped to
    /// [`MAX_BAND_CELLS`] cells).
    pub band: f32,
    /// Refuse grids that would need more than this many bytes.
    pub max_bytes: u64,
}

impl GridParams {
    /// Plans a grid over `bounds` plus a margin of one band, or explains why it cannot exist.
    pub fn plan(bounds: (Vec3, Vec3), opts: &FieldOptions) -> Result<Self, Error> {
        if !(opts.cell > 0.0 && opts.cell.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "voxel (cell) size must be positive and finite, got {}",
                opts.cell
            )));
        }
        if !(opts.band > 0.0 && opts.band.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "field band must be positive and finite, got {}",
                opts.band
            )));
        }
        let band_cells = ((opts.band / opts.cell).ceil() as u32).clamp(1, MAX_BAND_CELLS);
        let margin = (band_cells + 1) as f32 * opts.cell;
        let lo = bounds.0 - Vec3::splat(margin);
        let extent = (bounds.1 + Vec3::splat(margin)) - lo;
        let cells_f = (extent.as_dvec3() / opts.cell as f64).ceil();
        let bricks_f = (cells_f / BRICK as f64).ceil().max(DVec3::ONE);
        let dims_u64 = [bricks_f.x, bricks_f.y, bricks_f.z].map(|b| b as u64 * BRICK as u64);
        let top_entries = bricks_f.x * bricks_f.y * bricks_f.z;
        // The top grid is dense; each occupied brick adds 2 KiB. The brick count is bounded below
        // by the surface, so refusing on the top grid alone catches absurd cell sizes early.
        let top_bytes = top_entries * 4.0;
        // Brick indices are u32 (as in WGSL), so the top grid has fewer than 2³² entries.
        if top_bytes > opts.max_bytes as f64
            || top_entries >= u32::MAX as f64
            || dims_u64.iter().any(|&d| d > u32::MAX as u64 / 2)
        {
            return Err(Error::GridTooLarge {
                dims: dims_u64,
                voxel: f32_as_f64(opts.cell),
                bytes: top_bytes.min(u64::MAX as f64) as u64,
                limit: opts.max_bytes,
            });
        }
        let bricks = [bricks_f.x as u32, bricks_f.y as u32, bricks_f.z as u32];
        Ok(Self {
            lo: lo.to_array(),
            inv_cell: 1.0 / opts.cell,
            dims: bricks.map(|b| b * BRICK),
            cell: opts.cell,
            bricks,
            band_cells,
        })
    }

    /// Integer cell of `x`, or `None` outside the grid.
    #[inline]
    pub fn cell_of(&self, x: Vec3) -> Option<[u32; 3]> {
        let c = (x - Vec3::from(self.lo)) * self.inv_cell;
        if !(c.x >= 0.0 && c.y >= 0.0 && c.z >= 0.0) {
            return None;
        }
        let c = [c.x as u32, c.y as u32, c.z as u32];
        if c[0] >= self.dims[0] || c[1] >= self.dims[1] || c[2] >= self.dims[2] {
            return None;
        }
        Some(c)
    }

    /// Linear index of a brick.
    #[inline]
    pub fn brick_index(&self, b: [u32; 3]) -> usize {
        ((b[2] as usize * self.bricks[1] as usize) + b[1] as usize) * self.bricks[0] as usize
            + b[0] as usize
    }

    /// Number of bricks in the grid (the top grid's length).
    #[inline]
    pub fn brick_count(&self) -> usize {
        self.bricks.iter().map(|&b| b as usize).product()
    }

    /// Brick coordinates of a linear brick index (the inverse of [`Self::brick_index`]).
    #[inline]
    pub fn brick_coords(&self, brick: u32) -> [u32; 3] {
        [
            brick % self.bricks[0],
            (brick / self.bricks[0]) % self.bricks[1],
            brick / (self.bricks[0] * self.bricks[1]),
        ]
    }

    /// Index of a cell within its brick.
    #[inline]
    pub fn local_index(c: [u32; 3]) -> usize {
        let m = BRICK - 1;
        (((c[2] & m) * BRICK + (c[1] & m)) * BRICK + (c[0] & m)) as usize
    }

    /// Centre of a cell in the field frame.
    #[inline]
    pub fn cell_center(&self, c: [u32; 3]) -> Vec3 {
        Vec3::from(self.lo) + (Vec3::new(c[0] as f32, c[1] as f32, c[2] as f32) + 0.5) * self.cell
    }

    /// Band radius in model units.
    pub fn band(&self) -> f32 {
        self.band_cells as f32 * self.cell
    }
}

/// A sparse two-level grid of nearest-model-point indices (see the module docs).
#[derive(Clone, Debug)]
pub struct SquaredDistanceField {
    /// Unique id of this build, so that a backend can cache its device copy.
    pub id: u64,
    /// Grid geometry.
    pub grid: GridParams,
    /// Per brick: slot in `cells` / [`BRICK_CELLS`], or [`EMPTY`].
    pub top: Vec<u32>,
    /// Per allocated brick, [`BRICK_CELLS`] nearest-point indices or [`EMPTY`].
    pub cells: Vec<u32>,
    /// The model the indices refer to.
    pub model: Arc<Model>,
}

/// A fresh field id.
pub fn next_field_id() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(1);
    NEXT.fetch_add(1, Ordering::Relaxed)
}

/// Looks up the nearest model point index stored for the cell containing `x` (the twin of
/// `lookup` in `shaders/linearize.wgsl`).
#[inline]
pub fn lookup(grid: &GridParams, top: &[u32], cells: &[u32], x: Vec3) -> Option<u32> {
    let c = grid.cell_of(x)?;
    let slot = top[grid.brick_index([c[0] / BRICK, c[1] / BRICK, c[2] / BRICK])];
    if slot == EMPTY {
        return None;
    }
    let idx = cells[slot as usize * BRICK_CELLS as usize + GridParams::local_index(c)];
    (idx != EMPTY).then_some(idx)
}

/// [`lookup`] for up to [`LANES`] points at once (`x`, lane by lane; lanes at or beyond `n` are
/// ignored): writes each found cell's point index to `start` and returns the mask of lanes that
/// found one. The cell coordinates and the bounds test are computed eight lanes at a time, the
/// two loads per lane one by one; the result is [`lookup`]'s for every lane.
#[inline(always)]
pub fn lookup_lanes(
    grid: &GridParams,
    top: &[u32],
    cells: &[u32],
    x: [F8; 3],
    n: usize,
    start: &mut [u32; LANES],
) -> u32 {
    // Truncation of the scaled offset, as in `cell_of`. Lanes below 0 or NaN fail the sign
    // test; the clamp to [0, 2³⁰] only keeps the conversion in range (a clamped lane above
    // the grid still fails the bounds test, since dims < 2³⁰ ≤ the clamp).
    let c: [F8; 3] =
        std::array::from_fn(|k| (x[k] - F8::splat(grid.lo[k])) * F8::splat(grid.inv_cell));
    let ci: [[i32; LANES]; 3] = c.map(|v| {
        let v = v.max(F8::splat(0.0)).min(F8::splat(1073741824.0));
        // SAFETY: every lane is finite and in [0, 2³⁰] after the clamp (`max` maps NaN to
        // 0), so the truncation fits an i32.
        std::array::from_fn(|l| unsafe { v.0[l].to_int_unchecked::<i32>() })
    });
    // The bounds test, the brick's index and the cell's index within it, lane-wise (in u32:
    // `GridParams::plan` keeps the brick count below 2³², and the wrapping operations only
    // matter in lanes the test rejects); then the two dependent loads, lane by lane. Testing
    // and indexing one lane at a time took about a tenth of the stage's instructions.
    let (mut inside, mut brick, mut local) = ([0u32; LANES], [0u32; LANES], [0u32; LANES]);
    let [d0, d1, d2] = grid.dims;
    let [b0, b1, _] = grid.bricks;
    let m = BRICK - 1;
    for l in 0..LANES {
        let (x, y, z) = (ci[0][l] as u32, ci[1][l] as u32, ci[2][l] as u32);
        let pos = (c[0].0[l] >= 0.0) & (c[1].0[l] >= 0.0) & (c[2].0[l] >= 0.0);
        inside[l] = (pos & (x < d0) & (y < d1) & (z < d2)) as u32;
        brick[l] = ((z / BRICK).wrapping_mul(b1).wrapping_add(y / BRICK))
            .wrapping_mul(b0)
            .wrapping_add(x / BRICK);
        local[l] = ((z & m) * BRICK + (y & m)) * BRICK + (x & m);
    }
    let mut found = 0u32;
    for l in 0..n.min(LANES) {
        if inside[l] == 0 {
            continue;
        }
        let slot = top[brick[l] as usize];
        if slot == EMPTY {
            continue;
        }
        let idx = cells[slot as usize * BRICK_CELLS as usize + local[l] as usize];
        if idx != EMPTY {
            start[l] = idx;
            found |= 1 << l;
        }
    }
    found
}

impl SquaredDistanceField {
    /// Builds the field of `model` on the CPU (see [`crate::cpu::field_build`]).
    ///
    /// Left here although it makes `field` call into `cpu` (which depends on `field` for the
    /// grid and the lookup): it is the one-line way to get a field without a backend, which
    /// tests, examples and users rely on, and the call is the only arrow from `field` to `cpu`.
    pub fn build(model: Arc<Model>, opts: &FieldOptions) -> Result<Self, Error> {
        crate::cpu::field_build::build(model, opts)
    }

    /// The model sample the registration takes as nearest to `x` (field frame): the cell's
    /// point refined by [`descend`], which is the nearest sample except where the walk stops at
    /// a local minimum of the neighbour graph (see there); `None` if `x` is outside the band.
    /// For an exact nearest-neighbour query use [`crate::preprocess::KdTree`].
    pub fn nearest(&self, x: Vec3) -> Option<u32> {
        let start = lookup(&self.grid, &self.top, &self.cells, x)?;
        Some(descend(&self.model, x, start).0)
    }

    /// The approximation of the squared distance `F` at `x` (field frame) under `metric`, or
    /// `None` if `x` is outside the band.
    pub fn value(&self, x: Vec3, metric: Metric) -> Option<f32> {
        let m = self.model.points[self.nearest(x)? as usize];
        let d = x - Vec3::from(m.p);
        let n = Vec3::from(m.n);
        Some(match metric {
            Metric::Point => d.length_squared(),
            Metric::Plane => d.dot(n).powi(2),
            Metric::Quadric => {
                let e1 = Vec3::from(m.e1);
                let e2 = n.cross(e1);
                let dn = d.dot(n);
                quadric_lambda(dn, m.k1) * d.dot(e1).powi(2)
                    + quadric_lambda(dn, m.k2) * d.dot(e2).powi(2)
                    + dn * dn
            }
        })
    }

    /// Memory held by the grid (not the model), in bytes.
    pub fn grid_bytes(&self) -> usize {
        (self.top.len() + self.cells.len()) * 4
    }

    /// Memory held by the grid and the model (points and neighbour graph), in bytes.
    pub fn memory_bytes(&self) -> usize {
        self.grid_bytes() + self.model.memory_bytes()
    }

    /// Number of allocated bricks.
    pub fn allocated_bricks(&self) -> usize {
        self.cells.len() / BRICK_CELLS as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The descent as the WGSL shader writes it: neighbours scanned in order from the rows'
    /// indices, strictly closer or equally close with a lower index.
    fn sequential_descend(model: &Model, x: Vec3, start: u32) -> (u32, f32) {
        let points = &model.points;
        let mut best = start;
        let mut bd = Vec3::from(points[start as usize].p).distance_squared(x);
        for _ in 0..MAX_DESCENT {
            if bd < points[best as usize].r2 {
                break;
            }
            let mut next = best;
            for &j in &model.rows[best as usize].idx {
                let d = Vec3::from(points[j as usize].p).distance_squared(x);
                if d < bd || (d == bd && j < next) {
                    bd = d;
                    next = j;
                }
            }
            if next == best {
                break;
            }
            best = next;
        }
        (best, bd)
    }

    #[test]
    fn lane_descent_equals_the_sequential_walk() {
        // An integer lattice (every query on a half-integer point is equidistant from several
        // samples, so the tie rule decides) and a random cloud; queries on and off the ties.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let lattice: Vec<Vec3> = (0..12 * 12 * 3)
            .map(|i| Vec3::new((i % 12) as f32, ((i / 12) % 12) as f32, (i / 144) as f32))
            .collect();
        let random: Vec<Vec3> = (0..3000)
            .map(|_| Vec3::new(rng.random(), rng.random(), rng.random::<f32>() * 0.2) * 10.0)
            .collect();
        for pts in [lattice, random] {
            let model = Model::from_cloud(&PointCloud::new(DVec3::ZERO, pts).unwrap()).unwrap();
            let n = model.points.len() as u32;
            let mut moved = 0;
            for k in 0..4000 {
                let start = rng.random_range(0..n);
                let p = Vec3::from(model.points[rng.random_range(0..n) as usize].p);
                let off = if k % 2 == 0 {
                    // Half-integer offsets: ties on the lattice.
                    Vec3::new(
                        rng.random_range(-2..=2) as f32,
                        rng.random_range(-2..=2) as f32,
                        rng.random_range(-1..=1) as f32,
                    ) * 0.5
                } else {
                    Vec3::new(rng.random(), rng.random(), rng.random()) - 0.5
                };
                let x = p + off;
                let got = descend(&model, x, start);
                let want = sequential_descend(&model, x, start);
                assert_eq!(got.0, want.0, "query {x} from {start}");
                assert_eq!(got.1.to_bits(), want.1.to_bits());
                moved += (got.0 != start) as u32;
            }
            assert!(moved > 1000, "the walks should move: {moved}");
        }
    }

    #[test]
    fn lane_lookup_equals_lookup() {
        // Points inside the band, in far cells, outside the grid on every side, NaN and huge
        // coordinates; groups of every length up to eight.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<Vec3> = (0..2000)
            .map(|_| Vec3::new(rng.random(), rng.random(), rng.random::<f32>() * 0.1))
            .collect();
        let model =
            Arc::new(Model::from_cloud(&PointCloud::new(DVec3::ZERO, pts).unwrap()).unwrap());
        let f = SquaredDistanceField::build(
            model,
            &FieldOptions {
                cell: 0.02,
                band: 0.05,
                max_bytes: 1 << 30,
            },
        )
        .unwrap();
        let special = [f32::NAN, f32::INFINITY, -f32::INFINITY, 3e9, -3e9, 1e20];
        let (mut hits, mut misses) = (0, 0);
        for k in 0..3000 {
            let n = 1 + k % LANES;
            let q: Vec<Vec3> = (0..n)
                .map(|_| {
                    let mut v = Vec3::new(rng.random(), rng.random(), rng.random::<f32>() * 0.2)
                        * 1.4
                        - Vec3::new(0.2, 0.2, 0.07);
                    if rng.random::<f32>() < 0.05 {
                        v[rng.random_range(0..3)] = special[rng.random_range(0..special.len())];
                    }
                    v
                })
                .collect();
            let x: [F8; 3] = std::array::from_fn(|c| {
                F8(std::array::from_fn(
                    |l| if l < n { q[l][c] } else { f32::NAN },
                ))
            });
            let mut start = [u32::MAX; LANES];
            let found = lookup_lanes(&f.grid, &f.top, &f.cells, x, n, &mut start);
            for l in 0..LANES {
                let want = (l < n)
                    .then(|| lookup(&f.grid, &f.top, &f.cells, q[l]))
                    .flatten();
                let got = (found >> l & 1 == 1).then_some(start[l]);
                assert_eq!(got, want, "lane {l} of {n}: {:?}", q.get(l));
                if want.is_some() {
                    hits += 1;
                } else {
                    misses += 1;
                }
            }
        }
        assert!(hits > 1000 && misses > 1000, "{hits} hits, {misses} misses");
    }

    #[test]
    fn normal_estimation_graph_equals_a_new_search() {
        // The graph the normal estimation hands over, renumbered into the model's order, against
        // the model's own search on the same cloud without it: the same neighbour distances row
        // by row (the same sets but for equidistant points).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let pts: Vec<Vec3> = (0..5000)
            .map(|_| {
                let (u, v): (f32, f32) = (rng.random(), rng.random());
                Vec3::new(u, v, 0.2 * (6.0 * u).sin() * v)
            })
            .collect();
        let mut cloud = PointCloud::new(DVec3::ZERO, pts).unwrap();
        let opts = crate::preprocess::NormalOptions {
            orientation: crate::preprocess::Orientation::None,
            ..Default::default()
        };
        let mut plain = cloud.clone();
        crate::preprocess::estimate_normals(&mut plain, &opts).unwrap();
        assert!(
            plain.neighbors.0.is_none(),
            "only the registration's preparation keeps it"
        );
        crate::preprocess::normals::estimate_normals_for_model(&mut cloud, &opts).unwrap();
        assert!(
            cloud.neighbors.0.is_some(),
            "the normal pass keeps its graph"
        );
        let handed = Model::from_cloud(&cloud).unwrap();
        let mut fresh_cloud = cloud.clone();
        fresh_cloud.positions_mut();
        assert!(
            fresh_cloud.neighbors.0.is_none(),
            "moving positions drops the graph"
        );
        let fresh = Model::from_cloud(&fresh_cloud).unwrap();
        assert_eq!(handed.points, fresh.points);
        let dists = |m: &Model, i: usize| {
            let p = Vec3::from(m.points[i].p);
            let mut d: Vec<f32> = m.rows[i]
                .idx
                .iter()
                .map(|&j| Vec3::from(m.points[j as usize].p).distance_squared(p))
                .collect();
            d.sort_by(f32::total_cmp);
            d
        };
        for i in 0..handed.points.len() {
            assert_eq!(dists(&handed, i), dists(&fresh, i), "row {i}");
        }
        assert_eq!(handed.rows.len(), fresh.rows.len());
    }
}
