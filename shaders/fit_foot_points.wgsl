// The curve fit's foot-point stage: for every data point p, the foot point x(u) on a B-spline
// curve (2D or 3D, clamped or periodic, degree <= 7) and the point's error form A of
// (x_c(u) - p)^T A (x_c(u) - p) for PDM, TDM or SDM.
// CPU twin: `Shape::foot_points` for `BSplineCurve` in src/fit/shapes.rs (the same search:
// the nearest of the given samples, then Newton on |x(u) - p|^2 with the step clamped to the
// longest span and the parameter clamped or wrapped), in f64 there and f32 here; tests/gpu_fit.rs
// compares the two.
//
// Coordinates are relative to an origin the host chose near the curve (f32 keeps 7 digits of
// the coordinates' offsets from it, not of their absolute values).

struct FootParams {
    n_points: u32,
    n_samples: u32,
    degree: u32,
    // Distinct control points: unrolled index i >= n_ctrl is control point i - n_ctrl.
    n_ctrl: u32,
    n_knots: u32,
    periodic: u32,
    // 0 PDM, 1 TDM, 2 SDM.
    method: u32,
    // 2: planar curve (normals in the plane); 3: space curve (no normal).
    dim: u32,
    lo: f32,
    hi: f32,
    max_step: f32,
    // Planar curves: +1 the left normal (-t.y, t.x), -1 the right one (outward on a
    // counter-clockwise closed curve).
    normal_sign: f32,
}

struct FootRecord {
    // xyz: the foot point; w: its parameter u.
    x: vec4<f32>,
    // xyz: the unit normal (planar curves; zero in 3D); w: |x - p|^2.
    normal: vec4<f32>,
    // The symmetric 3x3 form: (a00, a01, a02, a11), (a12, a22, first, order) where first (the
    // unrolled index of the first non-zero basis function) and order (degree + 1) are u32 bits.
    a0: vec4<f32>,
    a1: vec4<f32>,
    // The degree + 1 non-zero basis functions' values at u.
    w0: vec4<f32>,
    w1: vec4<f32>,
}

const FOOT_WG: u32 = 64u;
const MAX_ORDER: u32 = 8u;
const NEWTON_ITERATIONS: u32 = 12u;
// Newton stops when the parameter moved by less than this fraction of the longest span. The
// twin's f64 bound (1e-10) is below f32 resolution; 1e-6 is about one f32 ulp of a parameter
// in a span of unit width.
const NEWTON_STOP: f32 = 1.0e-6;

@group(0) @binding(0) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> knots: array<f32>;
@group(0) @binding(2) var<storage, read> control: array<vec4<f32>>;
// xyz: a sample of the curve; w: its parameter.
@group(0) @binding(3) var<storage, read> samples: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> feet: array<FootRecord>;
@group(0) @binding(5) var<uniform> params: FootParams;

var<workgroup> tile: array<vec4<f32>, FOOT_WG>;

struct Basis {
    // Unrolled index of the first non-zero function (span - degree).
    first: u32,
    v: array<f32, MAX_ORDER>,
    d1: array<f32, MAX_ORDER>,
    d2: array<f32, MAX_ORDER>,
}

struct CurvePoint {
    x: vec3<f32>,
    d1: vec3<f32>,
    d2: vec3<f32>,
}

// 1 / (t[i+k] - t[i]), 0 where the knots coincide or past the end (as the twin's table).
fn inv_diff(i: u32, k: u32) -> f32 {
    if (i + k >= params.n_knots) {
        return 0.0;
    }
    let d = knots[i + k] - knots[i];
    if (d > 0.0) {
        return 1.0 / d;
    }
    return 0.0;
}

fn unrolled() -> u32 {
    if (params.periodic != 0u) {
        return params.n_ctrl + params.degree;
    }
    return params.n_ctrl;
}

// u brought into the domain: wrapped on periodic knots, clamped otherwise.
fn normalize_param(u: f32) -> f32 {
    let lo = params.lo;
    let hi = params.hi;
    if (params.periodic != 0u) {
        let t = hi - lo;
        let w = lo + (u - lo) - floor((u - lo) / t) * t;
        if (w >= hi) {
            return lo;
        }
        return w;
    }
    return clamp(u, lo, hi);
}

