//! Field build, CPU twin of `shaders/field_build.wgsl`.
//!
//! Two steps. [`bin_points`] (host-side for both backends) sorts the model points by cell and
//! records, in a brick grid of the same layout as the field, where each occupied cell's run of
//! points starts; it also lists the bricks within the band of any occupied cell. That is linear
//! in the number of model points (plus a sort). [`field_build_brick`] then fills one band brick:
//! for every cell, the nearest model point to its centre among the `(2b+1)³` window of cells.
//! The GPU runs the same per-brick function, one workgroup per brick.

use std::sync::Arc;

use glam::Vec3;
use rayon::prelude::*;

use crate::error::{f32_as_f64, Error};
use crate::field::{
    FieldOptions, GridParams, Model, ModelPoint, SquaredDistanceField, BRICK, BRICK_CELLS, EMPTY,
};
use crate::lanes::{Lane, F8, LANES};

/// Model points binned into cells (see the module docs).
#[derive(Clone, Debug)]
pub struct Binning {
    /// Per brick: slot into `occ_cells` / [`BRICK_CELLS`] for bricks holding points, else EMPTY.
    pub occ_top: Vec<u32>,
    /// Per occupied brick, per cell: index into `run_start` of the cell's run, or EMPTY.
    pub occ_cells: Vec<u32>,
    /// Start of each run in `sorted` (one extra entry at the end).
    pub run_start: Vec<u32>,
    /// Linear cell index of each run.
    pub run_keys: Vec<u64>,
    /// Model point indices sorted by cell.
    pub sorted: Vec<u32>,
    /// Linear indices of the bricks to allocate in the field (sorted), slot = position.
    pub band_bricks: Vec<u32>,
}

fn cell_key(grid: &GridParams, c: [u32; 3]) -> u64 {
    (c[2] as u64 * grid.dims[1] as u64 + c[1] as u64) * grid.dims[0] as u64 + c[0] as u64
}

fn key_cell(grid: &GridParams, k: u64) -> [u32; 3] {
    let x = k % grid.dims[0] as u64;
    let yz = k / grid.dims[0] as u64;
    [
        x as u32,
        (yz % grid.dims[1] as u64) as u32,
        (yz / grid.dims[1] as u64) as u32,
    ]
}

/// Bins the model points (host-side step shared by both backends).
pub fn bin_points(grid: &GridParams, points: &[ModelPoint]) -> Binning {
    let mut keyed: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, m)| {
            // Every model point lies inside the grid by construction (bounds plus margin).
            let c = grid.cell_of(Vec3::from(m.p)).unwrap_or([0, 0, 0]);
            (cell_key(grid, c), i as u32)
        })
        .collect();
    // Stable by key: the points of a cell stay in index order.
    radsort::sort_by_key(&mut keyed, |k| k.0);
    let sorted: Vec<u32> = keyed.iter().map(|k| k.1).collect();
    let mut run_keys = Vec::new();
    let mut run_start = Vec::new();
    for (i, k) in keyed.iter().enumerate() {
        if run_keys.last() != Some(&k.0) {
            run_keys.push(k.0);
            run_start.push(i as u32);
        }
    }
    run_start.push(keyed.len() as u32);

    let nb = grid.brick_count();
    let mut occ_top = vec![EMPTY; nb];
    let mut occ_cells: Vec<u32> = Vec::new();
    let mut run_cells = Vec::with_capacity(run_keys.len());
    for (run, &k) in run_keys.iter().enumerate() {
        let c = key_cell(grid, k);
        let bi = grid.brick_index([c[0] / BRICK, c[1] / BRICK, c[2] / BRICK]);
        if occ_top[bi] == EMPTY {
            occ_top[bi] = (occ_cells.len() / BRICK_CELLS as usize) as u32;
            occ_cells.resize(occ_cells.len() + BRICK_CELLS as usize, EMPTY);
        }
        occ_cells[occ_top[bi] as usize * BRICK_CELLS as usize + GridParams::local_index(c)] =
            run as u32;
        run_cells.push(c);
    }
    let band = band_bricks(grid, &run_cells);
    Binning {
        occ_top,
        occ_cells,
        run_start,
        run_keys,
        sorted,
        band_bricks: band,
    }
}

