// The linearize stage: WGSL twin of src/cpu/linearize.rs. Needs field.wgsl, one of
// field_access.wgsl / field_access_split.wgsl (the field's bindings and accessors) and
// metric.wgsl before it and one of linearize_reduce_subgroup.wgsl / linearize_reduce_tree.wgsl
// (which define `workgroup_reduce`) after it.
//
// For every data point q: x = R q + t (field frame), look up the model point stored for x's
// cell and descend the model's neighbour graph to the sample f nearest to x, reject
// it beyond the maximum correspondence distance, form the metric's rows r_k = √λ_k (x − f)·a_k
// with Jacobians J_k = √λ_k [x × a_k, a_k] (left perturbation, rotation first: src/se3.rs),
// weight the point by the robust kernel of its residual norm, and accumulate H = Σ w JᵀJ (upper
// triangle, row-major), b = Σ w Jᵀ r, the cost, the inlier count and Σ|x − f|² into
// PARTIAL_LEN floats. Each workgroup reduces its invocations' partials into one row of
// `partials`; the host adds the rows in f64.
//
// Batched hypotheses: workgroup_id.y selects the pose, so K poses of the same data are
// evaluated against one field in one dispatch, with K rows of partials per workgroup column.
//
// Bindings follow the CPU twin's arguments:
// linearize_point(p, grid, top, cells, model, neighbors, q, acc).

const WG: u32 = 256u;
const PARTIAL_LEN: u32 = 32u;

// Rust: crate::cpu::linearize::LinearizeParams (80 bytes).
struct LinearizeParams {
    rows: array<vec4<f32>, 3>,
    max_dist2: f32,
    scale: f32,
    metric: u32,
    kernel: u32,
    n_points: u32,
    pad: array<u32, 3>,
}

// Rust: crate::gpu::backend::LinearizeDispatch (16 bytes).
struct LinearizeDispatch {
    // Data points each invocation visits (consecutive blocks of WG points).
    points_per_thread: u32,
    // Workgroups along x (per pose).
    groups: u32,
    // Poses along y.
    n_poses: u32,
    pad: u32,
}

// The poses of one dispatch, one 80-byte LinearizeParams each: the only upload per iteration.
// A storage array, not a uniform, because the batched hypotheses put K of them in one dispatch
// (workgroup y picks the pose) and a uniform array needs its length at compile time; for one
// pose it is the same 80 bytes either way.
@group(0) @binding(0) var<storage, read> params: array<LinearizeParams>;
@group(0) @binding(1) var<uniform> grid: GridParams;
// Bindings 2-5 (the field's top grid, cells, model points and neighbour graph) and their
// accessors top_at, cell_at, model_at, model_p, model_r2, neighbor_at are in
// field_access.wgsl, or field_access_split.wgsl for fields larger than one storage binding.
@group(0) @binding(6) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> partials: array<f32>;
@group(0) @binding(8) var<uniform> dispatch: LinearizeDispatch;
@group(0) @binding(9) var<storage, read_write> norms: array<f32>;

// Rust: crate::field::{MODEL_NEIGHBORS, MAX_DESCENT} (tests/gpu_layout.rs compares them).
const MODEL_NEIGHBORS: u32 = 8u;
const MAX_DESCENT: u32 = 8u;

// Transforms q by the pose rows.
fn transform(p: LinearizeParams, q: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(
        dot(p.rows[0].xyz, q) + p.rows[0].w,
        dot(p.rows[1].xyz, q) + p.rows[1].w,
        dot(p.rows[2].xyz, q) + p.rows[2].w,
    );
}

// The nearest model point index stored for the cell containing x, or EMPTY (twin of
// crate::field::lookup; the top grid and cells are read through top_at and cell_at).
fn lookup(x: vec3<f32>) -> u32 {
    let co = cell_of(grid, x);
    if (!co.ok) {
        return EMPTY;
    }
    let c = co.c;
    let slot = top_at(brick_index(grid, c / BRICK));
    if (slot == EMPTY) {
        return EMPTY;
    }
    return cell_at(slot * BRICK_CELLS + local_index(c));
}

// The result of `descend`: a model point index and its squared distance to the query.
struct Nearest {
    idx: u32,
    d2: f32,
}

fn dist2_to(i: u32, x: vec3<f32>) -> f32 {
    let v = model_p(i) - x;
    return v.x * v.x + v.y * v.y + v.z * v.z;
}

