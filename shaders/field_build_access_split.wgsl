// The field build's inputs that can outgrow one storage binding (the model points, the
// binning's top grid and its occupied cells) split over up to 4 bindings each: the same
// accessors as shaders/field_build_access.wgsl, selecting the binding by index range, as
// shaders/field_access_split.wgsl does for the linearize stage. Element i of an array with n
// elements per binding (FieldBuildSplit) is element i - k n of its binding k = i / n. The host
// binds part 0 again in place of parts an array does not have; they are never read. The runs
// and the order (4 bytes per model point, a twelfth of the model points' bytes) stay whole.
//
// Written out per array: WGSL cannot pass a storage array to a function.

// Rust: crate::gpu::backend::FieldBuildSplit (16 bytes): elements per binding of each array.
struct FieldBuildSplit {
    points: u32,
    occ_top: u32,
    occ_cells: u32,
    pad: u32,
}

@group(0) @binding(9) var<uniform> build_split: FieldBuildSplit;

@group(0) @binding(4) var<storage, read> run_start: array<u32>;
@group(0) @binding(5) var<storage, read> sorted: array<u32>;
@group(0) @binding(1) var<storage, read> points_0: array<ModelPoint>;
@group(0) @binding(10) var<storage, read> points_1: array<ModelPoint>;
@group(0) @binding(11) var<storage, read> points_2: array<ModelPoint>;
@group(0) @binding(12) var<storage, read> points_3: array<ModelPoint>;
@group(0) @binding(2) var<storage, read> occ_top_0: array<u32>;
@group(0) @binding(13) var<storage, read> occ_top_1: array<u32>;
@group(0) @binding(14) var<storage, read> occ_top_2: array<u32>;
@group(0) @binding(15) var<storage, read> occ_top_3: array<u32>;
@group(0) @binding(3) var<storage, read> occ_cells_0: array<u32>;
@group(0) @binding(16) var<storage, read> occ_cells_1: array<u32>;
@group(0) @binding(17) var<storage, read> occ_cells_2: array<u32>;
@group(0) @binding(18) var<storage, read> occ_cells_3: array<u32>;

fn point_p(i: u32) -> vec3<f32> {
    let n = build_split.points;
    if (i < n) {
        return points_0[i].p;
    }
    if (i < 2u * n) {
        return points_1[i - n].p;
    }
    if (i < 3u * n) {
        return points_2[i - 2u * n].p;
    }
    return points_3[i - 3u * n].p;
}

fn occ_top_at(i: u32) -> u32 {
    let n = build_split.occ_top;
    if (i < n) {
        return occ_top_0[i];
    }
    if (i < 2u * n) {
        return occ_top_1[i - n];
    }
    if (i < 3u * n) {
        return occ_top_2[i - 2u * n];
    }
    return occ_top_3[i - 3u * n];
}

fn occ_cell_at(i: u32) -> u32 {
    let n = build_split.occ_cells;
    if (i < n) {
        return occ_cells_0[i];
    }
    if (i < 2u * n) {
        return occ_cells_1[i - n];
    }
    if (i < 3u * n) {
        return occ_cells_2[i - 2u * n];
    }
    return occ_cells_3[i - 3u * n];
}

fn run_start_at(i: u32) -> u32 {
    return run_start[i];
}

fn sorted_at(i: u32) -> u32 {
    return sorted[i];
}
