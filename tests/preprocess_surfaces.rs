//! Normals and principal curvatures on analytic surfaces sampled with a seeded RNG: the true
//! values are known in closed form, so the tolerances below test the estimator, not itself.

use d2reg::preprocess::{
    estimate_curvatures, estimate_normals, estimate_normals_and_curvatures, point_spacing,
    CurvatureOptions, Neighborhood, NormalOptions, Orientation,
};
use d2reg::{Curvature, Error, PointCloud};
use glam::{DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller: keeps the test independent of rand_distr.
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn unit(rng: &mut ChaCha8Rng) -> DVec3 {
    loop {
        let v = DVec3::new(gauss(rng), gauss(rng), gauss(rng));
        if v.length() > 1e-6 {
            return v.normalize();
        }
    }
}

/// `n` points on a sphere of radius `r` about `c`, radial Gaussian noise of std `sigma`.
fn sphere(n: usize, r: f64, c: DVec3, sigma: f64, seed: u64) -> PointCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pts: Vec<[f64; 3]> = (0..n)
        .map(|_| (c + unit(&mut rng) * (r + sigma * gauss(&mut rng))).to_array())
        .collect();
    PointCloud::from_world(&pts).cloud
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn frac(v: &[f64], pred: impl Fn(f64) -> bool) -> f64 {
    v.iter().filter(|&&x| pred(x)).count() as f64 / v.len() as f64
}

fn check_frames(c: &[Curvature], n: &[Vec3]) {
    for (c, n) in c.iter().zip(n) {
        let (e1, e2) = (Vec3::from(c.e1), Vec3::from(c.e2));
        assert!(c.k1 >= c.k2, "k1 {} < k2 {}", c.k1, c.k2);
        assert!((e1.length() - 1.0).abs() < 1e-4 && (e2.length() - 1.0).abs() < 1e-4);
        assert!(e1.dot(e2).abs() < 1e-4 && e1.dot(*n).abs() < 1e-4 && e2.dot(*n).abs() < 1e-4);
    }
}

#[test]
fn noise_free_sphere_has_curvature_one_over_r_toward_inward_normals() {
    let (r, c) = (2.0, DVec3::new(10.0, -3.0, 5.0));
    let mut cloud = sphere(20_000, r, c, 0.0, 1);
    let nopts = NormalOptions::default()
        .neighborhood(Neighborhood::Auto)
        .orientation(Orientation::Viewpoint(c));
    let (nrep, crep) =
        estimate_normals_and_curvatures(&mut cloud, &nopts, &CurvatureOptions::default()).unwrap();
    assert_eq!(nrep.degenerate, 0);
    assert_eq!(crep.degenerate, 0);
    let normals = cloud.normals().unwrap();
    // Every normal points toward the centre. PCA gives the normal of the neighbourhood's
    // best plane, which on a sphere tilts toward the neighbours' centroid where the random
    // sampling is lopsided: radial to well under a degree typically, a few degrees at worst.
    let ang: Vec<f64> = (0..cloud.len())
        .map(|i| {
            let inward = (c - cloud.world(i)).normalize();
            normals[i]
                .as_dvec3()
                .dot(inward)
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        })
        .collect();
    let worst = ang.iter().cloned().fold(0.0, f64::max);
    assert!(
        median(ang.clone()) < 0.5 && worst < 5.0,
        "median {} worst {worst}",
        median(ang.clone())
    );
    let curv = cloud.curvatures().unwrap();
    check_frames(curv, normals);
    let truth = 1.0 / r;
    let k1: Vec<f64> = curv.iter().map(|c| c.k1 as f64).collect();
    let k2: Vec<f64> = curv.iter().map(|c| c.k2 as f64).collect();
    for k in [&k1, &k2] {
        assert!(
            (median(k.clone()) / truth - 1.0).abs() < 0.02,
            "median {} vs {truth}",
            median(k.clone())
        );
        let within = frac(k, |x| (x / truth - 1.0).abs() < 0.02);
        eprintln!(
            "clean sphere: median {:.5} (truth {truth}), {within:.4} of points within 2%",
            median(k.clone())
        );
        assert!(within > 0.95, "only {within} of points within 2%");
    }
    assert!((crep.median_abs_k1 as f64 / truth - 1.0).abs() < 0.02);
    assert!(crep.stability < 0.02, "stability {}", crep.stability);
    assert!(
        crep.median_residual_rms < 1e-4 * r as f32,
        "{}",
        crep.median_residual_rms
    );
}

#[test]
fn outward_normals_flip_the_sign_of_the_curvature() {
    let r = 0.5;
    let mut cloud = sphere(10_000, r, DVec3::ZERO, 0.0, 2);
    let nopts = NormalOptions::default()
        .neighborhood(Neighborhood::Knn(20))
        .orientation(Orientation::Viewpoint(DVec3::ZERO));
    estimate_normals(&mut cloud, &nopts).unwrap();
    let outward: Vec<Vec3> = cloud.normals().unwrap().iter().map(|n| -*n).collect();
    for (i, n) in outward.iter().enumerate() {
        assert!(n.dot(cloud.positions()[i]) > 0.0);
    }
    cloud.set_normals(Some(outward)).unwrap();
    estimate_curvatures(
        &mut cloud,
        &CurvatureOptions::default().neighborhood(Neighborhood::Knn(30)),
    )
    .unwrap();
    let curv = cloud.curvatures().unwrap();
    let k1 = median(curv.iter().map(|c| c.k1 as f64).collect());
    let k2 = median(curv.iter().map(|c| c.k2 as f64).collect());
    assert!(
        (k1 * r + 1.0).abs() < 0.02 && (k2 * r + 1.0).abs() < 0.02,
        "k1 {k1} k2 {k2}"
    );
}

#[test]
fn noisy_sphere_within_ten_percent_with_a_neighbourhood_sized_for_the_noise() {
    let r = 1.0;
    let mut clean = sphere(20_000, r, DVec3::ZERO, 0.0, 3);
    let base = sphere(20_000, r, DVec3::ZERO, 0.005 * r, 3);
    let nopts = NormalOptions::default()
        .neighborhood(Neighborhood::Auto)
        .orientation(Orientation::Viewpoint(DVec3::ZERO));
    let (_, clean_rep) =
        estimate_normals_and_curvatures(&mut clean, &nopts, &CurvatureOptions::default()).unwrap();
    // The automatic 30 neighbours reach about 0.075 r here. Curvature noise grows like
    // sigma / rho^2, so with noise of 40% of the median spacing those neighbourhoods see mostly
    // noise, and the report must say so.
    let mut auto = base.clone();
    let (_, auto_rep) =
        estimate_normals_and_curvatures(&mut auto, &nopts, &CurvatureOptions::default()).unwrap();
    assert!(auto_rep.stability > 0.3, "{auto_rep:?}");
    assert!(
        auto_rep.stability > 10.0 * clean_rep.stability,
        "{} vs {}",
        auto_rep.stability,
        clean_rep.stability
    );
    // A radius chosen from the point spacing, 15 spacings (the median nearest-neighbour
    // distance of these random samples is about 0.0135 r, so about 0.2 r and 200 points),
    // averages the noise down.
    let spacing = point_spacing(base.positions()).unwrap();
    assert!((spacing - 0.0135).abs() < 0.002, "spacing {spacing}");
    let mut noisy = base.clone();
    let copts = CurvatureOptions::default().neighborhood(Neighborhood::Spacings(15.0));
    let (_, rep) = estimate_normals_and_curvatures(&mut noisy, &nopts, &copts).unwrap();
    let curv = noisy.curvatures().unwrap();
    let k1 = median(curv.iter().map(|c| c.k1 as f64).collect());
    let k2 = median(curv.iter().map(|c| c.k2 as f64).collect());
    eprintln!(
        "noisy sphere, 15 spacings: median k1 {k1:.4} k2 {k2:.4} (truth 1); stability {} (auto {})",
        rep.stability, auto_rep.stability
    );
    assert!(
        (k1 * r - 1.0).abs() < 0.10 && (k2 * r - 1.0).abs() < 0.10,
        "k1 {k1} k2 {k2}"
    );
    assert!(
        rep.stability < auto_rep.stability / 3.0,
        "{} vs {}",
        rep.stability,
        auto_rep.stability
    );
    // The fit residual sees the 0.5% noise.
    let res = rep.median_residual_rms / (0.005 * r as f32);
    assert!(res > 0.7 && res < 1.3, "residual / sigma = {res}");
}

#[test]
fn cylinder_has_curvatures_one_over_r_and_zero_with_e2_along_the_axis() {
    let (r, len) = (1.5, 12.0);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let pts: Vec<[f64; 3]> = (0..30_000)
        .map(|_| {
            let t = rng.random::<f64>() * std::f64::consts::TAU;
            let z = (rng.random::<f64>() - 0.5) * len;
            [r * t.cos(), r * t.sin(), z]
        })
        .collect();
    let mut cloud = PointCloud::from_world(&pts).cloud;
    let nopts = NormalOptions::default()
        .neighborhood(Neighborhood::Auto)
        .orientation(Orientation::None);
    estimate_normals(&mut cloud, &nopts).unwrap();
    // Orient toward the axis by hand (no single viewpoint does it for a cylinder).
    let inward: Vec<Vec3> = cloud
        .normals()
        .unwrap()
        .iter()
        .zip(cloud.positions())
        .map(|(n, p)| {
            if n.dot(Vec3::new(-p.x, -p.y, 0.0)) < 0.0 {
                -*n
            } else {
                *n
            }
        })
        .collect();
    cloud.set_normals(Some(inward)).unwrap();
    estimate_curvatures(&mut cloud, &CurvatureOptions::default()).unwrap();
    let curv = cloud.curvatures().unwrap();
    check_frames(curv, cloud.normals().unwrap());
    // Away from the rims, whose one-sided neighbourhoods are not a cylinder patch.
    let inner: Vec<&Curvature> = curv
        .iter()
        .zip(cloud.positions())
        .filter(|(_, p)| p.z.abs() < len as f32 / 2.0 - 0.5)
        .map(|(c, _)| c)
        .collect();
    let k1 = median(inner.iter().map(|c| c.k1 as f64).collect());
    let k2 = median(inner.iter().map(|c| c.k2 as f64).collect());
    eprintln!(
        "cylinder: median k1 {k1:.4} k2 {k2:.5} (truth {:.4}, 0)",
        1.0 / r
    );
    assert!((k1 * r - 1.0).abs() < 0.02, "k1 {k1}");
    assert!((k2 * r).abs() < 0.02, "k2 {k2}");
    let along = frac(
        &inner
            .iter()
            .map(|c| c.e2[2].abs() as f64)
            .collect::<Vec<_>>(),
        |x| x > 0.99,
    );
    assert!(along > 0.95, "e2 along the axis for only {along}");
}

/// A square patch of the plane through `c` with normal `n`, jittered grid of `m x m` points
/// at pitch `h`, Gaussian noise `sigma` along the normal.
fn plane(m: usize, h: f64, c: DVec3, n: DVec3, sigma: f64, seed: u64) -> PointCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (a, b) = n.any_orthonormal_pair();
    let pts: Vec<[f64; 3]> = (0..m * m)
        .map(|k| {
            let (i, j) = ((k % m) as f64, (k / m) as f64);
            let u = (i + 0.3 * (rng.random::<f64>() - 0.5)) * h;
            let v = (j + 0.3 * (rng.random::<f64>() - 0.5)) * h;
            (c + a * u + b * v + n * sigma * gauss(&mut rng)).to_array()
        })
        .collect();
    PointCloud::from_world(&pts).cloud
}

