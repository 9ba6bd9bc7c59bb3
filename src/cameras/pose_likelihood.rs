//! The particle filter's likelihood stage, CPU twin of `shaders/pose_likelihood.wgsl`: for
//! every particle `T = ⁱT_j` of every camera pair, `log p(ζ_j | ζ_i, T)` through the seven sigma
//! points of `p(ⁱp | ζ_i)` (Ueda et al. eqs 25-27), combined as an iterated unscented transform.
//!
//! **Pass 1.** Each sigma point `s_k` (camera i's frame, weight `W_k`: the measurement 1/4, ±x,
//! ±y, ±depth by two standard deviations 1/8 each) is moved into camera j's frame,
//! `p = Rᵀ (s_k − t)`, and projected to `h_k = (p_x/p_z, p_y/p_z, |p|)`. Their weighted mean
//! `f = Σ W_k h_k` is the predicted measurement, and the ± pairs give the statistical linear
//! regression of the prediction on camera i's measurement, `A = [(h₊ − h₋)/(4σ)]` per axis (what
//! `Σ W_k (h_k − f)(u_k − ζ_i)ᵀ R_i⁻¹` is for these points, `u_k` their measurement-space
//! coordinates). The innovation `r = ζ_j − f` has
//! covariance `P = R_j + A R_i Aᵀ` (both cameras' noise), and camera i's measurement corrected by
//! camera j's is `u = ζ_i + R_i Aᵀ P⁻¹ r`.
//! **Pass 2.** The seven points are re-centred at `u` (same offsets, same weights), and the
//! particle's value is `−½ rᵀ P⁻¹ r` with `r = ζ_j − f − A (ζ_i − u)` and `P`, `f`, `A` of the new
//! points: the object's two measurements explained by one position, linearised where the pair's
//! measurements put it rather than where camera i alone does.
//!
//! **Why not the mixture `ln Σ_k W_k N(ζ_j; h_k, R_j)`** (each sigma point scored under camera j's
//! noise alone, the literal quadrature of `∫ p(ζ_j | p) p(p | ζ_i) dp`, which this stage computed
//! before): where camera i's uncertainty seen from camera j is wider than camera j's own (its
//! 1 m depth error against camera j's 0.15 m lateral one at σ_depth 1.0, σ_image 0.05) the seven
//! narrow bumps leave gaps, and the cumulative mixture's maximum lies far from the truth: from
//! the truth, a local search over 900 steps ends 1.9-2.6 m and 18-36° away at (1.0, 0.05),
//! 0.4-1.8 m at (0.2, 0.2), 0.1-0.26 m at (0.4, 0.1) (seed 1, `examples/cameras_diag.rs`), so
//! the filter settled where its likelihood told it. **Why no `−½ ln det P`**: `P` depends on `T`
//! (how camera i's uncertainty projects into camera j), and with it the same search drifts
//! 0.3-1.3 m at (1.0, 0.05): under the flat prior on the object's position that a single pair
//! implies, the normalisation favours poses that align the two cameras' uncertainty ellipsoids.
//! Without it the value is the pair's profile (the object's position optimised away, as in
//! [`super::ml`]), whose maximum lies 84-176 mm from the truth there against 23-103 mm for the
//! exact profile. The constant `−½ ln det` of the noise is left out as before: resampling does
//! not see a constant shared by a pair's particles.
//!
//! A sigma point far off camera j's axis is projected with `p_z` raised to `0.2 |p|` (so that it
//! lands finitely, far outside the image); a particle whose central sigma point lies behind
//! camera j (`p_z ≤ 10⁻⁶`) scores [`BEHIND`]. The arithmetic is f32 in the order the shader does
//! it; `tests/gpu_cameras.rs` holds the two side by side.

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
/// (`xyz` in camera i's frame, `w` the point's weight), camera j's measurement
/// (`x, y, depth, 0`). Shared with the shader (`PairInput`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PairInput {
    /// Sigma points with their log-weights.
    pub sigma: [[f32; 4]; 7],
    /// Camera j's measurement.
    pub zj: [f32; 4],
    /// Camera i's measurement (`x, y, depth, 0`), the centre of the sigma points.
    pub zi: [f32; 4],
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

