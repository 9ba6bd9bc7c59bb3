// Workgroup reduction of the linearize partials in workgroup memory, for devices without
// subgroup operations (the faster alternative is linearize_reduce_subgroup.wgsl). Eight of the
// PARTIAL_LEN columns at a time (8 KiB of workgroup memory, within every device's 16 KiB) go
// through a binary tree over the 256 invocations.

const TREE_COLS: u32 = 8u;

var<workgroup> wg_tree: array<f32, 2048>; // TREE_COLS * WG

fn workgroup_reduce(lid: u32, acc: ptr<function, array<f32, PARTIAL_LEN>>, out_base: u32) {
    for (var c0 = 0u; c0 < PARTIAL_LEN; c0 = c0 + TREE_COLS) {
        for (var k = 0u; k < TREE_COLS; k = k + 1u) {
            wg_tree[k * WG + lid] = (*acc)[c0 + k];
        }
        workgroupBarrier();
        for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
            if (lid < stride) {
                for (var k = 0u; k < TREE_COLS; k = k + 1u) {
                    wg_tree[k * WG + lid] = wg_tree[k * WG + lid] + wg_tree[k * WG + lid + stride];
                }
            }
            workgroupBarrier();
        }
        if (lid < TREE_COLS) {
            partials[out_base + c0 + lid] = wg_tree[lid * WG];
        }
        workgroupBarrier();
    }
}
