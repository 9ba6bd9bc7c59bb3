//! Built-in test surfaces with exact normals and principal curvatures: the model of
//! `d2reg demo` and of the tests that must not depend on estimation.

use glam::{DVec3, Vec3};
use nalgebra::{Isometry3, Point3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::cloud::{Curvature, PointCloud};

/// The height field `z = h(x, y)` of the demo surface and its derivatives
/// `(h, hx, hy, hxx, hxy, hyy)`: two waves and a bump, curved in every direction.
fn height(x: f64, y: f64) -> [f64; 6] {
    let (a, b) = (2.5, 1.7);
    let s = 0.15;
    let (sx, cx, sy, cy) = ((a * x).sin(), (a * x).cos(), (b * y).sin(), (b * y).cos());
    let w = s * sx * cy;
    let (dx, dy) = (x - 0.3, y + 0.2);
    let g = 0.1 * (-(dx * dx + dy * dy) / 0.1).exp();
    [
        w + g,
        s * a * cx * cy - g * 2.0 * dx / 0.1,
        -s * b * sx * sy - g * 2.0 * dy / 0.1,
        -s * a * a * sx * cy + g * ((2.0 * dx / 0.1).powi(2) - 2.0 / 0.1),
        -s * a * b * cx * sy + g * (2.0 * dx / 0.1) * (2.0 * dy / 0.1),
        -s * b * b * sx * cy + g * ((2.0 * dy / 0.1).powi(2) - 2.0 / 0.1),
    ]
}

/// A point of the demo surface with its exact unit normal (upward) and curvature frame.
pub fn surface_point(x: f64, y: f64) -> (DVec3, DVec3, Curvature) {
    let [h, hx, hy, hxx, hxy, hyy] = height(x, y);
    let w = (1.0 + hx * hx + hy * hy).sqrt();
    let n = DVec3::new(-hx, -hy, 1.0) / w;
    // Shape operator S = I⁻¹ II in the (x, y) parameters; its eigenvalues are the principal
    // curvatures, positive where the surface bends toward +n.
    let i = nalgebra::Matrix2::new(1.0 + hx * hx, hx * hy, hx * hy, 1.0 + hy * hy);
    let ii = nalgebra::Matrix2::new(hxx, hxy, hxy, hyy) / w;
    // S is self-adjoint in the metric I: solve the symmetric problem L⁻¹ II L⁻ᵀ (I = L Lᵀ).
    let l = i
        .cholesky()
        .map(|c| c.l())
        .unwrap_or_else(nalgebra::Matrix2::identity);
    let linv = l.try_inverse().unwrap_or_else(nalgebra::Matrix2::identity);
    let eig = (linv * ii * linv.transpose()).symmetric_eigen();
    let (k1i, k2i) = if eig.eigenvalues[0] >= eig.eigenvalues[1] {
        (0, 1)
    } else {
        (1, 0)
    };
    let dir = |k: usize| {
        let uv = linv.transpose() * eig.eigenvectors.column(k);
        (DVec3::new(1.0, 0.0, hx) * uv[0] + DVec3::new(0.0, 1.0, hy) * uv[1]).normalize()
    };
    let e1 = dir(k1i);
    let e2 = n.cross(e1);
    let c = Curvature {
        k1: eig.eigenvalues[k1i] as f32,
        k2: eig.eigenvalues[k2i] as f32,
        e1: e1.as_vec3().to_array(),
        e2: e2.as_vec3().to_array(),
    };
    (DVec3::new(x, y, h), n, c)
}

/// The demo model: `n × n` samples of the surface over `[-1, 1]²` with exact normals and
/// curvatures (`n` below 2 counts as 2).
pub fn model(n: usize) -> PointCloud {
    let n = n.max(2);
    let mut pts = Vec::with_capacity(n * n);
    let mut normals = Vec::with_capacity(n * n);
    let mut curv = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            let x = -1.0 + 2.0 * i as f64 / (n - 1) as f64;
            let y = -1.0 + 2.0 * j as f64 / (n - 1) as f64;
            let (p, nn, c) = surface_point(x, y);
            pts.push(p.as_vec3());
            normals.push(nn.as_vec3());
            curv.push(c);
        }
    }
    let mut cloud = PointCloud::new(DVec3::ZERO, pts).unwrap_or_default();
    // Lengths match by construction.
    let _ = cloud.set_normals(Some(normals));
    let _ = cloud.set_curvatures(Some(curv));
    cloud
}

/// A partial, noisy scan of the surface: `count` random samples over `x ∈ [x_min, 1]`, Gaussian
/// noise of standard deviation `noise` along the normal, then moved by `motion` (so that
/// `T_target_source = motion⁻¹`). `x_min` is clamped to `[-1, 0.99]`; a non-finite `noise`
/// or `motion` gives an empty cloud.
pub fn scan(
    count: usize,
    x_min: f64,
    noise: f64,
    motion: &Isometry3<f64>,
    seed: u64,
) -> PointCloud {
    let x_min = if x_min.is_nan() {
        -1.0
    } else {
        x_min.clamp(-1.0, 0.99)
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pts: Vec<Vec3> = (0..count)
        .map(|_| {
            let x = rng.random_range(x_min..1.0);
            let y = rng.random_range(-1.0..1.0);
            let (p, n, _) = surface_point(x, y);
            // Box–Muller for a Gaussian along the normal.
            let (u1, u2): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
            let g = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            let q = p + n * (g * noise);
            let m = motion * Point3::new(q.x, q.y, q.z);
            Vec3::new(m.x as f32, m.y as f32, m.z as f32)
        })
        .collect();
    PointCloud::new(DVec3::ZERO, pts).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curvature_frames_match_finite_differences_of_the_normal() {
        // Along a principal direction e, the normal turns as dn/ds = -κ e (Rodrigues).
        for &(x, y) in &[(0.1, 0.2), (-0.5, 0.7), (0.3, -0.2), (0.8, -0.9)] {
            let (p, n, c) = surface_point(x, y);
            for (k, e) in [(c.k1, c.e1), (c.k2, c.e2)] {
                let e = Vec3::from(e).as_dvec3();
                // Step along e projected to the (x, y) parameters.
                let h = 1e-5;
                let (p2, n2, _) = surface_point(x + h * e.x, y + h * e.y);
                let ds = (p2 - p).length();
                let dn = (n2 - n) / ds;
                let expect = -e * k as f64;
                assert!(
                    (dn - expect).length() < 1e-3 * (1.0 + k.abs() as f64),
                    "at ({x},{y}) κ={k}: {dn:?} vs {expect:?}"
                );
            }
            assert!(c.k1 >= c.k2);
            assert!(Vec3::from(c.e1).dot(n.as_vec3()).abs() < 1e-5);
        }
    }
}
