//! The particle filter's likelihood stage, CPU twin of `shaders/pose_likelihood.wgsl`: for
//! every particle `T = ⁱT_j` of every camera pair, `log p(ζ_j | ζ_i, T)` through the seven sigma
//! points of `p(ⁱp | ζ_i)` (Ueda et al. eqs 25-27).
//!
//! Each sigma point `s_k` (camera i's frame, weight `W_k`) is moved into camera j's frame,
//! `p = Rᵀ (s_k − t)`, projected, and scored against camera j's measurement under the noise
//! model: `l_k = ln W_k − ½ (e_x² + e_y² + e_r²)` with whitened errors
//! `e_x = (p_x/p_z − x_j)/σ_image`, `e_y` likewise, `e_r = (|p| − depth_j)/σ_depth`. The particle's
//! log-likelihood is `ln Σ_k exp(l_k)`, up to a constant shared by every particle of the pair (the
//! Gaussians' normalisation), which resampling does not see. A sigma point behind camera j
//! (`p_z ≤ 10⁻⁶`) scores [`BEHIND`]. The arithmetic is f32 in the order the shader does it;
//! `tests/gpu_parity.rs` holds the two side by side.

use rayon::prelude::*;

/// A particle: the pose `ⁱT_j` as a unit quaternion `(x, y, z, w)` and a translation (`t[3]`
/// unused). Shared with `shaders/pose_likelihood.wgsl` (`Particle`; `tests/gpu_layout.rs`
/// checks the layout).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Particle {
    /// Rotation, unit quaternion `(x, y, z, w)`.
    pub q: [f32; 4],
    /// Translation `(x, y, z, 0)`.
    pub t: [f32; 4],
}

/// What the likelihood of one pair's particles needs at one step: camera i's seven sigma points
/// (`xyz` in camera i's frame, `w` = the log of the point's weight) and camera j's measurement
/// (`x, y, depth, 0`). Shared with the shader (`PairInput`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PairInput {
    /// Sigma points with their log-weights.
    pub sigma: [[f32; 4]; 7],
    /// Camera j's measurement.
    pub zj: [f32; 4],
}

/// Uniform parameters of the stage (`LikelihoodParams` in the shader).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LikelihoodParams {
    /// Particles in the buffer (all pairs).
    pub n_particles: u32,
    /// Particles per pair: particle `n` belongs to pair `n / per_pair`.
    pub per_pair: u32,
    /// `1 / σ_image`.
    pub inv_sigma_image: f32,
    /// `1 / σ_depth`.
    pub inv_sigma_depth: f32,
}

/// The score of a sigma point behind camera j: far below any in front (a particle whose every
/// sigma point lies behind the camera is as good as dead), finite so that sums stay finite.
pub const BEHIND: f32 = -1.0e7;

/// `v` rotated by the inverse of the unit quaternion `q`: `v + 2w (u × v) + 2 u × (u × v)` with
/// `u = −q.xyz`, the same sequence as `rotate_inverse` in the shader.
#[inline]
pub fn rotate_inverse(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let u = [-q[0], -q[1], -q[2]];
    let w = q[3];
    let c1 = cross(u, v);
    let c2 = cross(u, c1);
    [
        v[0] + 2.0 * (w * c1[0] + c2[0]),
        v[1] + 2.0 * (w * c1[1] + c2[1]),
        v[2] + 2.0 * (w * c1[2] + c2[2]),
    ]
}

#[inline]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// The log-likelihood of one particle for one pair input (the shader's `particle_log_likelihood`).
#[inline]
pub fn particle_log_likelihood(p: &Particle, input: &PairInput, params: &LikelihoodParams) -> f32 {
    let mut l = [0.0f32; 7];
    let mut best = f32::NEG_INFINITY;
    for k in 0..7 {
        let s = input.sigma[k];
        let d = [s[0] - p.t[0], s[1] - p.t[1], s[2] - p.t[2]];
        let q = rotate_inverse(p.q, d);
        let lk = if q[2] > 1.0e-6 {
            let ex = (q[0] / q[2] - input.zj[0]) * params.inv_sigma_image;
            let ey = (q[1] / q[2] - input.zj[1]) * params.inv_sigma_image;
            let r = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
            let er = (r - input.zj[2]) * params.inv_sigma_depth;
            s[3] - 0.5 * (ex * ex + ey * ey + er * er)
        } else {
            BEHIND
        };
        l[k] = lk;
        best = best.max(lk);
    }
    let mut sum = 0.0f32;
    for lk in l {
        sum += (lk - best).exp();
    }
    best + sum.ln()
}

