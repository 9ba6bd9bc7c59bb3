// The squared distance field's shared types and grid arithmetic: WGSL twin of src/field.rs
// (`GridParams`, `ModelPoint`, `GridParams::cell_of`, `brick_index`, `local_index`,
// `cell_center`). Pure functions of their arguments, so both field_build.wgsl and linearize.wgsl
// include this file; the bindings live in those files.

const BRICK: u32 = 8u;
const BRICK_CELLS: u32 = 512u;
const EMPTY: u32 = 0xffffffffu;

// Rust: crate::field::GridParams (48 bytes; tests/gpu_layout.rs checks the offsets).
struct GridParams {
    lo: vec3<f32>,
    inv_cell: f32,
    dims: vec3<u32>,
    cell: f32,
    bricks: vec3<u32>,
    band_cells: u32,
}

// Rust: crate::field::ModelPoint (48 bytes).
struct ModelPoint {
    p: vec3<f32>,
    k1: f32,
    n: vec3<f32>,
    k2: f32,
    e1: vec3<f32>,
    // Squared radius of the ball around p in which p is certainly the nearest sample.
    r2: f32,
}

// `Option<[u32; 3]>` of the Rust side: `ok` false outside the grid.
struct CellOf {
    c: vec3<u32>,
    ok: bool,
}

// Integer cell of `x`; not ok outside the grid (and for NaN coordinates, whose comparisons fail).
fn cell_of(grid: GridParams, x: vec3<f32>) -> CellOf {
    let c = (x - grid.lo) * grid.inv_cell;
    if (!(c.x >= 0.0 && c.y >= 0.0 && c.z >= 0.0)) {
        return CellOf(vec3<u32>(0u), false);
    }
    // f32 -> u32 saturates, like Rust's `as u32`.
    let ci = vec3<u32>(c);
    if (ci.x >= grid.dims.x || ci.y >= grid.dims.y || ci.z >= grid.dims.z) {
        return CellOf(vec3<u32>(0u), false);
    }
    return CellOf(ci, true);
}

// Linear index of brick `b`.
fn brick_index(grid: GridParams, b: vec3<u32>) -> u32 {
    return (b.z * grid.bricks.y + b.y) * grid.bricks.x + b.x;
}

// Index of cell `c` within its brick.
fn local_index(c: vec3<u32>) -> u32 {
    let m = BRICK - 1u;
    return (((c.z & m) * BRICK + (c.y & m)) * BRICK + (c.x & m));
}

// Centre of cell `c` in the field frame.
fn cell_center(grid: GridParams, c: vec3<u32>) -> vec3<f32> {
    return grid.lo + (vec3<f32>(c) + 0.5) * grid.cell;
}
