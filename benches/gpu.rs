//! The GPU backend (on whatever adapter `GpuContext::new_headless` picks; lavapipe on the CI
//! machine) against the CPU backend: linearize throughput at 1M data points, and registration
//! end to end on the LiDAR pair at a 0.10 m voxel.
//!
//! `cargo bench --bench gpu -- --warm-up-time 1 --measurement-time 3`

use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use d2reg::backend::Backend;
use d2reg::cpu::linearize::LinearizeParams;
use d2reg::cpu::CpuBackend;
use d2reg::field::{FieldOptions, Model, SquaredDistanceField};
use d2reg::gpu::GpuBackend;
use d2reg::metric::{Metric, RobustKernel};
use d2reg::{Curvature, PointCloud};
use glam::{DVec3, Vec3};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

const N: usize = 1_000_000;

fn surface(x: f32, y: f32) -> (Vec3, Vec3) {
    let z = 0.1 * (3.0 * x).sin() * (2.0 * y).cos();
    let zx = 0.3 * (3.0 * x).cos() * (2.0 * y).cos();
    let zy = -0.2 * (3.0 * x).sin() * (2.0 * y).sin();
    (Vec3::new(x, y, z), Vec3::new(-zx, -zy, 1.0).normalize())
}

/// A 400 x 400 model of a wavy surface with normals and curvature frames, and 1M data points
/// on a 1000 x 1000 scan of the same surface (scan order, like a sensor's).
fn setup() -> (SquaredDistanceField, Vec<Vec3>) {
    let mut pts = Vec::new();
    let mut normals = Vec::new();
    let mut curv = Vec::new();
    for i in 0..400 {
        for j in 0..400 {
            let (p, n) = surface(-1.0 + i as f32 * 0.005, -1.0 + j as f32 * 0.005);
            pts.push(p);
            normals.push(n);
            let t = n.any_orthonormal_vector();
            curv.push(Curvature {
                k1: 1.5,
                k2: -0.5,
                e1: t.to_array(),
                e2: n.cross(t).to_array(),
            });
        }
    }
    let mut c = PointCloud::new(DVec3::ZERO, pts).unwrap();
    c.set_normals(Some(normals)).unwrap();
    c.set_curvatures(Some(curv)).unwrap();
    let model = Arc::new(Model::from_cloud(&c).unwrap());
    let field = SquaredDistanceField::build(
        model,
        &FieldOptions {
            cell: 0.005,
            band: 0.03,
            max_bytes: 1 << 30,
        },
    )
    .unwrap();
    let data = (0..1000)
        .flat_map(|i| {
            (0..1000).map(move |j| {
                surface(-0.98 + i as f32 * 0.00196, -0.98 + j as f32 * 0.00196).0
                    + Vec3::new(0.003, -0.002, 0.004)
            })
        })
        .collect();
    (field, data)
}

fn bench(c: &mut Criterion) {
    let (field, data) = setup();
    let pose = Isometry3::from_parts(
        Translation3::new(0.002, 0.001, -0.003),
        UnitQuaternion::from_euler_angles(0.002, -0.001, 0.003),
    );
    let mut group = c.benchmark_group("linearize_1M");
    group.throughput(Throughput::Elements(N as u64));
    group.sample_size(10);
    for metric in [Metric::Point, Metric::Quadric] {
        let p = LinearizeParams::new(&pose, 0.03, metric, RobustKernel::Huber, 0.01, N as u32);
        let mut cpu = CpuBackend::new(None).unwrap();
        cpu.set_data(&data).unwrap();
        group.bench_function(format!("cpu/{metric}"), |b| {
            b.iter(|| cpu.linearize(&field, &p).unwrap())
        });
        match d2reg::gpu::testing::shared_context() {
            Ok(ctx) => {
                let name = ctx.adapter_report().name;
                let variants = [
                    ("default", ctx.clone(), None),
                    ("tree", ctx.without_subgroups(), None),
                ];
                for (label, ctx, ppt) in variants {
                    let mut gpu = GpuBackend::new(ctx);
                    gpu.set_points_per_thread(ppt);
                    gpu.set_data(&data).unwrap();
                    // Warm up: the shader compiles at the first dispatch.
                    gpu.linearize(&field, &p).unwrap();
                    group.bench_function(format!("gpu-{label}/{metric} [{name}]"), |b| {
                        b.iter(|| gpu.linearize(&field, &p).unwrap())
                    });
                }
            }
            Err(e) => eprintln!("SKIPPED GPU benches: no adapter: {e}"),
        }
    }
    group.finish();
}

/// Everything but loading, as `benches/registration.rs` times it for the CPU alone: both voxel
/// downsamplings, the target's normals (and curvatures), the fields and the iterations, on each
/// backend. The GPU context is made once, outside the timing (an application keeps one).
fn bench_end_to_end(c: &mut Criterion) {
    use d2reg::preprocess::voxel_downsample;
    use d2reg::registration::prepare_target;
    use d2reg::{register_with, RegistrationOptions};
    let load = |rel: &str| {
        let path = std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"))
            .join(rel);
        d2reg::io::read(&path).expect("scan").cloud
    };
    let src0 = load("small_gicp/source.ply");
    let tgt0 = load("small_gicp/target.ply");
    let ctx = d2reg::gpu::testing::shared_context();
    if let Err(e) = &ctx {
        eprintln!("SKIPPED GPU end-to-end benches: no adapter: {e}");
    }
    let mut group = c.benchmark_group("lidar_0.10m_end_to_end_backends");
    group.sample_size(10);
    for metric in [Metric::Plane, Metric::Quadric] {
        let run = |backend: &mut dyn Backend| {
            let src = voxel_downsample(&src0, 0.1).expect("voxel");
            let mut tgt = voxel_downsample(&tgt0, 0.1).expect("voxel");
            prepare_target(&mut tgt, metric).expect("normals");
            let opts = RegistrationOptions::default().metric(metric);
            register_with(backend, &src, &tgt, &opts).expect("registration")
        };
        group.bench_function(format!("cpu/{metric}"), |b| {
            b.iter(|| run(&mut CpuBackend::new(None).unwrap()))
        });
        if let Ok(ctx) = &ctx {
            let name = ctx.adapter_report().name;
            // Warm up: the shaders compile at the first dispatch.
            run(&mut GpuBackend::new(ctx.clone()));
            group.bench_function(format!("gpu/{metric} [{name}]"), |b| {
                b.iter(|| run(&mut GpuBackend::new(ctx.clone())))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench, bench_end_to_end);
criterion_main!(benches);
