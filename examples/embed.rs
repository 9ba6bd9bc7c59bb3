//! An application that already has its own wgpu device hands it to d2reg.
//!
//! The app creates the instance, adapter and device itself (as a renderer would), wraps them
//! with `GpuContext::from_device`, which creates nothing of its own, and runs a registration of
//! a rigidly moved copy of a synthetic surface on that device.
//!
//! `cargo run --release --example embed` (exits with an error if the registration misses the
//! motion; `scripts/test.sh` runs it)

use d2reg::gpu::{GpuBackend, GpuContext};
use d2reg::metric::Metric;
use d2reg::{se3, Curvature, PointCloud, RegistrationOptions};
use glam::{DVec3, Vec3};
use nalgebra::{Point3, Vector6};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    env_logger::init();
    // --- The host application's own wgpu setup (Vulkan/Metal/DX12; never the GL fallback). ---
    let backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends,
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    });
    let adapter = match pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        force_fallback_adapter: false,
        compatible_surface: None,
        ..Default::default()
    })) {
        Ok(a) => a,
        Err(e) => {
            // Exit status 2 tells "no adapter on this machine" from a failed registration.
            eprintln!("no adapter: {e}");
            std::process::exit(2);
        }
    };
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("host app"),
        // Subgroups make d2reg's reductions faster; the app enables what it likes.
        required_features: adapter.features() & wgpu::Features::SUBGROUP,
        required_limits: adapter.limits(),
        ..Default::default()
    }))?;

    // --- d2reg on the app's device. ---
    let ctx = GpuContext::from_device(&device, &queue, Some(adapter.get_info()))?;
    let report = ctx.adapter_report();
    println!(
        "d2reg runs on the host's device: {} ({}, {})",
        report.name, report.backend, report.device_type
    );

    // Target: a wavy surface with normals and curvature frames.
    let (mut pts, mut normals, mut curv) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..150 {
        for j in 0..150 {
            let (x, y) = (-1.0 + i as f32 / 75.0, -1.0 + j as f32 / 75.0);
            let z = 0.15 * (3.0 * x).sin() * (2.0 * y).cos();
            let zx = 0.45 * (3.0 * x).cos() * (2.0 * y).cos();
            let zy = -0.3 * (3.0 * x).sin() * (2.0 * y).sin();
            let n = Vec3::new(-zx, -zy, 1.0).normalize();
            pts.push(Vec3::new(x, y, z));
            normals.push(n);
            let t = n.any_orthonormal_vector();
            curv.push(Curvature {
                k1: 0.0,
                k2: 0.0,
                e1: t.to_array(),
                e2: n.cross(t).to_array(),
            });
        }
    }
    let mut target = PointCloud::new(DVec3::ZERO, pts.clone())?;
    target.set_normals(Some(normals))?;
    target.set_curvatures(Some(curv))?;
    // Source: every other target point, moved by a known motion.
    let truth = se3::exp(&Vector6::new(0.03, -0.02, 0.04, 0.05, -0.03, 0.02));
    let inv = truth.inverse();
    let src: Vec<Vec3> = pts
        .iter()
        .step_by(2)
        .map(|p| {
            let q = inv * Point3::new(p.x as f64, p.y as f64, p.z as f64);
            Vec3::new(q.x as f32, q.y as f32, q.z as f32)
        })
        .collect();
    let source = PointCloud::new(DVec3::ZERO, src)?;

    let mut backend = GpuBackend::new(ctx);
    let opts = RegistrationOptions::default().metric(Metric::Plane);
    let result = d2reg::register_with(&mut backend, &source, &target, &opts)?;
    let (rot, tr) = se3::magnitude(&(truth.inverse() * result.transform));
    println!("T_target_source =\n{}", result.transform.to_homogeneous());
    println!(
        "converged {} ({:?}) in {} iterations; error vs the known motion {rot:.2e} rad, {tr:.2e}; \
         rmse {:.2e}, fitness {:.3}; backend {:?}",
        result.converged,
        result.reason,
        result.iterations,
        result.rmse,
        result.fitness,
        result.backend.adapter
    );
    // The app's device is still its own: it can keep using it after d2reg is done.
    device.poll(wgpu::PollType::wait_indefinitely())?;
    // `scripts/test.sh` runs this example: a miss is an error, not just a printed number.
    if !result.converged || rot > 1e-4 || tr > 1e-4 {
        return Err(format!("missed the known motion by {rot:.2e} rad, {tr:.2e}").into());
    }
    Ok(())
}
