// Workgroup reduction of the linearize partials with subgroup operations (devices with
// wgpu::Features::SUBGROUP). Each subgroup adds its lanes' PARTIAL_LEN floats with subgroupAdd;
// one lane per subgroup (the lowest active one) claims a slot with an atomic counter (so nothing assumes how
// invocations map to subgroups) and stores its sums; then PARTIAL_LEN invocations add the slots.
// The alternative for devices without subgroups is linearize_reduce_tree.wgsl.

// Subgroups have at least 4 invocations, so a 256-invocation workgroup has at most 64.
const MAX_SUBGROUPS: u32 = 64u;

var<workgroup> wg_slots: atomic<u32>;
var<workgroup> wg_partial: array<f32, 2048>; // MAX_SUBGROUPS * PARTIAL_LEN

fn workgroup_reduce(lid: u32, acc: ptr<function, array<f32, PARTIAL_LEN>>, out_base: u32) {
    if (lid == 0u) {
        atomicStore(&wg_slots, 0u);
    }
    workgroupBarrier();
    var sums = array<f32, PARTIAL_LEN>();
    for (var i = 0u; i < PARTIAL_LEN; i = i + 1u) {
        sums[i] = subgroupAdd((*acc)[i]);
    }
    // naga has no subgroupElect: the lowest active lane is the one whose index is broadcast.
    if (subgroupBroadcastFirst(lid) == lid) {
        let slot = atomicAdd(&wg_slots, 1u);
        for (var i = 0u; i < PARTIAL_LEN; i = i + 1u) {
            wg_partial[slot * PARTIAL_LEN + i] = sums[i];
        }
    }
    workgroupBarrier();
    let n = atomicLoad(&wg_slots);
    if (lid < PARTIAL_LEN) {
        var total = 0.0;
        for (var s = 0u; s < n; s = s + 1u) {
            total = total + wg_partial[s * PARTIAL_LEN + lid];
        }
        partials[out_base + lid] = total;
    }
}