/// Fills one band brick (`brick` is its linear index): for every cell, the index of the model
/// point nearest to the cell centre within the band radius, or EMPTY. Twin of the
/// `field_build` entry point in `shaders/field_build.wgsl`.
///
/// Gathers the candidate points once per brick, from the brick's cells widened by the band on
/// every side (`(8 + 2b)³` cell lookups per brick instead of `(2b + 1)³` per cell, 64x fewer for
/// b = 3), then scans them for each cell. Candidates are visited in sorted order and ties go to
/// the lower index, so the result does not depend on the visiting order.
pub fn field_build_brick(
    grid: &GridParams,
    points: &[ModelPoint],
    bins: &Binning,
    brick: u32,
    out: &mut [u32],
) {
    let bc = grid.brick_coords(brick);
    let b = grid.band_cells;
    let lo: [u32; 3] = std::array::from_fn(|a| (bc[a] * BRICK).saturating_sub(b));
    let hi: [u32; 3] =
        std::array::from_fn(|a| (bc[a] * BRICK + BRICK - 1 + b).min(grid.dims[a] - 1));
    let mut cand: Vec<(Vec3, u32)> = Vec::new();
    for z in lo[2]..=hi[2] {
        for y in lo[1]..=hi[1] {
            for x in lo[0]..=hi[0] {
                let n = [x, y, z];
                let ob = bins.occ_top[grid.brick_index([x / BRICK, y / BRICK, z / BRICK])];
                if ob == EMPTY {
                    continue;
                }
                let run =
                    bins.occ_cells[ob as usize * BRICK_CELLS as usize + GridParams::local_index(n)];
                if run == EMPTY {
                    continue;
                }
                let (s, e) = (
                    bins.run_start[run as usize],
                    bins.run_start[run as usize + 1],
                );
                cand.extend(
                    bins.sorted[s as usize..e as usize]
                        .iter()
                        .map(|&pi| (Vec3::from(points[pi as usize].p), pi)),
                );
            }
        }
    }
    let band2 = grid.band() * grid.band();
    for (local, slot) in out.iter_mut().enumerate() {
        let l = local as u32;
        let c = [
            bc[0] * BRICK + l % BRICK,
            bc[1] * BRICK + (l / BRICK) % BRICK,
            bc[2] * BRICK + l / (BRICK * BRICK),
        ];
        let centre = grid.cell_center(c);
        let mut best = (f32::INFINITY, EMPTY);
        for &(p, pi) in &cand {
            let d2 = p.distance_squared(centre);
            if d2 < best.0 || (d2 == best.0 && pi < best.1) {
                best = (d2, pi);
            }
        }
        *slot = if best.0 <= band2 { best.1 } else { EMPTY };
    }
}

/// Bytes the field of `grid` with `bricks` allocated bricks needs.
pub fn field_bytes(grid: &GridParams, bricks: usize) -> u64 {
    // In u64: this is the check that refuses grids too large to allocate.
    let top: u64 = grid.bricks.iter().map(|&b| b as u64).product();
    (top + bricks as u64 * BRICK_CELLS as u64) * 4
}

/// The host-side part of a build shared by both backends: plans the grid, bins the model points,
/// refuses a field larger than `opts.max_bytes` (naming its dimensions and size), and lays out
/// the top grid (band brick `i` gets slot `i`).
pub fn plan_and_bin(
    model: &Model,
    opts: &FieldOptions,
) -> Result<(GridParams, Binning, Vec<u32>), Error> {
    let grid = GridParams::plan(model.bounds(), opts)?;
    let bins = bin_points(&grid, &model.points);
    let top = lay_out(&grid, &bins.band_bricks, opts)?;
    Ok((grid, bins, top))
}

/// Refuses a field larger than `opts.max_bytes` (naming its dimensions and size) and lays out
/// the top grid: band brick `i` gets slot `i`.
fn lay_out(grid: &GridParams, band_bricks: &[u32], opts: &FieldOptions) -> Result<Vec<u32>, Error> {
    let bytes = field_bytes(grid, band_bricks.len());
    if bytes > opts.max_bytes {
        return Err(Error::GridTooLarge {
            dims: grid.dims.map(u64::from),
            voxel: f32_as_f64(opts.cell),
            bytes,
            limit: opts.max_bytes,
        });
    }
    let nb = grid.brick_count();
    let mut top = vec![EMPTY; nb];
    for (slot, &b) in band_bricks.iter().enumerate() {
        top[b as usize] = slot as u32;
    }
    Ok(top)
}