#[test]
fn noisy_plane_normals_within_one_degree_and_curvature_near_zero() {
    let n_true = DVec3::new(0.3, -0.5, 0.8).normalize();
    let h = 0.01;
    // Noise of 5% of the spacing (0.5 mm at 1 cm spacing: a good scanner).
    let mut cloud = plane(150, h, DVec3::new(1.0, 2.0, 3.0), n_true, 0.05 * h, 5);
    let nopts = NormalOptions::default()
        .neighborhood(Neighborhood::Auto)
        .orientation(Orientation::Direction(n_true.as_vec3()));
    let (nrep, crep) =
        estimate_normals_and_curvatures(&mut cloud, &nopts, &CurvatureOptions::default()).unwrap();
    let ang: Vec<f64> = cloud
        .normals()
        .unwrap()
        .iter()
        .map(|n| {
            n.as_dvec3()
                .dot(n_true)
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        })
        .collect();
    // The orientation is respected everywhere (an angle above 90 degrees would be a flip).
    assert!(ang.iter().all(|&a| a < 90.0));
    let med = median(ang.clone());
    let p99 = {
        let mut s = ang.clone();
        s.sort_by(f64::total_cmp);
        s[s.len() * 99 / 100]
    };
    assert!(
        med < 1.0 && p99 < 2.0,
        "median {med} deg, 99th percentile {p99} deg"
    );
    assert!(nrep.median_surface_variation < 0.01);
    // Curvature of a plane is zero: what remains is noise, small next to 1/spacing.
    assert!(
        crep.median_abs_k1 < 0.1 / h as f32 && crep.median_abs_k2 < 0.1 / h as f32,
        "{crep:?}"
    );
    // At 2% of the spacing, 99% of the normals are within 1 degree.
    let mut fine = plane(100, h, DVec3::ZERO, n_true, 0.02 * h, 11);
    estimate_normals(&mut fine, &nopts).unwrap();
    let ang: Vec<f64> = fine
        .normals()
        .unwrap()
        .iter()
        .map(|n| {
            n.as_dvec3()
                .dot(n_true)
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        })
        .collect();
    assert!(
        frac(&ang, |a| a < 1.0) > 0.99,
        "{}",
        frac(&ang, |a| a < 1.0)
    );
    // Noise-free: zero to rounding.
    let mut exact = plane(60, h, DVec3::ZERO, n_true, 0.0, 6);
    let (_, rep) =
        estimate_normals_and_curvatures(&mut exact, &nopts, &CurvatureOptions::default()).unwrap();
    assert!(rep.median_abs_k1 < 1e-3 / h as f32, "{rep:?}");
}

