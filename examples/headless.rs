//! Prints the adapter d2reg picks headlessly and the linearize throughput on it, in million data
//! points per second per iteration (pose upload, dispatch and partial-sum read-back included).
//!
//! `cargo run --release --example headless [points] [points per invocation]`

use std::sync::Arc;
use std::time::Instant;

use d2reg::backend::Backend;
use d2reg::field::{FieldOptions, Model, SquaredDistanceField};
use d2reg::gpu::{GpuBackend, GpuContext};
use d2reg::metric::{Metric, RobustKernel};
use d2reg::stage::LinearizeParams;
use d2reg::{Curvature, PointCloud};
use glam::{DVec3, Vec3};
use nalgebra::Isometry3;

fn surface(x: f32, y: f32) -> (Vec3, Vec3) {
    let z = 0.1 * (3.0 * x).sin() * (2.0 * y).cos();
    let zx = 0.3 * (3.0 * x).cos() * (2.0 * y).cos();
    let zy = -0.2 * (3.0 * x).sin() * (2.0 * y).sin();
    (Vec3::new(x, y, z), Vec3::new(-zx, -zy, 1.0).normalize())
}

/// This process's user + system CPU time in seconds (Linux; 0 elsewhere). On a CPU adapter the
/// driver's worker threads are part of the process, so CPU time per iteration is a measure
/// that other load on the machine does not inflate the way it inflates wall time.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
        return 0.0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    ticks / 100.0
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    env_logger::init();
    let n: usize = match std::env::args().nth(1) {
        Some(s) => s.parse().map_err(|e| format!("points {s:?}: {e}"))?,
        None => 1_000_000,
    };
    let ctx = GpuContext::new_headless()?;
    println!("{}", serde_json::to_string_pretty(&ctx.adapter_report())?);

    let (mut pts, mut normals, mut curv) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..400 {
        for j in 0..400 {
            let (p, nrm) = surface(-1.0 + i as f32 * 0.005, -1.0 + j as f32 * 0.005);
            pts.push(p);
            normals.push(nrm);
            let t = nrm.any_orthonormal_vector();
            curv.push(Curvature {
                k1: 1.5,
                k2: -0.5,
                e1: t.to_array(),
                e2: nrm.cross(t).to_array(),
            });
        }
    }
    let mut cloud = PointCloud::new(DVec3::ZERO, pts)?;
    cloud.set_normals(Some(normals))?;
    cloud.set_curvatures(Some(curv))?;
    let model = Arc::new(Model::from_cloud(&cloud)?);
    let opts = FieldOptions {
        cell: 0.005,
        band: 0.03,
        max_bytes: 1 << 30,
    };
    let field = SquaredDistanceField::build(model, &opts)?;
    let side = (n as f64).sqrt().ceil() as usize;
    let step = 1.96 / side as f32;
    let data: Vec<Vec3> = (0..n)
        .map(|k| {
            let (i, j) = (k / side, k % side);
            surface(-0.98 + i as f32 * step, -0.98 + j as f32 * step).0
                + Vec3::new(0.003, -0.002, 0.004)
        })
        .collect();

    let mut gpu = GpuBackend::new(ctx);
    // Optional second argument: data points per invocation (default: chosen by the backend).
    if let Some(s) = std::env::args().nth(2) {
        gpu.set_points_per_thread(Some(s.parse().map_err(|e| format!("ppt {s:?}: {e}"))?));
    }
    gpu.set_data(&data)?;
    for metric in Metric::ALL {
        let p = LinearizeParams::new(
            &Isometry3::identity(),
            0.03,
            metric,
            RobustKernel::Huber,
            0.01,
            n as u32,
        );
        gpu.linearize(&field, &p)?; // compiles the shader
        let reps = 30;
        let c0 = cpu_seconds();
        let t = Instant::now();
        let mut inliers = 0;
        for _ in 0..reps {
            inliers = gpu.linearize(&field, &p)?.inliers;
        }
        let s = t.elapsed().as_secs_f64() / reps as f64;
        let cpu = (cpu_seconds() - c0) / reps as f64;
        println!(
            "linearize {metric:>7}: {:.1} M points/s ({:.2} ms per iteration, {:.2} ms of CPU \
             time, {n} points, {inliers} inliers)",
            n as f64 / s / 1e6,
            s * 1e3,
            cpu * 1e3
        );
    }
    Ok(())
}
