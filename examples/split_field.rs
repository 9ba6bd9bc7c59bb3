//! A model larger than one storage binding on the real device limit: builds the field of an
//! N-point model of a wavy surface (default 10M points: 480 MB of model points, 320 MB of
//! neighbour graph, both above lavapipe's 128 MiB binding), linearizes 1M data points near it
//! on the GPU backend (which splits the arrays over several bindings) and on the CPU twin, and
//! compares the two. Exits with an error if they disagree beyond f32 rounding.
//!
//! With `gpu-build` as a third argument the field is also built by `shaders/field_build.wgsl`
//! (inputs and cells split over bindings as needed) and compared with the CPU's cell by cell.
//!
//! `cargo run --release --example split_field [model points] [data points] [gpu-build]`

use std::sync::Arc;
use std::time::Instant;

use d2reg::backend::Backend;
use d2reg::cpu::linearize::{self, LinearizeParams};
use d2reg::cpu::CpuBackend;
use d2reg::field::{FieldOptions, Model, SquaredDistanceField};
use d2reg::gpu::{GpuBackend, GpuContext};
use d2reg::metric::{Metric, RobustKernel};
use d2reg::{Curvature, PointCloud};
use glam::{DVec3, Vec3};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

fn surface(x: f32, y: f32) -> (Vec3, Vec3) {
    let z = 0.1 * (3.0 * x).sin() * (2.0 * y).cos();
    let zx = 0.3 * (3.0 * x).cos() * (2.0 * y).cos();
    let zy = -0.2 * (3.0 * x).sin() * (2.0 * y).sin();
    (Vec3::new(x, y, z), Vec3::new(-zx, -zy, 1.0).normalize())
}

fn arg(i: usize, default: usize) -> Result<usize, String> {
    match std::env::args().nth(i) {
        Some(s) => s.parse().map_err(|e| format!("argument {i} {s:?}: {e}")),
        None => Ok(default),
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    env_logger::init();
    let n_model = arg(1, 10_000_000)?;
    let n_data = arg(2, 1_000_000)?;
    let ctx = GpuContext::new_headless()?;
    let a = ctx.adapter_report();
    let binding = ctx.limits().max_storage_buffer_binding_size;
    println!(
        "adapter: {} ({}), max_storage_buffer_binding_size {binding} bytes",
        a.name, a.driver_info
    );

    let t = Instant::now();
    let side = (n_model as f64).sqrt().ceil() as usize;
    let step = 2.0 / side as f32;
    let (mut pts, mut normals, mut curv) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..n_model {
        let (i, j) = (k / side, k % side);
        let (p, nrm) = surface(-1.0 + i as f32 * step, -1.0 + j as f32 * step);
        pts.push(p);
        normals.push(nrm);
        let tan = nrm.any_orthonormal_vector();
        curv.push(Curvature {
            k1: 1.5,
            k2: -0.5,
            e1: tan.to_array(),
            e2: nrm.cross(tan).to_array(),
        });
    }
    let mut cloud = PointCloud::new(DVec3::ZERO, pts)?;
    cloud.set_normals(Some(normals))?;
    cloud.set_curvatures(Some(curv))?;
    let model = Arc::new(Model::from_cloud(&cloud)?);
    drop(cloud);
    let model_bytes = std::mem::size_of_val(&model.points[..]);
    println!(
        "model: {} points, {model_bytes} bytes of model points, {} bytes of neighbour graph \
         ({:.1} s)",
        model.points.len(),
        model.rows.len() * d2reg::field::MODEL_NEIGHBORS * 4,
        t.elapsed().as_secs_f64()
    );

    let t = Instant::now();
    let opts = FieldOptions {
        cell: 2.0 * step,
        band: 6.0 * step,
        max_bytes: 1 << 32,
    };
    let field = SquaredDistanceField::build(model.clone(), &opts)?;
    println!(
        "field: cell {:.2e}, {} bricks, top grid {} bytes, cells {} bytes ({:.1} s, CPU)",
        opts.cell,
        field.allocated_bricks(),
        field.top.len() * 4,
        field.cells.len() * 4,
        t.elapsed().as_secs_f64()
    );

    let data_side = (n_data as f64).sqrt().ceil() as usize;
    let data_step = 1.96 / data_side as f32;
    let data: Vec<Vec3> = (0..n_data)
        .map(|k| {
            let (i, j) = (k / data_side, k % data_side);
            surface(-0.98 + i as f32 * data_step, -0.98 + j as f32 * data_step).0
                + Vec3::new(0.3, -0.2, 0.4) * step
        })
        .collect();
    let pose = Isometry3::from_parts(
        Translation3::new(0.2 * step as f64, 0.1 * step as f64, -0.3 * step as f64),
        UnitQuaternion::from_euler_angles(0.0002, -0.0001, 0.0003),
    );

    let mut gpu = GpuBackend::new(ctx);
    if std::env::args().nth(3).as_deref() == Some("gpu-build") {
        gpu.set_field_build_on_gpu(true);
        let t = Instant::now();
        let built = gpu.build_field(model.clone(), &opts)?;
        let on_gpu = gpu.gpu_field_builds() == 1;
        let same = built.top == field.top && built.cells == field.cells;
        println!(
            "field build on the GPU backend: {} ({:.1} s), cells equal to the CPU's: {same}",
            if on_gpu {
                "field_build.wgsl"
            } else {
                "CPU twin (fallback)"
            },
            t.elapsed().as_secs_f64()
        );
        if !(on_gpu && same) {
            return Err("the GPU field build failed or differs from the CPU's".into());
        }
    }
    gpu.set_data(&data)?;
    let mut cpu = CpuBackend::new(None)?;
    cpu.set_data(&data)?;
    let mut worst = 0.0f64;
    for metric in Metric::ALL {
        let p = LinearizeParams::new(
            &pose,
            6.0 * step,
            metric,
            RobustKernel::Huber,
            step,
            n_data as u32,
        );
        let t = Instant::now();
        let g = gpu.linearize(&field, &p)?;
        let first = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let g2 = gpu.linearize(&field, &p)?;
        let again = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let c = cpu.linearize(&field, &p)?;
        let cpu_s = t.elapsed().as_secs_f64();
        assert_eq!(g.inliers, g2.inliers);
        let twin = linearize::linearize(&field, &data, &p);
        assert_eq!(twin.inliers, c.inliers);
        let h_rel = (g.h - c.h).abs().max() / c.h.abs().max();
        let cost_rel = (g.cost - c.cost).abs() / c.cost.abs().max(1e-30);
        worst = worst.max(h_rel).max(cost_rel);
        println!(
            "{metric:>7}: inliers gpu {} cpu {}, |dH|/|H| {h_rel:.1e}, cost rel. diff \
             {cost_rel:.1e}; gpu {:.0} ms (first call, with the upload {:.0} ms), cpu {:.0} ms",
            g.inliers,
            c.inliers,
            again * 1e3,
            first * 1e3,
            cpu_s * 1e3
        );
    }
    for (id, parts) in gpu.device_field_parts() {
        println!(
            "field {id}: storage bindings per array (top grid, cells, model points, neighbour \
             graph): {parts:?}"
        );
    }
    if worst > 1e-4 {
        return Err(format!("GPU and CPU differ by {worst:.1e}").into());
    }
    Ok(())
}
