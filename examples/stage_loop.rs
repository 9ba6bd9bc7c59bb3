//! Drives the registration loop by hand with the stage API: build the model and its fields,
//! linearize on a backend, solve the 6x6 step on the host, update the pose; then compares the
//! result with the one-call `register` on the same pair.
//!
//!     cargo run --release --example stage_loop -- [SOURCE TARGET]
//!
//! Without arguments it uses the bunny pair in `../shared/data`.
//!
//! Frames: the model's points are stored relative to `c = target.origin() + model.center` (the
//! field frame), and the data points are handed to the backend in a frame of the caller's
//! choosing, here the same offset `c`; the pose being estimated maps data-frame points into the
//! field frame, so `T_target_source = Trans(c) * pose * Trans(-c)` in world coordinates.

use std::path::PathBuf;
use std::sync::Arc;

use d2reg::cpu::CpuBackend;
use d2reg::field::{FieldOptions, Model};
use d2reg::metric::RobustKernel;
use d2reg::preprocess::remove_zeros;
use d2reg::registration::prepare_target;
use d2reg::solver::{solve_step, DofMask};
use d2reg::stage::LinearizeParams;
use d2reg::{io, register, se3, Backend, BackendChoice, Metric, RegistrationOptions};
use nalgebra::{Isometry3, Translation3};

fn main() -> Result<(), d2reg::Error> {
    let data = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny"
    ));
    let mut args = std::env::args().skip(1).map(PathBuf::from);
    let source = args.next().unwrap_or_else(|| data.join("bun045.ply"));
    let target = args.next().unwrap_or_else(|| data.join("bun000.ply"));
    let src = remove_zeros(&io::read(&source)?.cloud).0;
    let mut tgt = remove_zeros(&io::read(&target)?.cloud).0;
    let metric = Metric::Plane;

    // The target's normals (and, for the quadric metric, curvatures), then the model: its
    // points in the field frame, packed with their 8-nearest-neighbour graph.
    prepare_target(&mut tgt, metric)?;
    let model = Arc::new(Model::from_cloud(&tgt)?);
    let spacing = model.spacing().unwrap_or(1e-3);
    let c = tgt.origin() + model.center.as_dvec3();
    let points: Vec<glam::Vec3> = (0..src.len())
        .map(|i| (src.world(i) - c).as_vec3())
        .collect();

    // Any backend: the CPU here; a `GpuBackend` takes the same calls.
    let mut backend = CpuBackend::new(None)?;
    backend.set_data(&points)?;

    // A coarse-to-fine schedule of maximum correspondence distances, one field each (cells a
    // third of the distance, at least two point spacings; the band covers the distance).
    let mut pose = Isometry3::identity();
    let mut iterations = 0;
    for factor in [30.0f32, 10.0, 3.0] {
        let max_distance = factor * spacing;
        let field = backend.build_field(
            model.clone(),
            &FieldOptions {
                cell: (max_distance / 3.0).max(2.0 * spacing),
                band: max_distance,
                max_bytes: 1 << 30,
            },
        )?;
        for _ in 0..50 {
            let params = LinearizeParams::new(
                &pose,
                max_distance,
                metric,
                RobustKernel::None,
                1.0,
                points.len() as u32,
            );
            // H, b, cost and inliers summed in f64 over every data point.
            let system = backend.linearize(&field, &params)?;
            // One damped Gauss-Newton step on SE(3), left increment (rotation first).
            let step = solve_step(&system, &DofMask::ALL, 1e-6);
            pose = se3::retract(&pose, &step);
            iterations += 1;
            // `register` also accepts a step only if the truncated cost decreases, and stops
            // on the rotation, translation and cost changes; a plain step limit does here.
            if step.norm() < 1e-7 {
                break;
            }
        }
        println!(
            "stage at {max_distance:.5}: {iterations} iterations so far, cell {:.5}",
            field.grid.cell
        );
    }
    let to_world = |p: &Isometry3<f64>| {
        let t = Translation3::new(c.x, c.y, c.z);
        Isometry3::from_parts(t, Default::default())
            * p
            * Isometry3::from_parts(t.inverse(), Default::default())
    };
    let mine = to_world(&pose);

    let reference = register(
        &src,
        &tgt,
        &RegistrationOptions::default()
            .metric(metric)
            .backend(BackendChoice::Cpu),
    )?;
    let (rot, trans) = se3::distance(&mine, &reference.transform);
    println!(
        "own loop: {iterations} iterations; register: {}",
        reference.iterations
    );
    println!(
        "own loop against register: {:.5} deg, {:.3e} units apart",
        rot.to_degrees(),
        trans
    );
    Ok(())
}