/// The score of a particle that puts the object behind camera j: far below any other (it is as
/// good as dead), finite so that sums stay finite.
pub const BEHIND: f32 = -1.0e7;

/// [`super::sensor::SIGMA_SPREAD`] in f32 (the shader's `SIGMA_SPREAD`).
pub const SIGMA_SPREAD_F32: f32 = 2.0;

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

/// The sigma points projected into camera j: their weighted mean and the regression of the
/// projection on camera i's measurement (columns x, y, depth: central differences of the ±
/// pairs over `4σ`, the statistical linear regression of the seven points).
struct Projected {
    mean: [f32; 3],
    a: [[f32; 3]; 3],
}

/// `p = Rᵀ (s − t)` projected as `(p_x/z, p_y/z, |p|)` with `z = max(p_z, 0.2 |p|)`, so that a
/// sigma point far off camera j's axis (or behind it) projects finitely, far outside the image.
#[inline]
fn project_point(p: &Particle, s: [f32; 3]) -> ([f32; 3], f32) {
    let d = [s[0] - p.t[0], s[1] - p.t[1], s[2] - p.t[2]];
    let q = rotate_inverse(p.q, d);
    let r = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
    let z = q[2].max(0.2 * r);
    ([q[0] / z, q[1] / z, r], q[2])
}

/// The seven sigma points' statistics in camera j; `None` when the central one lies behind it.
#[inline]
fn project_sigma(
    p: &Particle,
    pts: &[[f32; 3]; 7],
    w: &[f32; 7],
    inv_sigma: [f32; 3],
) -> Option<Projected> {
    let mut h = [[0.0f32; 3]; 7];
    for k in 0..7 {
        let (hk, z) = project_point(p, pts[k]);
        if k == 0 && z <= 1.0e-6 {
            return None;
        }
        h[k] = hk;
    }
    let mut mean = [0.0f32; 3];
    for k in 0..7 {
        for c in 0..3 {
            mean[c] += w[k] * h[k][c];
        }
    }
    let mut a = [[0.0f32; 3]; 3];
    for c in 0..3 {
        let f = 0.25 * inv_sigma[c];
        for r in 0..3 {
            a[c][r] = (h[2 * c + 1][r] - h[2 * c + 2][r]) * f;
        }
    }
    Some(Projected { mean, a })
}

/// `P = diag(var) + A diag(var) Aᵀ` (camera j's noise and camera i's carried through the
/// regression), upper triangle `xx, xy, xz, yy, yz, zz`.
#[inline]
fn innovation(a: &[[f32; 3]; 3], var: [f32; 3]) -> [f32; 6] {
    let mut p = [var[0], 0.0, 0.0, var[1], 0.0, var[2]];
    for c in 0..3 {
        let v = var[c];
        let col = a[c];
        p[0] += v * col[0] * col[0];
        p[1] += v * col[0] * col[1];
        p[2] += v * col[0] * col[2];
        p[3] += v * col[1] * col[1];
        p[4] += v * col[1] * col[2];
        p[5] += v * col[2] * col[2];
    }
    p
}