// From model point `start`, walks the neighbour graph to the sample nearest to x (twin of
// crate::field::descend; model points and neighbours are read through model_p, model_r2 and
// neighbor_at).
fn descend(x: vec3<f32>, start: u32) -> Nearest {
    var best = start;
    var bd = dist2_to(start, x);
    for (var step = 0u; step < MAX_DESCENT; step = step + 1u) {
        // Inside the current sample's certain-nearest ball: no neighbour can be closer.
        if (bd < model_r2(best)) {
            break;
        }
        var next = best;
        let base = best * MODEL_NEIGHBORS;
        for (var k = 0u; k < MODEL_NEIGHBORS; k = k + 1u) {
            let j = neighbor_at(base + k);
            let d = dist2_to(j, x);
            // Strictly closer, ties to the lower index, as on the CPU.
            if (d < bd || (d == bd && j < next)) {
                bd = d;
                next = j;
            }
        }
        if (next == best) {
            break;
        }
        best = next;
    }
    return Nearest(best, bd);
}

// The residual rows of one correspondence: directions a0..a2 and their √λ in s. Rows a metric
// does not use get s = 0 and are skipped by linearize_point, like the CPU twin's `nrows`.
struct MetricRows {
    a0: vec3<f32>,
    a1: vec3<f32>,
    a2: vec3<f32>,
    s: vec3<f32>,
}

fn metric_rows(metric: u32, m: ModelPoint, d: vec3<f32>) -> MetricRows {
    if (metric == 0u) {
        return MetricRows(vec3<f32>(1.0, 0.0, 0.0), vec3<f32>(0.0, 1.0, 0.0),
                          vec3<f32>(0.0, 0.0, 1.0), vec3<f32>(1.0));
    }
    if (metric == 1u) {
        return MetricRows(m.n, vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(1.0, 0.0, 0.0));
    }
    let e2 = cross(m.n, m.e1);
    let dn = dot(d, m.n);
    return MetricRows(m.n, m.e1, e2,
        vec3<f32>(1.0, sqrt(quadric_lambda(dn, m.k1)), sqrt(quadric_lambda(dn, m.k2))));
}

// One invocation's running partial sums: the PARTIAL_LEN floats of a partial-sum row as eight
// vec4s, so that every access has a constant index and stays in registers (an array indexed
// in a loop spills to memory on lavapipe and ran 3-4x slower). Floats 0-20: H's upper
// triangle, row-major; 21-26: b; 27: cost; 28: inliers; 29: Σ|x − f|²; 30-31: zero.
struct Acc {
    v0: vec4<f32>,
    v1: vec4<f32>,
    v2: vec4<f32>,
    v3: vec4<f32>,
    v4: vec4<f32>,
    v5: vec4<f32>,
    v6: vec4<f32>,
    v7: vec4<f32>,
}

// Float i / 4 of the row as a vec4 (constant-folded wherever i is constant).
fn acc_vec(acc: Acc, i: u32) -> vec4<f32> {
    switch i {
        case 0u: { return acc.v0; }
        case 1u: { return acc.v1; }
        case 2u: { return acc.v2; }
        case 3u: { return acc.v3; }
        case 4u: { return acc.v4; }
        case 5u: { return acc.v5; }
        case 6u: { return acc.v6; }
        default: { return acc.v7; }
    }
}

// Linearizes one data point and adds it to acc; false if it has no correspondence.
fn linearize_point(p: LinearizeParams, q: vec3<f32>, acc: ptr<function, Acc>) -> bool {
    let x = transform(p, q);
    let start = lookup(x);
    if (start == EMPTY) {
        return false;
    }
    let near = descend(x, start);
    if (near.d2 > p.max_dist2) {
        return false;
    }
    accumulate(p, x, model_at(near.idx), near.d2, acc);
    return true;
}