// The span k with t_k <= u < t_{k+1} (the last non-empty span at the upper end).
fn find_span(u: f32) -> u32 {
    let p = params.degree;
    let top = unrolled();
    if (u >= knots[top]) {
        var k = top - 1u;
        while (k > p && knots[k] == knots[k + 1u]) {
            k = k - 1u;
        }
        return k;
    }
    var lo = p;
    var hi = top;
    while (hi - lo > 1u) {
        let mid = (lo + hi) / 2u;
        if (u < knots[mid]) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    return lo;
}

// Derivative of the degree-k functions from the degree-(k-1) values `lower` (Cox-de Boor).
fn derive(lower: array<f32, MAX_ORDER>, k: u32, span: u32) -> array<f32, MAX_ORDER> {
    var out: array<f32, MAX_ORDER>;
    for (var j = 0u; j <= k; j = j + 1u) {
        let i = span + j - k;
        var v = 0.0;
        if (j >= 1u) {
            v = v + lower[j - 1u] * inv_diff(i, k);
        }
        if (j < k) {
            v = v - lower[j] * inv_diff(i + 1u, k);
        }
        out[j] = f32(k) * v;
    }
    return out;
}

// The non-zero basis functions at u (already in the domain) and two derivatives.
fn eval_basis(u: f32) -> Basis {
    let p = params.degree;
    let span = find_span(u);
    // b[k][j] = N_{span-k+j, k}(u).
    var b: array<array<f32, MAX_ORDER>, MAX_ORDER>;
    b[0][0] = 1.0;
    for (var k = 1u; k <= p; k = k + 1u) {
        for (var j = 0u; j <= k; j = j + 1u) {
            let i = span + j - k;
            var v = 0.0;
            if (j >= 1u) {
                v = v + b[k - 1u][j - 1u] * (u - knots[i]) * inv_diff(i, k);
            }
            if (j < k) {
                v = v + b[k - 1u][j] * (knots[i + k + 1u] - u) * inv_diff(i + 1u, k);
            }
            b[k][j] = v;
        }
    }
    var out: Basis;
    out.first = span - p;
    out.v = b[p];
    if (p >= 1u) {
        out.d1 = derive(b[p - 1u], p, span);
    }
    if (p >= 2u) {
        out.d2 = derive(derive(b[p - 2u], p - 1u, span), p, span);
    }
    return out;
}

fn control_point(unrolled_index: u32) -> vec3<f32> {
    var i = unrolled_index;
    if (params.periodic != 0u && i >= params.n_ctrl) {
        i = i - params.n_ctrl;
    }
    return control[i].xyz;
}

fn combine(b: Basis) -> CurvePoint {
    var c: CurvePoint;
    c.x = vec3<f32>(0.0);
    c.d1 = vec3<f32>(0.0);
    c.d2 = vec3<f32>(0.0);
    for (var j = 0u; j <= params.degree; j = j + 1u) {
        let q = control_point(b.first + j);
        c.x = c.x + q * b.v[j];
        c.d1 = c.d1 + q * b.d1[j];
        c.d2 = c.d2 + q * b.d2[j];
    }
    return c;
}

// The SDM tangential weight for kd = kappa * d (fit::sdm_weight).
fn sdm_weight(kappa_d: f32) -> f32 {
    if (kappa_d <= 0.0) {
        let a = -kappa_d;
        return a / (1.0 + a);
    }
    return 0.0;
}

@compute @workgroup_size(FOOT_WG)
fn foot_points(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let n = gid.x;
    let in_range = n < params.n_points;
    var p = vec3<f32>(0.0);
    if (in_range) {
        p = points[n].xyz;
    }

    // The nearest sample, the samples streamed through workgroup memory (every invocation
    // takes part in the loads and barriers, in range or not).
    var best = 3.4e38;
    var u = params.lo;
    for (var base = 0u; base < params.n_samples; base = base + FOOT_WG) {
        let s = base + lid;
        if (s < params.n_samples) {
            tile[lid] = samples[s];
        }
        workgroupBarrier();
        let m = min(FOOT_WG, params.n_samples - base);
        for (var k = 0u; k < m; k = k + 1u) {
            let e = tile[k].xyz - p;
            let d2 = dot(e, e);
            if (d2 < best) {
                best = d2;
                u = tile[k].w;
            }
        }
        workgroupBarrier();
    }
    if (!in_range) {
        return;
    }

    // Newton on 1/2 |x(u) - p|^2 (Gauss-Newton where the full Hessian is not positive).
    var b = eval_basis(u);
    for (var it = 0u; it < NEWTON_ITERATIONS; it = it + 1u) {
        let c = combine(b);
        let r = c.x - p;
        let g = dot(r, c.d1);
        let s2 = dot(c.d1, c.d1);
        var h = s2 + dot(r, c.d2);
        if (!(h > 1.0e-3 * s2)) {
            h = s2;
        }
        if (!(h > 0.0)) {
            break;
        }
        let du = clamp(-g / h, -params.max_step, params.max_step);
        var un = clamp(u + du, params.lo, params.hi);
        if (params.periodic != 0u) {
            un = normalize_param(u + du);
        }
        let moved = abs(un - u);
        u = un;
        b = eval_basis(u);
        if (moved <= NEWTON_STOP * params.max_step) {
            break;
        }
    }

    let c = combine(b);
    let s2 = dot(c.d1, c.d1);
    let t = c.d1 / sqrt(s2);
    // kd = (p - f) . x'' / |x'|^2 (the module docs of src/fit/mod.rs).
    let kappa_d = dot(p - c.x, c.d2) / s2;
    var keep = 0.0;
    if (params.method == 2u) {
        keep = sdm_weight(kappa_d);
    }
    var tt = 1.0 - keep;
    if (params.method == 0u) {
        tt = 0.0;
    }
    // A = I - (1 - w) t t^T (PDM: I; TDM: w = 0).
    var normal = vec3<f32>(0.0);
    if (params.dim == 2u) {
        normal = vec3<f32>(-t.y, t.x, 0.0) * params.normal_sign;
    }
    var rec: FootRecord;
    let e = c.x - p;
    rec.x = vec4<f32>(c.x, u);
    rec.normal = vec4<f32>(normal, dot(e, e));
    rec.a0 = vec4<f32>(1.0 - tt * t.x * t.x, -tt * t.x * t.y, -tt * t.x * t.z,
                       1.0 - tt * t.y * t.y);
    rec.a1 = vec4<f32>(-tt * t.y * t.z, 1.0 - tt * t.z * t.z, bitcast<f32>(b.first),
                       bitcast<f32>(params.degree + 1u));
    rec.w0 = vec4<f32>(b.v[0], b.v[1], b.v[2], b.v[3]);
    rec.w1 = vec4<f32>(b.v[4], b.v[5], b.v[6], b.v[7]);
    feet[n] = rec;
}
