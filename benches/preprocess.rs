//! Preprocessing benchmarks on the small_gicp LiDAR target scan (69,088 points, about 64k after
//! dropping the invalid (0, 0, 0) returns).
//!
//! Run: `cargo bench --bench preprocess -- --warm-up-time 1 --measurement-time 3`

use criterion::{criterion_group, criterion_main, Criterion};
use d2reg::preprocess::{
    estimate_normals, estimate_normals_and_curvatures, remove_zeros, voxel_downsample,
    CurvatureOptions, Neighborhood, NormalOptions, Orientation,
};
use d2reg::PointCloud;
use glam::DVec3;

/// Test-and-bench-only loader for the one file layout used here: binary little-endian PLY with
/// a single `vertex` element of four float properties (x y z scalar_intensity). Not a PLY reader.
fn load_lidar_target() -> PointCloud {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/small_gicp/target.ply"
    );
    let bytes = std::fs::read(path).expect("read target.ply");
    let marker = b"end_header\n";
    let end = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .expect("PLY header")
        + marker.len();
    let header = std::str::from_utf8(&bytes[..end]).expect("ASCII header");
    assert!(header.contains("format binary_little_endian 1.0"));
    let n: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .and_then(|s| s.trim().parse().ok())
        .expect("vertex count");
    assert_eq!(
        header
            .lines()
            .filter(|l| l.starts_with("property float"))
            .count(),
        4
    );
    let body = &bytes[end..end + 16 * n];
    let f = |r: &[u8], k: usize| {
        f32::from_le_bytes([r[4 * k], r[4 * k + 1], r[4 * k + 2], r[4 * k + 3]]) as f64
    };
    let pts: Vec<[f64; 3]> = body
        .chunks_exact(16)
        .map(|r| [f(r, 0), f(r, 1), f(r, 2)])
        .collect();
    let cloud = PointCloud::from_world(&pts).cloud;
    remove_zeros(&cloud).0
}

fn bench(c: &mut Criterion) {
    let cloud = load_lidar_target();
    eprintln!("LiDAR target: {} points after dropping zeros", cloud.len());
    // The sensor is at the scan's origin.
    let nopts = NormalOptions::default()
        .neighborhood(Neighborhood::Auto)
        .orientation(Orientation::Viewpoint(DVec3::ZERO));
    let copts = CurvatureOptions::default();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool");
        c.bench_function(&format!("normals_auto/lidar_target/{threads}t"), |b| {
            b.iter(|| {
                let mut x = cloud.clone();
                pool.install(|| estimate_normals(&mut x, &nopts))
                    .expect("normals");
                x
            })
        });
        c.bench_function(
            &format!("normals_and_curvatures_auto/lidar_target/{threads}t"),
            |b| {
                b.iter(|| {
                    let mut x = cloud.clone();
                    pool.install(|| estimate_normals_and_curvatures(&mut x, &nopts, &copts))
                        .expect("surface");
                    x
                })
            },
        );
        // Normals and curvatures from one shared 20-NN search (Auto uses 20 and 30).
        let n20 = nopts.neighborhood(Neighborhood::Knn(20));
        let c20 = CurvatureOptions::default().neighborhood(Neighborhood::Knn(20));
        c.bench_function(
            &format!("normals_and_curvatures_knn20/lidar_target/{threads}t"),
            |b| {
                b.iter(|| {
                    let mut x = cloud.clone();
                    pool.install(|| estimate_normals_and_curvatures(&mut x, &n20, &c20))
                        .expect("surface");
                    x
                })
            },
        );
        c.bench_function(
            &format!("voxel_downsample_0.1m/lidar_target/{threads}t"),
            |b| {
                b.iter(|| {
                    pool.install(|| voxel_downsample(&cloud, 0.1))
                        .expect("voxel")
                })
            },
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
