// Column sums of a row-major f32 matrix: the second-level reduction of per-workgroup partial
// sums (each row is one workgroup's partial of `width` floats). CPU twin: `column_sums_cpu` in
// src/gpu/reduce.rs. Workgroup `g` sums rows [g * rows_per_group, (g + 1) * rows_per_group) and
// writes `width` floats to output[g * width ..]; the host adds the groups' results in f64.
//
// WGSL has no float atomics: each invocation sums a strided share of the rows in a register,
// then the workgroup adds the 256 registers with a tree in workgroup memory.

struct ReduceParams {
    rows: u32,
    width: u32,
    rows_per_group: u32,
    _pad: u32,
}

const REDUCE_WG: u32 = 256u;

@group(0) @binding(0) var<storage, read> input: array<f32>;
@group(0) @binding(1) var<storage, read_write> output: array<f32>;
@group(0) @binding(2) var<uniform> params: ReduceParams;

var<workgroup> scratch: array<f32, REDUCE_WG>;

// Sums scratch[0..REDUCE_WG) into scratch[0]. Every invocation of the workgroup must call it.
fn tree_sum(lid: u32) -> f32 {
    for (var stride = REDUCE_WG / 2u; stride > 0u; stride = stride / 2u) {
        if (lid < stride) {
            scratch[lid] = scratch[lid] + scratch[lid + stride];
        }
        workgroupBarrier();
    }
    return scratch[0];
}

@compute @workgroup_size(256)
fn column_sums(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let first = wg.x * params.rows_per_group;
    let last = min(first + params.rows_per_group, params.rows);
    for (var col = 0u; col < params.width; col = col + 1u) {
        var acc = 0.0;
        for (var row = first + lid; row < last; row = row + REDUCE_WG) {
            acc = acc + input[row * params.width + col];
        }
        scratch[lid] = acc;
        workgroupBarrier();
        let total = tree_sum(lid);
        if (lid == 0u) {
            output[wg.x * params.width + col] = total;
        }
        // scratch[0] is read by invocation 0 above before the next column overwrites it.
        workgroupBarrier();
    }
}
