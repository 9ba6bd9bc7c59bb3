// The field arrays of the linearize stage split over up to 4 storage bindings each, for fields
// whose arrays exceed the device's max_storage_buffer_binding_size: the same accessors as
// shaders/field_access.wgsl, selecting the binding by index range (see that file's header).
// Element i of an array with n elements per binding (FieldSplit) is element i - k n of its
// binding k = i / n. The host binds part 0 again in place of parts an array does not have; they
// are never read, since every index is below the array's length.
//
// Written out per array: WGSL cannot pass a storage array to a function.

// Rust: crate::gpu::backend::FieldSplit (16 bytes): elements per binding of each array.
struct FieldSplit {
    top: u32,
    cells: u32,
    model: u32,
    neighbors: u32,
}

@group(0) @binding(10) var<uniform> split: FieldSplit;

@group(0) @binding(2) var<storage, read> top_0: array<u32>;
@group(0) @binding(11) var<storage, read> top_1: array<u32>;
@group(0) @binding(12) var<storage, read> top_2: array<u32>;
@group(0) @binding(13) var<storage, read> top_3: array<u32>;
@group(0) @binding(3) var<storage, read> cells_0: array<u32>;
@group(0) @binding(14) var<storage, read> cells_1: array<u32>;
@group(0) @binding(15) var<storage, read> cells_2: array<u32>;
@group(0) @binding(16) var<storage, read> cells_3: array<u32>;
@group(0) @binding(4) var<storage, read> model_0: array<ModelPoint>;
@group(0) @binding(17) var<storage, read> model_1: array<ModelPoint>;
@group(0) @binding(18) var<storage, read> model_2: array<ModelPoint>;
@group(0) @binding(19) var<storage, read> model_3: array<ModelPoint>;
@group(0) @binding(5) var<storage, read> neighbors_0: array<u32>;
@group(0) @binding(20) var<storage, read> neighbors_1: array<u32>;
@group(0) @binding(21) var<storage, read> neighbors_2: array<u32>;
@group(0) @binding(22) var<storage, read> neighbors_3: array<u32>;

fn top_at(i: u32) -> u32 {
    let n = split.top;
    if (i < n) {
        return top_0[i];
    }
    if (i < 2u * n) {
        return top_1[i - n];
    }
    if (i < 3u * n) {
        return top_2[i - 2u * n];
    }
    return top_3[i - 3u * n];
}

fn cell_at(i: u32) -> u32 {
    let n = split.cells;
    if (i < n) {
        return cells_0[i];
    }
    if (i < 2u * n) {
        return cells_1[i - n];
    }
    if (i < 3u * n) {
        return cells_2[i - 2u * n];
    }
    return cells_3[i - 3u * n];
}

fn model_at(i: u32) -> ModelPoint {
    let n = split.model;
    if (i < n) {
        return model_0[i];
    }
    if (i < 2u * n) {
        return model_1[i - n];
    }
    if (i < 3u * n) {
        return model_2[i - 2u * n];
    }
    return model_3[i - 3u * n];
}

// Position and certain-nearest radius of model point i (the descent reads only these).
fn model_p(i: u32) -> vec3<f32> {
    let n = split.model;
    if (i < n) {
        return model_0[i].p;
    }
    if (i < 2u * n) {
        return model_1[i - n].p;
    }
    if (i < 3u * n) {
        return model_2[i - 2u * n].p;
    }
    return model_3[i - 3u * n].p;
}

fn model_r2(i: u32) -> f32 {
    let n = split.model;
    if (i < n) {
        return model_0[i].r2;
    }
    if (i < 2u * n) {
        return model_1[i - n].r2;
    }
    if (i < 3u * n) {
        return model_2[i - 2u * n].r2;
    }
    return model_3[i - 3u * n].r2;
}

fn neighbor_at(i: u32) -> u32 {
    let n = split.neighbors;
    if (i < n) {
        return neighbors_0[i];
    }
    if (i < 2u * n) {
        return neighbors_1[i - n];
    }
    if (i < 3u * n) {
        return neighbors_2[i - 2u * n];
    }
    return neighbors_3[i - 3u * n];
}