/// Builds the whole field on the CPU.
///
/// The CPU answers the same per-cell question as [`field_build_brick`] (the shader's twin, which
/// the tests hold it to bit for bit) the other way round: rather than every cell scanning the
/// points near it, every point visits the cells whose centres lie within the band of it. A cell's
/// nearest point within the band is within the band of the cell's centre, so it visits that
/// cell; each cell keeps the least (squared distance, index) pair it is offered, computed with
/// the twin's arithmetic, so the result is the twin's whatever the visiting order. The work is
/// the band's volume around each point (about 4/3 π b³ cells) instead of a window scan or a tree
/// query per cell, which made this build several times faster than a k-d tree query per
/// candidate cell. Bricks are filled in parallel, each from the points whose band window
/// reaches it (`BandLists`).
pub fn build(model: Arc<Model>, opts: &FieldOptions) -> Result<SquaredDistanceField, Error> {
    let grid = GridParams::plan(model.bounds(), opts)?;
    // The scatter needs neither the cell runs nor the occupancy grid of `bin_points` (the
    // shader twin's inputs): only each point's brick and the band bricks, the same set
    // `bin_points` lists (every occupied cell's band window), marked point by point.
    let cells: Vec<[u32; 3]> = model
        .points
        .par_iter()
        // Every model point lies inside the grid by construction (bounds plus margin).
        .map(|m| grid.cell_of(Vec3::from(m.p)).unwrap_or([0, 0, 0]))
        .collect();
    let lists = BandLists::new(&grid, &cells)?;
    let top = lay_out(&grid, &lists.bricks, opts)?;
    let mut out = vec![EMPTY; lists.bricks.len() * BRICK_CELLS as usize];
    out.par_chunks_mut(BRICK_CELLS as usize)
        .zip(lists.bricks.par_iter())
        .for_each(|(out, &brick)| scatter_brick(&grid, &model.points, &lists, brick, out));
    Ok(SquaredDistanceField {
        id: crate::field::next_field_id(),
        grid,
        top,
        cells: out,
        model,
    })
}

/// The bricks touched by the band window of any of `cells`, in index order (the margin keeps
/// every window inside the grid).
fn band_bricks(grid: &GridParams, cells: &[[u32; 3]]) -> Vec<u32> {
    let nb = grid.brick_count();
    let mut in_band = vec![false; nb];
    for c in cells {
        window_bricks(grid, c, |k| in_band[k] = true);
    }
    (0..nb as u32).filter(|&i| in_band[i as usize]).collect()
}

/// Calls `f` with the index of every brick that the band window of cell `c` (`c` ± the band in
/// cells on each axis) touches; the margin keeps every window inside the grid.
fn window_bricks(grid: &GridParams, c: &[u32; 3], mut f: impl FnMut(usize)) {
    let b = grid.band_cells;
    let lo = c.map(|v| v.saturating_sub(b) / BRICK);
    let hi: [u32; 3] = std::array::from_fn(|a| ((c[a] + b) / BRICK).min(grid.bricks[a] - 1));
    for z in lo[2]..=hi[2] {
        for y in lo[1]..=hi[1] {
            for x in lo[0]..=hi[0] {
                f(grid.brick_index([x, y, z]));
            }
        }
    }
}

/// The band bricks, and under each the model points whose band window (their cell ± the band
/// in cells, the window [`band_bricks`] marks and the shader twin scans) reaches it: a counting
/// sort over the dense brick grid.
///
/// Why lists per brick rather than each brick testing the points of its 27 neighbours: with a
/// band of 2 cells in bricks of 8, three quarters of a neighbour's points lie beyond the band on
/// each axis, so that test rejected most of what it read (a quarter of the build's time on the
/// LiDAR pair's fine field). A point's window reaches about (1 + 2b / 8)³ bricks, 3.4 for b = 2.
struct BandLists {
    /// The bricks some window reaches, in index order (the set [`band_bricks`] gives).
    bricks: Vec<u32>,
    /// Start of each brick's run in `points` (one extra entry at the end), over every brick.
    start: Vec<u32>,
    /// Point indices, brick by brick, ascending within a brick.
    points: Vec<u32>,
}