// Adds one correspondence (transformed data point x, model point m at squared distance dist2)
// to acc: the metric's rows, the robust weight, w JᵀJ, w Jᵀr, cost, inlier count, |x − f|².
//
// As on the CPU side: the point's form is one symmetric 3x3 matrix A = Σ_k λ_k a_k a_kᵀ, so
// e² = dᵀ A d, and with G = [[x]×; I] (J_k = √λ_k G a_k) the point adds H = G (wA) Gᵀ and
// b = G (wA) d, formed from the 3x3 blocks [x]× wA [x]×ᵀ, [x]× wA and wA.
fn accumulate(p: LinearizeParams, x: vec3<f32>, m: ModelPoint, dist2: f32,
              acc: ptr<function, Acc>) {
    let d = x - m.p;
    let rows = metric_rows(p.metric, m, d);
    // λ_k = s_k²; rows a metric does not use have s = 0 and add exact zeros.
    let l = rows.s * rows.s;
    let a0 = rows.a0;
    let a1 = rows.a1;
    let a2 = rows.a2;
    let am0 = l.x * a0.x * a0.x + l.y * a1.x * a1.x + l.z * a2.x * a2.x;
    let am1 = l.x * a0.x * a0.y + l.y * a1.x * a1.y + l.z * a2.x * a2.y;
    let am2 = l.x * a0.x * a0.z + l.y * a1.x * a1.z + l.z * a2.x * a2.z;
    let am3 = l.x * a0.y * a0.y + l.y * a1.y * a1.y + l.z * a2.y * a2.y;
    let am4 = l.x * a0.y * a0.z + l.y * a1.y * a1.z + l.z * a2.y * a2.z;
    let am5 = l.x * a0.z * a0.z + l.y * a1.z * a1.z + l.z * a2.z * a2.z;
    let ad = vec3<f32>(am0 * d.x + am1 * d.y + am2 * d.z,
                       am1 * d.x + am3 * d.y + am4 * d.z,
                       am2 * d.x + am4 * d.y + am5 * d.z);
    let e2 = max(dot(d, ad), 0.0);
    let wc = robust_weight_cost(p.kernel, sqrt(e2), p.scale);
    let w = wc.x;
    let r0 = vec3<f32>(am0, am1, am2) * w;
    let r1 = vec3<f32>(am1, am3, am4) * w;
    let r2 = vec3<f32>(am2, am4, am5) * w;
    let v = ad * w;
    // B = [x]× wA, row by row; H's rotation block entry (i, j) is B_i · ([x]× row j).
    let b0 = r2 * x.y - r1 * x.z;
    let b1 = r0 * x.z - r2 * x.x;
    let b2 = r1 * x.x - r0 * x.y;
    let k0 = vec3<f32>(0.0, -x.z, x.y);
    let k1 = vec3<f32>(x.z, 0.0, -x.x);
    let k2 = vec3<f32>(-x.y, x.x, 0.0);
    let bt = cross(x, v);
    // Floats 0-20: H's upper triangle row-major; 21-26: b; 27 cost; 28 inliers; 29 |x − f|².
    (*acc).v0 = (*acc).v0 + vec4<f32>(dot(b0, k0), dot(b0, k1), dot(b0, k2), b0.x);
    (*acc).v1 = (*acc).v1 + vec4<f32>(b0.y, b0.z, dot(b1, k1), dot(b1, k2));
    (*acc).v2 = (*acc).v2 + vec4<f32>(b1.x, b1.y, b1.z, dot(b2, k2));
    (*acc).v3 = (*acc).v3 + vec4<f32>(b2.x, b2.y, b2.z, r0.x);
    (*acc).v4 = (*acc).v4 + vec4<f32>(r0.y, r0.z, r1.y, r1.z);
    (*acc).v5 = (*acc).v5 + vec4<f32>(r2.z, bt.x, bt.y, bt.z);
    (*acc).v6 = (*acc).v6 + vec4<f32>(v.x, v.y, v.z, wc.y);
    (*acc).v7 = (*acc).v7 + vec4<f32>(1.0, dist2, 0.0, 0.0);
}

// One row of PARTIAL_LEN floats per (pose, workgroup): partials[(pose * groups + group) * 32].
@compute @workgroup_size(256)
fn linearize(@builtin(workgroup_id) wg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let pose = wg.y;
    let p = params[pose];
    let first = wg.x * WG * dispatch.points_per_thread;
    var acc = Acc();
    for (var k = 0u; k < dispatch.points_per_thread; k = k + 1u) {
        let i = first + k * WG + lid;
        if (i < p.n_points) {
            linearize_point(p, points[i].xyz, &acc);
        }
    }
    workgroup_reduce(lid, &acc, (pose * dispatch.groups + wg.x) * PARTIAL_LEN);
}

// Per data point residual norm before the robust kernel, or -1 without a correspondence (twin
// of crate::cpu::linearize::residual_norms; pose 0 of `params`).
@compute @workgroup_size(256)
fn residual_norms(@builtin(workgroup_id) wg: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32) {
    let p = params[0];
    let i = (wg.y * dispatch.groups + wg.x) * WG + lid;
    if (i >= p.n_points) {
        return;
    }
    let x = transform(p, points[i].xyz);
    let start = lookup(x);
    if (start == EMPTY) {
        norms[i] = -1.0;
        return;
    }
    let m = model_at(descend(x, start).idx);
    let d = x - m.p;
    if (dot(d, d) > p.max_dist2) {
        norms[i] = -1.0;
        return;
    }
    let rows = metric_rows(p.metric, m, d);
    let r = rows.s * vec3<f32>(dot(d, rows.a0), dot(d, rows.a1), dot(d, rows.a2));
    norms[i] = sqrt(dot(r, r));
}
