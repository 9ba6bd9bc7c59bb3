// Field build: WGSL twin of `field_build_brick` in src/cpu/field_build.rs. Needs field.wgsl
// and one of field_build_access.wgsl (inputs in one binding each) or
// field_build_access_split.wgsl (inputs split over several) before it. One workgroup fills one
// band brick: for every cell, the index of the model point nearest to the cell centre within
// the band radius, or EMPTY. The binning (points sorted by cell, runs per occupied cell) is
// computed on the host for both backends (crate::cpu::field_build::bin_points).
//
// Bindings follow the CPU twin's arguments: field_build_brick(grid, points, bins, brick, out),
// with `bins` spelled out in the order of its fields (bindings 1-5 in the access files).

// Rust: crate::gpu::backend::FieldBuildDispatch (16 bytes).
struct FieldBuildDispatch {
    // Band bricks this dispatch fills.
    n_bricks: u32,
    // Workgroups along x; the brick slot is first + wg.y * groups + wg.x.
    groups: u32,
    // Slot of this dispatch's first brick: cells larger than one storage binding are built one
    // binding at a time, each into its own `out_cells`.
    first: u32,
    // Brick of `out_cells` this dispatch's first brick goes to: a binding's bricks are filled
    // by several dispatches of a bounded size (a driver's watchdog ends long GPU tasks).
    out_first: u32,
}

@group(0) @binding(0) var<uniform> grid: GridParams;
@group(0) @binding(6) var<storage, read> band_bricks: array<u32>;
@group(0) @binding(7) var<storage, read_write> out_cells: array<u32>;
@group(0) @binding(8) var<uniform> build: FieldBuildDispatch;

// The nearest model point to the centre of cell `local` of brick `brick`, or EMPTY (the body
// of the CPU twin's loop over cells).
fn field_build_cell(brick: u32, local: u32) -> u32 {
    let bx = brick % grid.bricks.x;
    let by = (brick / grid.bricks.x) % grid.bricks.y;
    let bz = brick / (grid.bricks.x * grid.bricks.y);
    let c = vec3<u32>(bx * BRICK + local % BRICK, by * BRICK + (local / BRICK) % BRICK,
                      bz * BRICK + local / (BRICK * BRICK));
    let centre = cell_center(grid, c);
    let b = i32(grid.band_cells);
    let band = f32(grid.band_cells) * grid.cell;
    let dims = vec3<i32>(grid.dims);
    var best_d2 = 3.4028235e38;
    var best = EMPTY;
    var found = false;
    for (var dz = -b; dz <= b; dz = dz + 1) {
        for (var dy = -b; dy <= b; dy = dy + 1) {
            for (var dx = -b; dx <= b; dx = dx + 1) {
                let n = vec3<i32>(c) + vec3<i32>(dx, dy, dz);
                if (any(n < vec3<i32>(0)) || any(n >= dims)) {
                    continue;
                }
                let nu = vec3<u32>(n);
                let ob = occ_top_at(brick_index(grid, nu / BRICK));
                if (ob == EMPTY) {
                    continue;
                }
                let run = occ_cell_at(ob * BRICK_CELLS + local_index(nu));
                if (run == EMPTY) {
                    continue;
                }
                let end = run_start_at(run + 1u);
                for (var k = run_start_at(run); k < end; k = k + 1u) {
                    let pi = sorted_at(k);
                    let dv = point_p(pi) - centre;
                    let d2 = dv.x * dv.x + dv.y * dv.y + dv.z * dv.z;
                    // Ties go to the lower index, as on the CPU.
                    if (d2 < best_d2 || (d2 == best_d2 && pi < best)) {
                        best_d2 = d2;
                        best = pi;
                        found = true;
                    }
                }
            }
        }
    }
    if (found && best_d2 <= band * band) {
        return best;
    }
    return EMPTY;
}

@compute @workgroup_size(256)
fn field_build(@builtin(workgroup_id) wg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let slot = wg.y * build.groups + wg.x;
    if (slot >= build.n_bricks) {
        return;
    }
    let brick = band_bricks[build.first + slot];
    for (var half = 0u; half < BRICK_CELLS; half = half + 256u) {
        out_cells[(build.out_first + slot) * BRICK_CELLS + half + lid] =
            field_build_cell(brick, half + lid);
    }
}
