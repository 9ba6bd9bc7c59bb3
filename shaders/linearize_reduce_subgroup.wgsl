// Workgroup reduction of the linearize partials with subgroup operations (devices with
// wgpu::Features::SUBGROUP). Each subgroup adds its lanes' partial rows with subgroupAdd (eight
// vec4s); one lane per subgroup (the lowest active one) counts its subgroup in with an atomic
// counter, so nothing assumes how invocations map to subgroups or how many there are. The
// subgroups' sums are then stored in the order of their writers' local indices, not in the
// order the atomic handed out (which on a real GPU changes from run to run), so that
// PARTIAL_LEN invocations add them in the same order every time. The alternative for devices
// without subgroups is linearize_reduce_tree.wgsl.

// Subgroups have at least 4 invocations (wgpu never reports a subgroup_min_size below
// wgpu::MINIMUM_SUBGROUP_MIN_SIZE = 4), so a 256-invocation workgroup has at most 64.
const MAX_SUBGROUPS: u32 = 64u;

var<workgroup> wg_slots: atomic<u32>;
var<workgroup> wg_writer: array<u32, MAX_SUBGROUPS>; // local index of each subgroup's writer
var<workgroup> wg_partial: array<vec4<f32>, 512>; // MAX_SUBGROUPS * PARTIAL_LEN / 4

fn workgroup_reduce(lid: u32, acc: ptr<function, Acc>, out_base: u32) {
    if (lid == 0u) {
        atomicStore(&wg_slots, 0u);
    }
    workgroupBarrier();
    let a = *acc;
    let s0 = subgroupAdd(a.v0);
    let s1 = subgroupAdd(a.v1);
    let s2 = subgroupAdd(a.v2);
    let s3 = subgroupAdd(a.v3);
    let s4 = subgroupAdd(a.v4);
    let s5 = subgroupAdd(a.v5);
    let s6 = subgroupAdd(a.v6);
    let s7 = subgroupAdd(a.v7);
    // naga has no subgroupElect: the lowest active lane is the one whose index is broadcast.
    let writer = subgroupBroadcastFirst(lid) == lid;
    if (writer) {
        wg_writer[atomicAdd(&wg_slots, 1u)] = lid;
    }
    workgroupBarrier();
    let n = atomicLoad(&wg_slots);
    if (writer) {
        // This subgroup's place: the number of writers with a lower local index.
        var rank = 0u;
        for (var s = 0u; s < n; s = s + 1u) {
            rank = rank + select(0u, 1u, wg_writer[s] < lid);
        }
        let base = rank * 8u;
        wg_partial[base] = s0;
        wg_partial[base + 1u] = s1;
        wg_partial[base + 2u] = s2;
        wg_partial[base + 3u] = s3;
        wg_partial[base + 4u] = s4;
        wg_partial[base + 5u] = s5;
        wg_partial[base + 6u] = s6;
        wg_partial[base + 7u] = s7;
    }
    workgroupBarrier();
    if (lid < PARTIAL_LEN) {
        var total = 0.0;
        for (var s = 0u; s < n; s = s + 1u) {
            total = total + wg_partial[s * 8u + lid / 4u][lid % 4u];
        }
        partials[out_base + lid] = total;
    }
}