#[test]
fn viewpoint_orientation_is_respected_and_file_viewpoint_is_used() {
    let n_true = DVec3::Z;
    let mut cloud = plane(40, 0.02, DVec3::ZERO, n_true, 0.001, 7);
    // A viewpoint below the plane turns every normal to -z.
    let below = DVec3::new(0.3, 0.2, -5.0);
    estimate_normals(
        &mut cloud,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Knn(12))
            .orientation(Orientation::Viewpoint(below)),
    )
    .unwrap();
    for (i, n) in cloud.normals().unwrap().iter().enumerate() {
        assert!(n.as_dvec3().dot(below - cloud.world(i)) > 0.0);
        assert!(n.z < -0.99);
    }
    // The same through the cloud's recorded viewpoint, this time above.
    cloud.set_viewpoint(Some(DVec3::new(0.0, 0.0, 3.0)));
    estimate_normals(
        &mut cloud,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Radius(0.06))
            .orientation(Orientation::FileViewpoint),
    )
    .unwrap();
    assert!(cloud.normals().unwrap().iter().all(|n| n.z > 0.99));
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let base = sphere(5_000, 1.0, DVec3::ZERO, 0.01, 8);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut c = base.clone();
            let nopts = NormalOptions::default()
                .neighborhood(Neighborhood::Auto)
                .orientation(Orientation::Viewpoint(DVec3::ZERO));
            let reps =
                estimate_normals_and_curvatures(&mut c, &nopts, &CurvatureOptions::default())
                    .unwrap();
            (c, reps)
        })
    };
    let (a, ra) = run(1);
    let (b, rb) = run(2);
    assert_eq!(a, b);
    assert_eq!(ra, rb);
}