impl BandLists {
    /// Lists the points whose cells are `cells`.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] if the lists would hold 2³² entries or more (u32 offsets).
    fn new(grid: &GridParams, cells: &[[u32; 3]]) -> Result<Self, Error> {
        let nb = grid.brick_count();
        let mut start = vec![0u32; nb + 1];
        for c in cells {
            window_bricks(grid, c, |k| start[k + 1] += 1);
        }
        for i in 0..nb {
            start[i + 1] = start[i + 1].checked_add(start[i]).ok_or_else(|| {
                Error::InvalidInput(format!(
                    "field build: the {} model points' band windows reach more than 2^32 \
                     bricks in all (a band of {} cells); use a coarser cell or fewer points",
                    cells.len(),
                    grid.band_cells
                ))
            })?;
        }
        let bricks = (0..nb as u32)
            .filter(|&i| start[i as usize + 1] > start[i as usize])
            .collect();
        let mut fill = start.clone();
        let mut points = vec![0u32; start[nb] as usize];
        for (i, c) in cells.iter().enumerate() {
            window_bricks(grid, c, |k| {
                points[fill[k] as usize] = i as u32;
                fill[k] += 1;
            });
        }
        Ok(Self {
            bricks,
            start,
            points,
        })
    }

    fn of(&self, brick: usize) -> &[u32] {
        &self.points[self.start[brick] as usize..self.start[brick + 1] as usize]
    }
}

/// Fills one band brick by scattering the points of its 27 neighbouring bricks into the cells
/// within the band of each (see [`build`]).
///
/// The squared distance from `p` to a cell centre is `((px − cx)² + (py − cy)²) + (pz − cz)²`,
/// the twin's expression; the three per-axis squares are computed once per point for the
/// brick's eight centres on each axis, and a row of eight cells is then offered to the point
/// with one eight-lane sum and comparison.
fn scatter_brick(
    grid: &GridParams,
    points: &[ModelPoint],
    lists: &BandLists,
    brick: u32,
    out: &mut [u32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, the only feature `scatter_brick_avx2` is compiled with.
        return unsafe { scatter_brick_avx2(grid, points, lists, brick, out) };
    }
    scatter_brick_lanes(grid, points, lists, brick, out)
}

/// [`scatter_brick_lanes`] compiled with AVX2 (8-wide lanes; the same IEEE results).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn scatter_brick_avx2(
    grid: &GridParams,
    points: &[ModelPoint],
    lists: &BandLists,
    brick: u32,
    out: &mut [u32],
) {
    scatter_brick_lanes(grid, points, lists, brick, out)
}

