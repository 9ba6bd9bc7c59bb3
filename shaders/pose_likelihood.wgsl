// The particle filter's likelihood stage: for every particle T = (i)T(j) of every camera pair,
// log p(z_j | z_i, T) through the seven sigma points of p(p | z_i) (Ueda et al. eqs 25-27), read
// as an iterated unscented transform. CPU twin: src/cameras/pose_likelihood.rs
// (`particle_log_likelihood`, `log_likelihoods`), the same f32 arithmetic in the same order;
// tests/gpu_cameras.rs compares the two.
//
// Particle n belongs to pair n / per_pair. Pass 1: camera i's sigma points s_k (weights W_k in w)
// are moved into camera j's frame, p = R^T (s_k - t), and projected; their weighted mean f and
// the regression A of the projection on camera i's measurement (central differences of the +-
// pairs) give the innovation r = z_j - f with covariance P = R_j + A R_i A^T, and camera i's
// measurement corrected by it, u = z_i + R_i A^T P^-1 r. Pass 2: the sigma points re-centred at
// u, r = z_j - f - A (z_i - u), and the value -r^T P^-1 r / 2. A central sigma point behind
// camera j scores BEHIND.

struct Particle {
    q: vec4<f32>,
    t: vec4<f32>,
}

struct PairInput {
    sigma: array<vec4<f32>, 7>,
    zj: vec4<f32>,
    zi: vec4<f32>,
}

struct LikelihoodParams {
    n_particles: u32,
    per_pair: u32,
    inv_sigma_image: f32,
    inv_sigma_depth: f32,
}

const BEHIND: f32 = -1.0e7;
const SIGMA_SPREAD: f32 = 2.0;
const LIKELIHOOD_WG: u32 = 64u;

@group(0) @binding(0) var<storage, read> particles: array<Particle>;
@group(0) @binding(1) var<storage, read> inputs: array<PairInput>;
@group(0) @binding(2) var<storage, read_write> out_ll: array<f32>;
@group(0) @binding(3) var<uniform> params: LikelihoodParams;

// v rotated by the inverse of the unit quaternion q: v + 2w (u x v) + 2 u x (u x v), u = -q.xyz.
fn rotate_inverse(q: vec4<f32>, v: vec3<f32>) -> vec3<f32> {
    let u = -q.xyz;
    let w = q.w;
    let c1 = cross(u, v);
    let c2 = cross(u, c1);
    return vec3<f32>(
        v.x + 2.0 * (w * c1.x + c2.x),
        v.y + 2.0 * (w * c1.y + c2.y),
        v.z + 2.0 * (w * c1.z + c2.z),
    );
}

struct Projected {
    ok: bool,
    mean: vec3<f32>,
    a0: vec3<f32>,
    a1: vec3<f32>,
    a2: vec3<f32>,
}

// p = R^T (s - t) projected as (p.x / z, p.y / z, |p|), z = max(p.z, 0.2 |p|); w = p.z.
fn project_point(p: Particle, s: vec3<f32>) -> vec4<f32> {
    let d = vec3<f32>(s.x - p.t.x, s.y - p.t.y, s.z - p.t.z);
    let q = rotate_inverse(p.q, d);
    let r = sqrt(q.x * q.x + q.y * q.y + q.z * q.z);
    let z = max(q.z, 0.2 * r);
    return vec4<f32>(q.x / z, q.y / z, r, q.z);
}

fn project_sigma(p: Particle, pts: array<vec3<f32>, 7>, w: array<f32, 7>, inv_sigma: vec3<f32>) -> Projected {
    var out: Projected;
    var h: array<vec3<f32>, 7>;
    out.ok = true;
    for (var k = 0u; k < 7u; k = k + 1u) {
        let hk = project_point(p, pts[k]);
        if (k == 0u && hk.w <= 1.0e-6) {
            out.ok = false;
        }
        h[k] = hk.xyz;
    }
    var mean = vec3<f32>(0.0, 0.0, 0.0);
    for (var k = 0u; k < 7u; k = k + 1u) {
        mean.x = mean.x + w[k] * h[k].x;
        mean.y = mean.y + w[k] * h[k].y;
        mean.z = mean.z + w[k] * h[k].z;
    }
    out.mean = mean;
    let f0 = 0.25 * inv_sigma.x;
    let f1 = 0.25 * inv_sigma.y;
    let f2 = 0.25 * inv_sigma.z;
    out.a0 = vec3<f32>((h[1].x - h[2].x) * f0, (h[1].y - h[2].y) * f0, (h[1].z - h[2].z) * f0);
    out.a1 = vec3<f32>((h[3].x - h[4].x) * f1, (h[3].y - h[4].y) * f1, (h[3].z - h[4].z) * f1);
    out.a2 = vec3<f32>((h[5].x - h[6].x) * f2, (h[5].y - h[6].y) * f2, (h[5].z - h[6].z) * f2);
    return out;
}

// P = diag(var) + A diag(var) A^T, upper triangle xx, xy, xz, yy, yz, zz.
struct Sym {
    xx: f32,
    xy: f32,
    xz: f32,
    yy: f32,
    yz: f32,
    zz: f32,
}

