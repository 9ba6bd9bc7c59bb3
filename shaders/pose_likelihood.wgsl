// The particle filter's likelihood stage: for every particle T = (i)T(j) of every camera pair,
// log p(z_j | z_i, T) through the seven sigma points of p(p | z_i) (Ueda et al. eqs 25-27).
// CPU twin: src/cameras/pose_likelihood.rs (`particle_log_likelihood`, `log_likelihoods`), the
// same f32 arithmetic in the same order; tests/gpu_parity.rs compares the two.
//
// Particle n belongs to pair n / per_pair. Each sigma point s_k (camera i's frame, log-weight
// in w) is moved into camera j's frame, p = R^T (s_k - t), projected and scored against camera
// j's measurement: l_k = ln W_k - (e_x^2 + e_y^2 + e_r^2) / 2; the particle's value is
// ln sum_k exp(l_k), computed as max + ln sum exp(l_k - max). A sigma point behind camera j
// scores BEHIND.

struct Particle {
    q: vec4<f32>,
    t: vec4<f32>,
}

struct PairInput {
    sigma: array<vec4<f32>, 7>,
    zj: vec4<f32>,
}

struct LikelihoodParams {
    n_particles: u32,
    per_pair: u32,
    inv_sigma_image: f32,
    inv_sigma_depth: f32,
}

const BEHIND: f32 = -1.0e7;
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

fn particle_log_likelihood(p: Particle, input: PairInput) -> f32 {
    var l: array<f32, 7>;
    var best = -3.4e38;
    for (var k = 0u; k < 7u; k = k + 1u) {
        let s = input.sigma[k];
        let d = vec3<f32>(s.x - p.t.x, s.y - p.t.y, s.z - p.t.z);
        let q = rotate_inverse(p.q, d);
        var lk = BEHIND;
        if (q.z > 1.0e-6) {
            let ex = (q.x / q.z - input.zj.x) * params.inv_sigma_image;
            let ey = (q.y / q.z - input.zj.y) * params.inv_sigma_image;
            let r = sqrt(q.x * q.x + q.y * q.y + q.z * q.z);
            let er = (r - input.zj.z) * params.inv_sigma_depth;
            lk = s.w - 0.5 * (ex * ex + ey * ey + er * er);
        }
        l[k] = lk;
        best = max(best, lk);
    }
    var sum = 0.0;
    for (var k = 0u; k < 7u; k = k + 1u) {
        sum = sum + exp(l[k] - best);
    }
    return best + log(sum);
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
