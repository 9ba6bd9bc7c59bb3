//! Global registration and funnel throughput on the bunny pair bun045 → bun000, and the FPFH
//! descriptors of a 3DMatch fragment as the global search computes them.

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use d2reg::cpu::CpuBackend;
use d2reg::funnel::{bunny_conf_truth, run_funnel, FunnelOptions, Sweep};
use d2reg::global::{
    compute_fpfh, default_voxel, prepare_features_cloud, register_global, FeatureNormals,
    GlobalOptions,
};
use d2reg::registration::prepare_target;
use d2reg::{io, Metric, PointCloud, RegistrationOptions};
use nalgebra::{Isometry3, Vector3};

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

fn load(n: &str) -> PointCloud {
    io::read(data(&format!("stanford_bunny/{n}")))
        .unwrap()
        .cloud
}

fn bench(c: &mut Criterion) {
    let m = Isometry3::new(
        Vector3::new(0.02, 0.01, -0.03),
        Vector3::new(1.0, -2.0, 0.5),
    );
    let src = load("bun045.ply").transformed(&m);
    let mut tgt = load("bun000.ply");
    prepare_target(&mut tgt, Metric::Quadric).unwrap();
    let truth =
        bunny_conf_truth(data("stanford_bunny/bun.conf"), "bun045.ply", "bun000.ply").unwrap();
    let mut g = c.benchmark_group("global");
    g.sample_size(10);
    // redkitchen's first fragment at the data-derived voxel (3,523 points), radius 5 voxels and
    // at most 100 neighbours, the global search's settings; on the current thread pool.
    let frag = io::read(data(
        "3dmatch/fragments/7-scenes-redkitchen/cloud_bin_0.ply",
    ))
    .unwrap()
    .cloud;
    let voxel = default_voxel(&frag).unwrap();
    let frag = prepare_features_cloud(&frag, voxel, FeatureNormals::default()).unwrap();
    g.bench_function("fpfh_3dmatch_redkitchen_0", |b| {
        b.iter(|| compute_fpfh(&frag, (5.0 * voxel) as f32, 100).unwrap())
    });
    for metric in [Metric::Plane, Metric::Quadric] {
        g.bench_function(format!("register_global_bun045_{metric}"), |b| {
            b.iter(|| {
                let mut be = CpuBackend::new(None).unwrap();
                let opts = GlobalOptions::default()
                    .registration(RegistrationOptions::default().metric(metric));
                register_global(&mut be, &src, &tgt, &opts).unwrap()
            })
        });
    }
    // 16 starts per iteration (a 4 × 4 grid, one direction): divide by 16 for one start.
    let src = load("bun045.ply");
    for metric in [Metric::Point, Metric::Plane, Metric::Quadric] {
        g.bench_function(format!("funnel_16_starts_bun045_{metric}"), |b| {
            b.iter(|| {
                let mut be = CpuBackend::new(None).unwrap();
                let opts = FunnelOptions::default()
                    .metrics(vec![metric])
                    .sweep(Sweep::XzRy {
                        n: 4,
                        max_translation: 0.03,
                        max_angle_deg: 30.0,
                        directions: 1,
                    });
                run_funnel(&mut be, &src, &tgt, &truth, &opts).unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
