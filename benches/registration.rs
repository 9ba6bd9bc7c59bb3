//! Field build, linearize throughput and end-to-end registration on the real scans.
//! Run: `cargo bench --bench registration -- --warm-up-time 1 --measurement-time 3`

use std::path::PathBuf;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use d2reg::cpu::linearize::{linearize, LinearizeParams};
use d2reg::cpu::CpuBackend;
use d2reg::field::{FieldOptions, Model};
use d2reg::preprocess::{point_spacing, remove_zeros, voxel_downsample};
use d2reg::registration::prepare_target;
use d2reg::{io, register_with, Metric, PointCloud, RegistrationOptions, SquaredDistanceField};
use nalgebra::Isometry3;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

fn load(rel: &str) -> PointCloud {
    remove_zeros(&io::read(data(rel)).expect("shared data").cloud).0
}

fn pool(n: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .expect("thread pool")
}

/// The fields of these benches: cell 2 and band 3 point spacings `s`.
fn spacing_field(s: f32) -> FieldOptions {
    FieldOptions {
        cell: 2.0 * s,
        band: 3.0 * s,
        max_bytes: 1 << 31,
    }
}

fn bench_field(c: &mut Criterion) {
    let mut g = c.benchmark_group("field_build");
    for (name, rel) in [
        ("bunny_bun000", "stanford_bunny/bun000.ply"),
        ("lidar_target", "small_gicp/target.ply"),
    ] {
        let mut t = load(rel);
        prepare_target(&mut t, Metric::Quadric).expect("normals");
        let model = Arc::new(Model::from_cloud(&t).expect("model"));
        let s = point_spacing(t.positions()).expect("spacing");
        let opts = spacing_field(s);
        let f = SquaredDistanceField::build(model.clone(), &opts).expect("field");
        eprintln!(
            "{name}: {} points, cell {:.5}, {} bricks, {} bytes (grid {})",
            t.len(),
            2.0 * s,
            f.allocated_bricks(),
            f.memory_bytes(),
            f.grid_bytes()
        );
        g.bench_function(name, |b| {
            b.iter(|| SquaredDistanceField::build(model.clone(), &opts).expect("field"))
        });
    }
    g.finish();
}

/// The build's cost against the model's size: the synthetic wavy surface sampled on n × n grids
/// of the same extent, with the cell and band at the same multiples of the spacing, so that the
/// cells, bricks and candidates per point stay alike and a linear build takes 4x per row.
fn bench_field_scaling(c: &mut Criterion) {
    let mut g = c.benchmark_group("field_build_scaling");
    g.sample_size(10);
    for n in [100usize, 200, 400, 800] {
        let model = Arc::new(Model::from_cloud(&d2reg::synthetic::model(n)).expect("model"));
        let s = 2.0 / (n - 1) as f32;
        let opts = spacing_field(s);
        let f = SquaredDistanceField::build(model.clone(), &opts).expect("field");
        eprintln!(
            "{} points: {} bricks, {} bytes",
            n * n,
            f.allocated_bricks(),
            f.memory_bytes()
        );
        g.throughput(Throughput::Elements((n * n) as u64));
        g.bench_function(BenchmarkId::from_parameter(n * n), |b| {
            b.iter(|| SquaredDistanceField::build(model.clone(), &opts).expect("field"))
        });
    }
    g.finish();
}

fn bench_linearize(c: &mut Criterion) {
    let mut t = load("stanford_bunny/bun000.ply");
    prepare_target(&mut t, Metric::Quadric).expect("normals");
    let model = Arc::new(Model::from_cloud(&t).expect("model"));
    let s = point_spacing(t.positions()).expect("spacing");
    let f = SquaredDistanceField::build(
        model.clone(),
        &FieldOptions {
            cell: 2.0 * s,
            band: 3.0 * s,
            max_bytes: 1 << 31,
        },
    )
    .expect("field");
    // 1M data points: the model's own points with small offsets, so nearly all find a partner.
    let pts: Vec<glam::Vec3> = (0..1_000_000)
        .map(|i| {
            let m = model.points[i % model.points.len()];
            glam::Vec3::from(m.p) + glam::Vec3::splat(((i % 5) as f32 - 2.0) * 0.2 * s)
        })
        .collect();
    let mut g = c.benchmark_group("linearize_1M");
    g.throughput(Throughput::Elements(pts.len() as u64));
    for threads in [1, 2] {
        let p = pool(threads);
        for metric in Metric::ALL {
            let params = LinearizeParams::new(
                &Isometry3::identity(),
                3.0 * s,
                metric,
                d2reg::RobustKernel::None,
                1.0,
                pts.len() as u32,
            );
            g.bench_with_input(
                BenchmarkId::new(metric.to_string(), threads),
                &threads,
                |b, _| b.iter(|| p.install(|| linearize(&f, &pts, &params))),
            );
        }
    }
    g.finish();
}

fn bench_end_to_end(c: &mut Criterion) {
    let mut g = c.benchmark_group("lidar_0.10m_end_to_end");
    g.sample_size(10);
    let src0 = load("small_gicp/source.ply");
    let tgt0 = load("small_gicp/target.ply");
    for threads in [1, 2] {
        let p = pool(threads);
        for metric in [Metric::Plane, Metric::Quadric] {
            g.bench_with_input(
                BenchmarkId::new(metric.to_string(), threads),
                &threads,
                |b, _| {
                    b.iter(|| {
                        p.install(|| {
                            // Everything but loading: downsampling, target normals and curvatures,
                            // fields and iterations.
                            let src = voxel_downsample(&src0, 0.1).expect("voxel");
                            let mut tgt = voxel_downsample(&tgt0, 0.1).expect("voxel");
                            prepare_target(&mut tgt, metric).expect("normals");
                            let mut be = CpuBackend::new(None).expect("backend");
                            let opts = RegistrationOptions::default().metric(metric);
                            register_with(&mut be, &src, &tgt, &opts).expect("registration")
                        })
                    })
                },
            );
        }
    }
    g.finish();
}

criterion_group!(
    benches,
    bench_field,
    bench_field_scaling,
    bench_linearize,
    bench_end_to_end
);
criterion_main!(benches);