#[test]
fn separate_and_combined_passes_agree() {
    let base = sphere(4_000, 1.0, DVec3::ZERO, 0.0, 9);
    let nopts = NormalOptions::default()
        .neighborhood(Neighborhood::Knn(15))
        .orientation(Orientation::Viewpoint(DVec3::ZERO));
    let copts = CurvatureOptions::default().neighborhood(Neighborhood::Knn(25));
    let mut a = base.clone();
    estimate_normals_and_curvatures(&mut a, &nopts, &copts).unwrap();
    let mut b = base.clone();
    estimate_normals(&mut b, &nopts).unwrap();
    estimate_curvatures(&mut b, &copts).unwrap();
    // The same neighbours and the same fits; only the order in which the neighbours are summed
    // may differ (the passes select rather than sort them), so agreement is to f32 rounding.
    let (na, nb) = (a.normals().unwrap(), b.normals().unwrap());
    for (x, y) in na.iter().zip(nb) {
        assert!((*x - *y).length() < 1e-5, "normals {x} vs {y}");
    }
    let (ca, cb) = (a.curvatures().unwrap(), b.curvatures().unwrap());
    for (x, y) in ca.iter().zip(cb) {
        for (u, v) in [(x.k1, y.k1), (x.k2, y.k2)] {
            assert!(
                (u - v).abs() <= 1e-4 * u.abs().max(1.0),
                "curvatures {x:?} vs {y:?}"
            );
        }
    }
}

