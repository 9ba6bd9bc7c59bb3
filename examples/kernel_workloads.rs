//! The CPU linearize stage on the data users register (issue 21, item 4): nanoseconds per point
//! per iteration and millions of points per second, at the finest stage of the default schedule
//! (cell 2 target spacings, maximum distance 3 spacings), with the source placed at its
//! reference pose.
//!
//! `kernel_workloads [THREADS] [PASSES]` (defaults 2 and 50). Workloads:
//! - `lidar`: the LiDAR pair at full resolution (`small_gicp/source.ply` onto `target.ply`,
//!   reference `T_target_source.txt`);
//! - `3dmatch`: redkitchen `cloud_bin_1` onto `cloud_bin_0` at its `gt.log` pose;
//! - `bunny`: bun045 onto bun000 at the `bun.conf` pose.
//!
//! Each metric (point, plane, quadric) in turn; the median of the passes is printed.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use d2reg::backend::Backend;
use d2reg::field::{FieldOptions, Model};
use d2reg::stage::LinearizeParams;
use d2reg::{Metric, PointCloud};
use nalgebra::{Isometry3, Point3};

fn data(rel: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data")
        .join(rel)
}

fn read(rel: &str) -> PointCloud {
    d2reg::io::read(data(rel))
        .unwrap_or_else(|e| panic!("{e}"))
        .cloud
}

fn gt_pose(log: &str, i: usize, j: usize) -> Isometry3<f64> {
    d2reg::eval::read_gt_log(data(log))
        .unwrap()
        .into_iter()
        .find(|p| p.i == i && p.j == j)
        .expect("pair in gt.log")
        .transform
}

fn run(
    name: &str,
    source: &PointCloud,
    target: &PointCloud,
    pose: &Isometry3<f64>,
    threads: usize,
    passes: usize,
) {
    let mut t = target.clone();
    d2reg::registration::prepare_target(&mut t, Metric::Quadric).unwrap();
    let spacing = d2reg::preprocess::point_spacing(t.positions()).unwrap() as f64;
    let model = Arc::new(Model::from_cloud(&t).unwrap());
    // The model's frame: the target's working coordinates less their centroid.
    let center = t.centroid().unwrap().as_dvec3() + t.origin();
    let pts: Vec<glam::Vec3> = (0..source.len())
        .map(|k| {
            let w = source.world(k);
            let p = pose * Point3::new(w.x, w.y, w.z);
            glam::Vec3::new(
                (p.x - center.x) as f32,
                (p.y - center.y) as f32,
                (p.z - center.z) as f32,
            )
        })
        .collect();
    let mut be = d2reg::cpu::CpuBackend::new(Some(threads)).unwrap();
    let max_d = 3.0 * spacing;
    let field = be
        .build_field(
            model,
            &FieldOptions {
                cell: (2.0 * spacing) as f32,
                band: max_d as f32,
                max_bytes: 1 << 32,
            },
        )
        .unwrap();
    be.set_data(&pts).unwrap();
    for metric in [Metric::Point, Metric::Plane, Metric::Quadric] {
        let p = LinearizeParams::new(
            &Isometry3::identity(),
            max_d as f32,
            metric,
            d2reg::RobustKernel::None,
            1.0,
            pts.len() as u32,
        );
        let mut times: Vec<f64> = (0..passes)
            .map(|_| {
                let t0 = Instant::now();
                let s = be.linearize(&field, &p).unwrap();
                std::hint::black_box(s);
                t0.elapsed().as_secs_f64()
            })
            .collect();
        times.sort_by(f64::total_cmp);
        let med = times[passes / 2];
        let s = be.linearize(&field, &p).unwrap();
        println!(
            "{name:8} {metric:8} {:>7} points ({:.0}% within {:.3}): {:.2} ms, {:.1} ns/point, {:.1} M points/s ({threads} threads)",
            pts.len(),
            100.0 * s.inliers as f64 / pts.len() as f64,
            max_d,
            med * 1e3,
            med * 1e9 / pts.len() as f64,
            pts.len() as f64 / med / 1e6
        );
    }
}

fn main() {
    let mut args = std::env::args().skip(1);
    let threads: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(2);
    let passes: usize = args
        .next()
        .and_then(|s| s.parse().ok())
        .unwrap_or(50)
        .max(1);
    let m = d2reg::io::read_matrix4(data("small_gicp/T_target_source.txt")).unwrap();
    let lidar = d2reg::se3::from_matrix(&m, 1e-3).unwrap();
    run(
        "lidar",
        &read("small_gicp/source.ply"),
        &read("small_gicp/target.ply"),
        &lidar,
        threads,
        passes,
    );
    run(
        "3dmatch",
        &read("3dmatch/fragments/7-scenes-redkitchen/cloud_bin_1.ply"),
        &read("3dmatch/fragments/7-scenes-redkitchen/cloud_bin_0.ply"),
        &gt_pose(
            "3dmatch/benchmarks/3DMatch/7-scenes-redkitchen/gt.log",
            0,
            1,
        ),
        threads,
        passes,
    );
    let bunny = d2reg::funnel::bunny_conf_truth(
        data("stanford_bunny/bun.conf"),
        "bun045.ply",
        "bun000.ply",
    )
    .unwrap();
    run(
        "bunny",
        &read("stanford_bunny/bun045.ply"),
        &read("stanford_bunny/bun000.ply"),
        &bunny,
        threads,
        passes,
    );
}
