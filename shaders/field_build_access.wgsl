// The inputs of the field build (the model points and the host's binning of them), one storage
// binding each, and the accessors that field_build.wgsl reads them through. Twin: the slices
// `points` and `bins.occ_top`, `bins.occ_cells`, `bins.run_start`, `bins.sorted` of
// crate::cpu::field_build::field_build_brick.
//
// shaders/field_build_access_split.wgsl defines the same accessors over the arrays that can
// outgrow one storage binding, split across several; the host (crate::gpu::backend) picks the
// module per build. Needs field.wgsl (ModelPoint) in the module.

@group(0) @binding(1) var<storage, read> points: array<ModelPoint>;
@group(0) @binding(2) var<storage, read> occ_top: array<u32>;
@group(0) @binding(3) var<storage, read> occ_cells: array<u32>;
@group(0) @binding(4) var<storage, read> run_start: array<u32>;
@group(0) @binding(5) var<storage, read> sorted: array<u32>;

fn point_p(i: u32) -> vec3<f32> {
    return points[i].p;
}

fn occ_top_at(i: u32) -> u32 {
    return occ_top[i];
}

fn occ_cell_at(i: u32) -> u32 {
    return occ_cells[i];
}

fn run_start_at(i: u32) -> u32 {
    return run_start[i];
}

fn sorted_at(i: u32) -> u32 {
    return sorted[i];
}