#[inline(always)]
fn scatter_brick_lanes(
    grid: &GridParams,
    points: &[ModelPoint],
    lists: &BandLists,
    brick: u32,
    out: &mut [u32],
) {
    let bc = grid.brick_coords(brick);
    let band = grid.band();
    let band2 = band * band;
    // The centres of the brick's cells on each axis, as `GridParams::cell_center` computes them.
    let centre: [F8; 3] = std::array::from_fn(|a| {
        F8(std::array::from_fn(|i| {
            grid.lo[a] + ((bc[a] * BRICK + i as u32) as f32 + 0.5) * grid.cell
        }))
    });
    let (first, last) = (
        Vec3::new(centre[0].0[0], centre[1].0[0], centre[2].0[0]),
        Vec3::new(centre[0].0[7], centre[1].0[7], centre[2].0[7]),
    );
    const ROWS: usize = (BRICK * BRICK) as usize;
    let mut best_d = [F8::splat(f32::INFINITY); ROWS];
    let mut best_i = [[EMPTY; LANES]; ROWS];
    for &pi in lists.of(brick as usize) {
        let p = Vec3::from(points[pi as usize].p);
        // Distance from p to the box of this brick's cell centres.
        let gap = (first - p).max(p - last).max(Vec3::ZERO);
        if gap.length_squared() > band2 {
            continue;
        }
        let sq = |a: usize| {
            let d = F8::splat(p[a]) - centre[a];
            d * d
        };
        let (dx2, dy2, dz2) = (sq(0), sq(1), sq(2));
        for z in 0..BRICK as usize {
            if dz2.0[z] > band2 {
                continue;
            }
            for y in 0..BRICK as usize {
                if dy2.0[y] + dz2.0[z] > band2 {
                    continue;
                }
                let row = z * BRICK as usize + y;
                let d2 = dx2 + F8::splat(dy2.0[y]) + F8::splat(dz2.0[z]);
                let (bd, bi) = (&mut best_d[row], &mut best_i[row]);
                for l in 0..LANES {
                    // Least (distance, index), as in the twin.
                    // (Bitwise, not short-circuit: a select per lane.)
                    let take = (d2.0[l] < bd.0[l]) | ((d2.0[l] == bd.0[l]) & (pi < bi[l]));
                    bd.0[l] = if take { d2.0[l] } else { bd.0[l] };
                    bi[l] = if take { pi } else { bi[l] };
                }
            }
        }
    }
    for (row, (bd, bi)) in best_d.iter().zip(&best_i).enumerate() {
        for l in 0..LANES {
            out[row * LANES + l] = if bd.0[l] <= band2 { bi[l] } else { EMPTY };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metric::Metric;
    use crate::PointCloud;
    use glam::DVec3;

    /// `n` points evenly spread over the sphere of radius `r` about the origin (a Fibonacci
    /// lattice).
    fn sphere_points(n: usize, r: f32) -> Vec<Vec3> {
        let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
        (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let rr = (1.0 - y * y).sqrt();
                let t = golden * i as f32;
                Vec3::new(rr * t.cos(), y, rr * t.sin()) * r
            })
            .collect()
    }

    /// A deterministic stream of uniform values in [0, 1) (a 64-bit LCG) from `seed`.
    fn uniform(seed: u64) -> impl FnMut() -> f32 {
        let mut rng = seed;
        move || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (rng >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    fn sphere_model(n: usize, r: f32) -> Arc<Model> {
        let pts = sphere_points(n, r);
        let normals = pts.iter().map(|p| p.normalize()).collect();
        let mut c = PointCloud::new(DVec3::ZERO, pts).unwrap();
        c.set_normals(Some(normals)).unwrap();
        Arc::new(Model::from_cloud(&c).unwrap())
    }

    #[test]
    fn band_cells_are_exact_nearest_points() {
        let model = sphere_model(3000, 1.0);
        let opts = FieldOptions {
            cell: 0.05,
            band: 0.15,
            max_bytes: 1 << 30,
        };
        let f = SquaredDistanceField::build(model.clone(), &opts).unwrap();
        let band = f.grid.band();
        let mut checked = 0;
        // Every cell centre on a lattice through the grid: brute-force nearest point.
        for iz in 0..f.grid.dims[2] {
            for iy in (0..f.grid.dims[1]).step_by(3) {
                for ix in (0..f.grid.dims[0]).step_by(3) {
                    let c = [ix, iy, iz];
                    let x = f.grid.cell_center(c);
                    let (bd, bi) =
                        model
                            .points
                            .iter()
                            .enumerate()
                            .fold((f32::INFINITY, 0), |b, (i, m)| {
                                let d = Vec3::from(m.p).distance_squared(x);
                                if d < b.0 {
                                    (d, i)
                                } else {
                                    b
                                }
                            });
                    let got = f.nearest(x);
                    if bd.sqrt() <= band * 0.999 {
                        let gi = got.expect("a cell within the band must be filled") as usize;
                        let gd = Vec3::from(model.points[gi].p).distance_squared(x);
                        assert!(
                            (gd - bd).abs() <= 1e-6,
                            "cell {c:?}: {gi} at {gd} vs {bi} at {bd}"
                        );
                        checked += 1;
                    } else if bd.sqrt() > band * 1.001 {
                        assert!(
                            got.is_none(),
                            "cell {c:?} at {} beyond band {band}",
                            bd.sqrt()
                        );
                    }
                }
            }
        }
        assert!(checked > 1000, "only {checked} band cells checked");
    }

    #[test]
    fn scatter_build_equals_the_shader_twin() {
        // A sphere, and a lattice at the cell pitch whose cell centres are equidistant from
        // several points (so the tie rule decides).
        let lattice: Vec<Vec3> = (0..40 * 40 * 2)
            .map(|i| Vec3::new((i % 40) as f32, ((i / 40) % 40) as f32, (i / 1600) as f32) * 0.04)
            .collect();
        let lattice =
            Arc::new(Model::from_cloud(&PointCloud::new(DVec3::ZERO, lattice).unwrap()).unwrap());
        for model in [sphere_model(4000, 1.0), lattice] {
            scatter_build_equals_the_shader_twin_on(model);
        }
    }

    fn scatter_build_equals_the_shader_twin_on(model: Arc<Model>) {
        let opts = FieldOptions {
            cell: 0.04,
            band: 0.12,
            max_bytes: 1 << 30,
        };
        let f = SquaredDistanceField::build(model.clone(), &opts).unwrap();
        let bins = bin_points(&f.grid, &model.points);
        // The same band bricks in the same slots (the scatter lists them point by point).
        assert_eq!(f.cells.len(), bins.band_bricks.len() * BRICK_CELLS as usize);
        assert_eq!(f.top, lay_out(&f.grid, &bins.band_bricks, &opts).unwrap());
        let mut out = vec![0u32; BRICK_CELLS as usize];
        let mut compared = 0;
        for (slot, &b) in bins.band_bricks.iter().enumerate() {
            field_build_brick(&f.grid, &model.points, &bins, b, &mut out);
            let cpu = &f.cells[slot * BRICK_CELLS as usize..(slot + 1) * BRICK_CELLS as usize];
            // The scatter build offers each cell the same candidates with the same arithmetic
            // and tie rule as the twin: the same index, bit for bit.
            assert_eq!(cpu, &out[..], "brick {b}");
            compared += out.iter().filter(|&&v| v != EMPTY).count();
        }
        assert!(compared > 10_000);
    }

    #[test]
    fn lookup_with_descent_finds_the_nearest_sample() {
        let model = sphere_model(5000, 1.0);
        let f = SquaredDistanceField::build(
            model.clone(),
            &FieldOptions {
                cell: 0.06,
                band: 0.15,
                max_bytes: 1 << 30,
            },
        )
        .unwrap();
        let mut next = uniform(12345);
        let mut checked = 0;
        for _ in 0..3000 {
            let dir = Vec3::new(next() - 0.5, next() - 0.5, next() - 0.5).normalize_or_zero();
            let x = dir * (0.92 + 0.16 * next());
            let Some(got) = f.nearest(x) else { continue };
            let brute = model
                .points
                .iter()
                .map(|m| Vec3::from(m.p).distance_squared(x))
                .fold(f32::INFINITY, f32::min);
            let gd = Vec3::from(model.points[got as usize].p).distance_squared(x);
            assert!(gd <= brute * (1.0 + 1e-6), "{x:?}: {gd} vs {brute}");
            checked += 1;
        }
        assert!(checked > 2500);
    }

    #[test]
    fn field_is_zero_at_model_points() {
        let model = sphere_model(2000, 0.5);
        // A cell much finer than the spacing, so each model point is alone near its cell centre.
        let f = SquaredDistanceField::build(
            model.clone(),
            &FieldOptions {
                cell: 0.002,
                band: 0.006,
                max_bytes: 1 << 30,
            },
        )
        .unwrap();
        for m in model.points.iter().step_by(7) {
            let x = Vec3::from(m.p);
            for metric in Metric::ALL {
                let v = f.value(x, metric).unwrap();
                assert!(v < 1e-10, "{metric} at a model point: {v}");
            }
        }
    }

    #[test]
    fn field_values_off_the_surface_follow_each_metric() {
        // A unit sphere with its exact normals (outward) and curvatures (κ = −1: the surface
        // bends away from +n). For x at height h above it and tangential offset s from its
        // nearest sample f, the true squared distance is (|x| − 1)² ≈ h² + h s² / (1 + h): the
        // quadric form is exact to that order, point-to-plane drops the s² term and
        // point-to-point counts all of s².
        let pts = sphere_points(20_000, 1.0);
        let normals: Vec<Vec3> = pts.iter().map(|p| p.normalize()).collect();
        let curv = normals
            .iter()
            .map(|n| {
                let e1 = n.any_orthonormal_vector();
                crate::cloud::Curvature {
                    k1: -1.0,
                    k2: -1.0,
                    e1: e1.to_array(),
                    e2: n.cross(e1).to_array(),
                }
            })
            .collect();
        let mut c = PointCloud::new(DVec3::ZERO, pts).unwrap();
        c.set_normals(Some(normals)).unwrap();
        c.set_curvatures(Some(curv)).unwrap();
        let model = Arc::new(Model::from_cloud(&c).unwrap());
        let f = SquaredDistanceField::build(
            model.clone(),
            &FieldOptions {
                cell: 0.04,
                band: 0.24,
                max_bytes: 1 << 30,
            },
        )
        .unwrap();
        // The field frame's origin is the cloud's centroid (near, not at, the sphere's centre).
        let centre = c.centroid().unwrap();
        let mut next = uniform(0x9e37_79b9_7f4a_7c15);
        let (mut err, mut count) = ([0.0f64; 3], 0);
        for _ in 0..2000 {
            let dir = Vec3::new(next() - 0.5, next() - 0.5, next() - 0.5).normalize_or_zero();
            let h = 0.05 + 0.1 * next();
            let x = dir * (1.0 + h) - centre;
            let truth = ((x + centre).length() - 1.0).powi(2);
            let m = model.points[f.nearest(x).unwrap() as usize];
            let d = x - Vec3::from(m.p);
            // Each metric's value is its own formula at the nearest sample ...
            let point = f.value(x, Metric::Point).unwrap();
            let plane = f.value(x, Metric::Plane).unwrap();
            let quadric = f.value(x, Metric::Quadric).unwrap();
            assert!((point - d.length_squared()).abs() <= 1e-6 * point, "{x:?}");
            assert!((plane - d.dot(Vec3::from(m.n)).powi(2)).abs() <= 1e-6 * plane);
            // ... and they bracket the truth as the formulas say.
            assert!(plane <= truth * (1.0 + 1e-3) && truth <= point * (1.0 + 1e-3));
            for (e, v) in err.iter_mut().zip([point, plane, quadric]) {
                *e += ((v - truth) / truth).abs() as f64;
            }
            count += 1;
        }
        let [point, plane, quadric] = err.map(|e| e / count as f64);
        // Mean relative errors measured: point 1.5e-2, plane 1.2e-3, quadric 1.1e-6 (the
        // samples are about 0.025 apart, so s² is about 1e-4 against h² of 0.0025 to 0.0225).
        assert!(quadric < 1e-4, "quadric {quadric}");
        assert!(quadric * 100.0 < plane, "quadric {quadric}, plane {plane}");
        assert!(plane * 5.0 < point, "plane {plane}, point {point}");
    }

    #[test]
    fn sparse_grid_memory_follows_the_surface() {
        let model = sphere_model(20000, 1.0);
        let f = SquaredDistanceField::build(
            model,
            &FieldOptions {
                cell: 0.005,
                band: 0.015,
                max_bytes: 1 << 30,
            },
        )
        .unwrap();
        let dense = f.grid.dims.iter().map(|&d| d as usize).product::<usize>() * 4;
        assert!(
            f.grid_bytes() * 4 < dense,
            "{} vs dense {dense}",
            f.grid_bytes()
        );
    }

    #[test]
    fn absurd_cell_sizes_are_refused_with_dimensions() {
        let model = sphere_model(100, 1.0);
        let e = SquaredDistanceField::build(
            model.clone(),
            &FieldOptions {
                cell: 1e-7,
                band: 3e-7,
                max_bytes: 1 << 32,
            },
        )
        .unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, Error::GridTooLarge { .. }), "{msg}");
        assert!(msg.contains("bytes") && msg.contains('x'), "{msg}");
        // The cell as given (not its f32 widened to 17 digits), the bytes also in binary units.
        assert!(
            msg.contains("voxel size 0.0000001 ") && msg.contains("iB)"),
            "{msg}"
        );
        let e = SquaredDistanceField::build(
            model.clone(),
            &FieldOptions {
                cell: -1.0,
                band: 1.0,
                max_bytes: 1 << 32,
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("-1"), "{e}");
        // No byte limit, but more than 2³² bricks (2 × 1.1 / 1e-4 cells per axis, 2750 bricks):
        // brick indices are u32, so refused rather than wrapped.
        let e = GridParams::plan(
            model.bounds(),
            &FieldOptions {
                cell: 1e-4,
                band: 1e-4,
                max_bytes: u64::MAX,
            },
        )
        .unwrap_err();
        assert!(matches!(e, Error::GridTooLarge { .. }), "{e}");
        assert!(GridParams::plan(
            model.bounds(),
            &FieldOptions {
                cell: 4e-4,
                band: 4e-4,
                max_bytes: u64::MAX,
            },
        )
        .is_ok());
        // A top grid within the limit whose band bricks are not: refused after the band is
        // known, with the bytes the bricks would need.
        let e = SquaredDistanceField::build(
            sphere_model(3000, 1.0),
            &FieldOptions {
                cell: 0.02,
                band: 0.06,
                max_bytes: 100_000,
            },
        )
        .unwrap_err();
        match e {
            Error::GridTooLarge { bytes, limit, .. } => {
                assert_eq!(limit, 100_000);
                assert!(bytes > 200_000, "{bytes}");
            }
            other => panic!("{other}"),
        }
    }
}
