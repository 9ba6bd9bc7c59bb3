// The field arrays the linearize stage reads (the sparse grid's top level and cells, the model
// points and their neighbour graph), one storage binding each, and the accessors that
// linearize.wgsl's lookup and descend read them through. Twin: the slices `top`, `cells`,
// `model.points`, `model.neighbors` of crate::field::SquaredDistanceField.
//
// shaders/field_access_split.wgsl defines the same accessors over arrays split across several
// bindings, for fields larger than one storage binding; the host (crate::gpu::backend) picks the
// module per field. Needs field.wgsl (ModelPoint) in the module.

@group(0) @binding(2) var<storage, read> top: array<u32>;
@group(0) @binding(3) var<storage, read> cells: array<u32>;
@group(0) @binding(4) var<storage, read> model: array<ModelPoint>;
@group(0) @binding(5) var<storage, read> neighbors: array<u32>;

fn top_at(i: u32) -> u32 {
    return top[i];
}

fn cell_at(i: u32) -> u32 {
    return cells[i];
}

fn model_at(i: u32) -> ModelPoint {
    return model[i];
}

// Position and certain-nearest radius of model point i (the descent reads only these).
fn model_p(i: u32) -> vec3<f32> {
    return model[i].p;
}

fn model_r2(i: u32) -> f32 {
    return model[i].r2;
}

fn neighbor_at(i: u32) -> u32 {
    return neighbors[i];
}