/// `P⁻¹ r` for the symmetric `P` (upper triangle `xx, xy, xz, yy, yz, zz`) by cofactors, and
/// `rᵀ P⁻¹ r`.
#[inline]
fn solve_sym(p: [f32; 6], r: [f32; 3]) -> ([f32; 3], f32) {
    let c00 = p[3] * p[5] - p[4] * p[4];
    let c01 = p[2] * p[4] - p[1] * p[5];
    let c02 = p[1] * p[4] - p[2] * p[3];
    let c11 = p[0] * p[5] - p[2] * p[2];
    let c12 = p[1] * p[2] - p[0] * p[4];
    let c22 = p[0] * p[3] - p[1] * p[1];
    let det = p[0] * c00 + p[1] * c01 + p[2] * c02;
    let inv = 1.0 / det;
    let x = [
        (c00 * r[0] + c01 * r[1] + c02 * r[2]) * inv,
        (c01 * r[0] + c11 * r[1] + c12 * r[2]) * inv,
        (c02 * r[0] + c12 * r[1] + c22 * r[2]) * inv,
    ];
    (x, r[0] * x[0] + r[1] * x[1] + r[2] * x[2])
}

/// The back-projection of `(x, y, depth)` (the depth kept above 1 mm), as
/// [`super::sensor::back_project`] in f32.
#[inline]
fn back_project32(x: f32, y: f32, depth: f32) -> [f32; 3] {
    let d = depth.max(1.0e-3);
    let f = d / (x * x + y * y + 1.0).sqrt();
    [x * f, y * f, f]
}

