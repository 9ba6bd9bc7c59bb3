// Workgroup reduction of the linearize partials in workgroup memory, for devices without
// subgroup operations (the faster alternative is linearize_reduce_subgroup.wgsl). Two of the
// eight vec4s of a partial row at a time (8 KiB of workgroup memory, within every device's
// 16 KiB) go through a binary tree over the 256 invocations.

var<workgroup> wg_tree: array<vec4<f32>, 512>; // 2 * WG

fn workgroup_reduce(lid: u32, acc: ptr<function, Acc>, out_base: u32) {
    let a = *acc;
    for (var round = 0u; round < 4u; round = round + 1u) {
        wg_tree[lid] = acc_vec(a, 2u * round);
        wg_tree[WG + lid] = acc_vec(a, 2u * round + 1u);
        workgroupBarrier();
        for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
            if (lid < stride) {
                wg_tree[lid] = wg_tree[lid] + wg_tree[lid + stride];
                wg_tree[WG + lid] = wg_tree[WG + lid] + wg_tree[WG + lid + stride];
            }
            workgroupBarrier();
        }
        if (lid < 8u) {
            partials[out_base + 8u * round + lid] = wg_tree[(lid / 4u) * WG][lid % 4u];
        }
        workgroupBarrier();
    }
}