#[test]
fn bad_options_are_typed_errors() {
    let mut cloud = sphere(500, 1.0, DVec3::ZERO, 0.0, 10);
    let err = |r: Result<_, Error>| match r {
        Err(Error::InvalidInput(m)) => m,
        other => panic!("expected InvalidInput, got {other:?}"),
    };
    let m = err(estimate_curvatures(&mut cloud, &CurvatureOptions::default()).map(|_| ()));
    assert!(m.contains("normals"), "{m}");
    let m = err(estimate_normals(
        &mut cloud,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Knn(2))
            .orientation(Orientation::None),
    )
    .map(|_| ()));
    assert!(m.contains("Knn(2)"), "{m}");
    let m = err(estimate_normals(
        &mut cloud,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Radius(-1.0))
            .orientation(Orientation::None),
    )
    .map(|_| ()));
    assert!(m.contains("-1"), "{m}");
    for f in [0.0, -2.0, f32::NAN] {
        let m = err(estimate_normals(
            &mut cloud,
            &NormalOptions::default()
                .neighborhood(Neighborhood::Spacings(f))
                .orientation(Orientation::None),
        )
        .map(|_| ()));
        assert!(m.contains("Spacings("), "{m}");
    }
    // Two coincident points have no positive spacing to take a radius from.
    let mut twin = PointCloud::from_world(&[[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]).cloud;
    let m = err(estimate_normals(
        &mut twin,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Spacings(4.0))
            .orientation(Orientation::None),
    )
    .map(|_| ()));
    assert!(m.contains("spacing"), "{m}");
    let m = err(estimate_normals(
        &mut cloud,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Auto)
            .orientation(Orientation::FileViewpoint),
    )
    .map(|_| ()));
    assert!(m.contains("viewpoint"), "{m}");
    let m = err(estimate_normals(
        &mut cloud,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Auto)
            .orientation(Orientation::Direction(Vec3::ZERO)),
    )
    .map(|_| ()));
    assert!(m.contains("direction"), "{m}");
    estimate_normals(
        &mut cloud,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Auto)
            .orientation(Orientation::None),
    )
    .unwrap();
    let m = err(estimate_curvatures(
        &mut cloud,
        &CurvatureOptions::default().neighborhood(Neighborhood::Knn(5)),
    )
    .map(|_| ()));
    assert!(m.contains("Knn(5)"), "{m}");
}