/// The log-likelihood of one particle for one pair input (the shader's `particle_log_likelihood`;
/// the two passes of the module docs).
#[inline]
pub fn particle_log_likelihood(p: &Particle, input: &PairInput, params: &LikelihoodParams) -> f32 {
    let inv_sigma = [
        params.inv_sigma_image,
        params.inv_sigma_image,
        params.inv_sigma_depth,
    ];
    let sigma = [1.0 / inv_sigma[0], 1.0 / inv_sigma[1], 1.0 / inv_sigma[2]];
    let var = [
        sigma[0] * sigma[0],
        sigma[1] * sigma[1],
        sigma[2] * sigma[2],
    ];
    let mut w = [0.0f32; 7];
    let mut pts = [[0.0f32; 3]; 7];
    for k in 0..7 {
        let s = input.sigma[k];
        pts[k] = [s[0], s[1], s[2]];
        w[k] = s[3];
    }
    let zi = [input.zi[0], input.zi[1], input.zi[2]];
    let zj = [input.zj[0], input.zj[1], input.zj[2]];
    // Pass 1: camera i's sigma points about its measurement.
    let Some(first) = project_sigma(p, &pts, &w, inv_sigma) else {
        return BEHIND;
    };
    let r1 = [
        zj[0] - first.mean[0],
        zj[1] - first.mean[1],
        zj[2] - first.mean[2],
    ];
    let p1 = innovation(&first.a, var);
    let (x1, _) = solve_sym(p1, r1);
    // Camera i's measurement corrected by camera j's: u = ζ_i + R_i Aᵀ P⁻¹ r.
    let mut u = [0.0f32; 3];
    for c in 0..3 {
        let a = first.a[c];
        u[c] = zi[c] + var[c] * (a[0] * x1[0] + a[1] * x1[1] + a[2] * x1[2]);
    }
    u[2] = u[2].max(0.05);
    // Pass 2: the sigma points re-centred at u, with camera i's spread.
    let di = SIGMA_SPREAD_F32 * sigma[0];
    let dd = SIGMA_SPREAD_F32 * sigma[2];
    let offsets = [
        [0.0, 0.0, 0.0],
        [di, 0.0, 0.0],
        [-di, 0.0, 0.0],
        [0.0, di, 0.0],
        [0.0, -di, 0.0],
        [0.0, 0.0, dd],
        [0.0, 0.0, -dd],
    ];
    for k in 0..7 {
        let o = offsets[k];
        pts[k] = back_project32(u[0] + o[0], u[1] + o[1], u[2] + o[2]);
    }
    let Some(second) = project_sigma(p, &pts, &w, inv_sigma) else {
        return BEHIND;
    };
    let du = [zi[0] - u[0], zi[1] - u[1], zi[2] - u[2]];
    let mut r2 = [0.0f32; 3];
    for r in 0..3 {
        r2[r] = zj[r]
            - second.mean[r]
            - (second.a[0][r] * du[0] + second.a[1][r] * du[1] + second.a[2][r] * du[2]);
    }
    let p2 = innovation(&second.a, var);
    let (_, m2) = solve_sym(p2, r2);
    -0.5 * m2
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
    use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

    /// The two passes in f64 (the module docs), with nalgebra's inverse.
    fn reference(t: &Isometry3<f64>, zi: &Measurement, zj: &Measurement, noise: &Noise) -> f64 {
        let inv = t.inverse();
        let var = Vector3::new(
            noise.sigma_image.powi(2),
            noise.sigma_image.powi(2),
            noise.sigma_depth.powi(2),
        );
        let r_noise = Matrix3::from_diagonal(&var);
        let sd = [noise.sigma_image, noise.sigma_image, noise.sigma_depth];
        let stats = |u: &Measurement| {
            let h: Vec<Vector3<f64>> = sigma_points(u, noise)
                .iter()
                .map(|s| {
                    let m = project(&(inv * Point3::from(*s)).coords).unwrap();
                    Vector3::new(m.x, m.y, m.depth)
                })
                .collect();
            let f: Vector3<f64> = h.iter().zip(SIGMA_WEIGHTS).map(|(h, w)| h * w).sum();
            let a = Matrix3::from_columns(&[
                (h[1] - h[2]) / (4.0 * sd[0]),
                (h[3] - h[4]) / (4.0 * sd[1]),
                (h[5] - h[6]) / (4.0 * sd[2]),
            ]);
            (f, a)
        };
        let zi_v = Vector3::new(zi.x, zi.y, zi.depth);
        let zj_v = Vector3::new(zj.x, zj.y, zj.depth);
        let (f, a) = stats(zi);
        let p = r_noise + a * r_noise * a.transpose();
        let u = zi_v + r_noise * a.transpose() * p.try_inverse().unwrap() * (zj_v - f);
        let u = Measurement {
            x: u.x,
            y: u.y,
            depth: u.z.max(0.05),
        };
        let (f, a) = stats(&u);
        let p = r_noise + a * r_noise * a.transpose();
        let r = zj_v - f - a * (zi_v - Vector3::new(u.x, u.y, u.depth));
        -0.5 * (r.transpose() * p.try_inverse().unwrap() * r)[0]
    }

    #[test]
    fn the_f32_stage_equals_an_f64_evaluation_of_the_sigma_point_likelihood() {
        // Camera j 2 m to the side of camera i, turned towards it.
        let i_t_j = Isometry3::new(Vector3::new(2.0, 0.1, 0.3), Vector3::new(0.05, -0.6, 0.02));
        let object_i = Point3::new(0.4, -0.2, 3.0);
        let zi = project(&object_i.coords).unwrap();
        let zj_true = project(&(i_t_j.inverse() * object_i).coords).unwrap();
        for noise in [
            Noise {
                sigma_image: 0.05,
                sigma_depth: 0.2,
            },
            Noise {
                sigma_image: 0.005,
                sigma_depth: 0.02,
            },
            Noise {
                sigma_image: 0.1,
                sigma_depth: 0.5,
            },
        ] {
            let zj = Measurement {
                x: zj_true.x + 0.6 * noise.sigma_image,
                y: zj_true.y - 0.4 * noise.sigma_image,
                depth: zj_true.depth + 0.5 * noise.sigma_depth,
            };
            // The stage's input as the filter builds it.
            let input = crate::cameras::filter::pair_input(&zi, &zj, &noise);
            let params = LikelihoodParams {
                n_particles: 1,
                per_pair: 1,
                inv_sigma_image: (1.0 / noise.sigma_image) as f32,
                inv_sigma_depth: (1.0 / noise.sigma_depth) as f32,
            };
            for motion in [
                Isometry3::identity(),
                Isometry3::new(Vector3::new(0.02, 0.0, -0.01), Vector3::new(0.0, 0.01, 0.0)),
                Isometry3::new(Vector3::new(0.1, 0.0, -0.05), Vector3::new(0.0, 0.1, 0.0)),
            ] {
                let t = motion * i_t_j;
                let got = particle_log_likelihood(&particle(&t), &input, &params) as f64;
                let want = reference(&t, &zi, &zj, &noise);
                assert!(
                    (got - want).abs() < 1e-3 * (1.0 + want.abs()),
                    "{got} vs {want}"
                );
            }
            // The true pose scores better than one 0.3 m off (where that is beyond the noise).
            if noise.sigma_depth > 0.3 {
                continue;
            }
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

    #[test]
    fn the_value_is_the_pairs_profile_to_first_order() {
        // With small noise the stage is −½ of the minimum over the object's position of both
        // cameras' whitened errors (the profile), here computed by Gauss-Newton in f64.
        let noise = Noise {
            sigma_image: 0.002,
            sigma_depth: 0.01,
        };
        let i_t_j = Isometry3::new(Vector3::new(1.5, -0.2, 0.4), Vector3::new(0.1, -0.7, 0.05));
        let object_i = Point3::new(-0.3, 0.2, 2.5);
        let zi0 = project(&object_i.coords).unwrap();
        let zj0 = project(&(i_t_j.inverse() * object_i).coords).unwrap();
        let zi = Measurement {
            x: zi0.x + 1.5 * noise.sigma_image,
            y: zi0.y,
            depth: zi0.depth - noise.sigma_depth,
        };
        let zj = Measurement {
            x: zj0.x - noise.sigma_image,
            y: zj0.y + 2.0 * noise.sigma_image,
            depth: zj0.depth + 1.5 * noise.sigma_depth,
        };
        let w = Vector3::new(
            noise.sigma_image.powi(-2),
            noise.sigma_image.powi(-2),
            noise.sigma_depth.powi(-2),
        );
        let wm = Matrix3::from_diagonal(&w);
        let inv = i_t_j.inverse();
        let rinv = inv.rotation.to_rotation_matrix().into_inner();
        let (zi_v, zj_v) = (
            Vector3::new(zi.x, zi.y, zi.depth),
            Vector3::new(zj.x, zj.y, zj.depth),
        );
        let mut p = crate::cameras::sensor::back_project(&zi);
        let mut cost = 0.0;
        for _ in 0..10 {
            let pj = (inv * Point3::from(p)).coords;
            let (mi, mj) = (project(&p).unwrap(), project(&pj).unwrap());
            let ei = zi_v - Vector3::new(mi.x, mi.y, mi.depth);
            let ej = zj_v - Vector3::new(mj.x, mj.y, mj.depth);
            cost = (ei.transpose() * wm * ei)[0] + (ej.transpose() * wm * ej)[0];
            let ji = crate::cameras::sensor::project_jacobian(&p);
            let jj = crate::cameras::sensor::project_jacobian(&pj) * rinv;
            let h = ji.transpose() * wm * ji + jj.transpose() * wm * jj;
            p += h.try_inverse().unwrap() * (ji.transpose() * wm * ei + jj.transpose() * wm * ej);
        }
        let want = -0.5 * cost;
        let params = LikelihoodParams {
            n_particles: 1,
            per_pair: 1,
            inv_sigma_image: (1.0 / noise.sigma_image) as f32,
            inv_sigma_depth: (1.0 / noise.sigma_depth) as f32,
        };
        let input = crate::cameras::filter::pair_input(&zi, &zj, &noise);
        let got = particle_log_likelihood(&particle(&i_t_j), &input, &params) as f64;
        let f64_stage = reference(&i_t_j, &zi, &zj, &noise);
        assert!(
            (f64_stage - want).abs() < 0.02 * want.abs(),
            "{f64_stage} vs {want}"
        );
        assert!((got - want).abs() < 0.05 * want.abs(), "{got} vs {want}");
    }
}