/// The stage: `log p(ζ_j | ζ_i, T)` of every particle, particle `n` scored against
/// `inputs[n / per_pair]` (the shader's `log_likelihoods` entry point), in parallel.
pub fn log_likelihoods(
    particles: &[Particle],
    inputs: &[PairInput],
    params: &LikelihoodParams,
) -> Vec<f32> {
    let per = params.per_pair.max(1) as usize;
    particles
        .par_iter()
        .with_min_len(256)
        .enumerate()
        .map(|(n, p)| particle_log_likelihood(p, &inputs[n / per], params))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cameras::filter::to_particle as particle;
    use crate::cameras::sensor::{project, sigma_points, Measurement, Noise, SIGMA_WEIGHTS};
    use nalgebra::{Isometry3, Point3, Vector3};

    #[test]
    fn the_f32_stage_equals_an_f64_evaluation_of_the_sigma_point_likelihood() {
        let noise = Noise {
            sigma_image: 0.05,
            sigma_depth: 0.2,
        };
        // Camera j 2 m to the side of camera i, turned towards it.
        let i_t_j = Isometry3::new(Vector3::new(2.0, 0.1, 0.3), Vector3::new(0.05, -0.6, 0.02));
        let object_i = Point3::new(0.4, -0.2, 3.0);
        let zi = project(&object_i.coords).unwrap();
        let zj_true = project(&(i_t_j.inverse() * object_i).coords).unwrap();
        let zj = Measurement {
            x: zj_true.x + 0.03,
            y: zj_true.y - 0.02,
            depth: zj_true.depth + 0.1,
        };
        let sig = sigma_points(&zi, &noise);
        // The stage's input as the filter builds it; the f64 reference below uses `sig` itself.
        let input = crate::cameras::filter::pair_input(&zi, &zj, &noise);
        let params = LikelihoodParams {
            n_particles: 1,
            per_pair: 1,
            inv_sigma_image: (1.0 / noise.sigma_image) as f32,
            inv_sigma_depth: (1.0 / noise.sigma_depth) as f32,
        };
        for motion in [
            Isometry3::identity(),
            Isometry3::new(Vector3::new(0.1, 0.0, -0.05), Vector3::new(0.0, 0.1, 0.0)),
        ] {
            let t = motion * i_t_j;
            let got = particle_log_likelihood(&particle(&t), &input, &params) as f64;
            let mut want = 0.0;
            for k in 0..7 {
                let p = t.inverse() * Point3::from(sig[k]);
                let m = project(&p.coords).unwrap();
                let e = ((m.x - zj.x) / noise.sigma_image).powi(2)
                    + ((m.y - zj.y) / noise.sigma_image).powi(2)
                    + ((m.depth - zj.depth) / noise.sigma_depth).powi(2);
                want += SIGMA_WEIGHTS[k] * (-0.5 * e).exp();
            }
            let want = want.ln();
            assert!(
                (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                "{got} vs {want}"
            );
        }
        // The true pose scores better than a wrong one.
        let good = particle_log_likelihood(&particle(&i_t_j), &input, &params);
        let wrong = Isometry3::new(Vector3::new(0.3, 0.0, 0.0), Vector3::zeros()) * i_t_j;
        let bad = particle_log_likelihood(&particle(&wrong), &input, &params);
        assert!(good > bad + 1.0, "{good} vs {bad}");
        // A pose that puts the object behind camera j scores BEHIND.
        let behind = Isometry3::new(
            Vector3::zeros(),
            Vector3::new(0.0, std::f64::consts::PI, 0.0),
        ) * i_t_j;
        let b = particle_log_likelihood(&particle(&behind), &input, &params);
        assert!(b < BEHIND * 0.5, "{b}");
    }
}