fn add_column(p: Sym, v: f32, col: vec3<f32>) -> Sym {
    var o = p;
    o.xx = o.xx + v * col.x * col.x;
    o.xy = o.xy + v * col.x * col.y;
    o.xz = o.xz + v * col.x * col.z;
    o.yy = o.yy + v * col.y * col.y;
    o.yz = o.yz + v * col.y * col.z;
    o.zz = o.zz + v * col.z * col.z;
    return o;
}

fn innovation(pr: Projected, v: vec3<f32>) -> Sym {
    var p = Sym(v.x, 0.0, 0.0, v.y, 0.0, v.z);
    p = add_column(p, v.x, pr.a0);
    p = add_column(p, v.y, pr.a1);
    p = add_column(p, v.z, pr.a2);
    return p;
}

// P^-1 r by cofactors in xyz, r^T P^-1 r in w.
fn solve_sym(p: Sym, r: vec3<f32>) -> vec4<f32> {
    let c00 = p.yy * p.zz - p.yz * p.yz;
    let c01 = p.xz * p.yz - p.xy * p.zz;
    let c02 = p.xy * p.yz - p.xz * p.yy;
    let c11 = p.xx * p.zz - p.xz * p.xz;
    let c12 = p.xy * p.xz - p.xx * p.yz;
    let c22 = p.xx * p.yy - p.xy * p.xy;
    let det = p.xx * c00 + p.xy * c01 + p.xz * c02;
    let inv = 1.0 / det;
    let x = vec3<f32>(
        (c00 * r.x + c01 * r.y + c02 * r.z) * inv,
        (c01 * r.x + c11 * r.y + c12 * r.z) * inv,
        (c02 * r.x + c12 * r.y + c22 * r.z) * inv,
    );
    return vec4<f32>(x, r.x * x.x + r.y * x.y + r.z * x.z);
}

fn back_project(x: f32, y: f32, depth: f32) -> vec3<f32> {
    let d = max(depth, 1.0e-3);
    let f = d / sqrt(x * x + y * y + 1.0);
    return vec3<f32>(x * f, y * f, f);
}

fn particle_log_likelihood(p: Particle, input: PairInput) -> f32 {
    let inv_sigma = vec3<f32>(params.inv_sigma_image, params.inv_sigma_image, params.inv_sigma_depth);
    let sigma = vec3<f32>(1.0 / inv_sigma.x, 1.0 / inv_sigma.y, 1.0 / inv_sigma.z);
    let v = vec3<f32>(sigma.x * sigma.x, sigma.y * sigma.y, sigma.z * sigma.z);
    var pts: array<vec3<f32>, 7>;
    var w: array<f32, 7>;
    for (var k = 0u; k < 7u; k = k + 1u) {
        pts[k] = input.sigma[k].xyz;
        w[k] = input.sigma[k].w;
    }
    let zi = input.zi.xyz;
    let zj = input.zj.xyz;
    // Pass 1.
    let first = project_sigma(p, pts, w, inv_sigma);
    if (!first.ok) {
        return BEHIND;
    }
    let r1 = vec3<f32>(zj.x - first.mean.x, zj.y - first.mean.y, zj.z - first.mean.z);
    let x1 = solve_sym(innovation(first, v), r1);
    var u = vec3<f32>(
        zi.x + v.x * (first.a0.x * x1.x + first.a0.y * x1.y + first.a0.z * x1.z),
        zi.y + v.y * (first.a1.x * x1.x + first.a1.y * x1.y + first.a1.z * x1.z),
        zi.z + v.z * (first.a2.x * x1.x + first.a2.y * x1.y + first.a2.z * x1.z),
    );
    u.z = max(u.z, 0.05);
    // Pass 2.
    let di = SIGMA_SPREAD * sigma.x;
    let dd = SIGMA_SPREAD * sigma.z;
    pts[0] = back_project(u.x, u.y, u.z);
    pts[1] = back_project(u.x + di, u.y, u.z);
    pts[2] = back_project(u.x - di, u.y, u.z);
    pts[3] = back_project(u.x, u.y + di, u.z);
    pts[4] = back_project(u.x, u.y - di, u.z);
    pts[5] = back_project(u.x, u.y, u.z + dd);
    pts[6] = back_project(u.x, u.y, u.z - dd);
    let second = project_sigma(p, pts, w, inv_sigma);
    if (!second.ok) {
        return BEHIND;
    }
    let du = vec3<f32>(zi.x - u.x, zi.y - u.y, zi.z - u.z);
    let r2 = vec3<f32>(
        zj.x - second.mean.x - (second.a0.x * du.x + second.a1.x * du.y + second.a2.x * du.z),
        zj.y - second.mean.y - (second.a0.y * du.x + second.a1.y * du.y + second.a2.y * du.z),
        zj.z - second.mean.z - (second.a0.z * du.x + second.a1.z * du.y + second.a2.z * du.z),
    );
    let x2 = solve_sym(innovation(second, v), r2);
    return -0.5 * x2.w;
}

@compute @workgroup_size(LIKELIHOOD_WG)
fn log_likelihoods(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n = gid.x;
    if (n >= params.n_particles) {
        return;
    }
    let pair = n / max(params.per_pair, 1u);
    out_ll[n] = particle_log_likelihood(particles[n], inputs[pair]);
}
