//! The curve fit's foot-point stage on the GPU (`shaders/fit_foot_points.wgsl`) against its CPU
//! twin, and whole fits with `backend = Gpu` against the same fits on the CPU.

mod gpu_common;

use std::f64::consts::TAU;

use d2reg::fit::gpu::GpuFootPoints;
use d2reg::fit::{self, init, BSplineCurve, Enclose, FitOptions, FootForm, KnotVector, Method};
use d2reg::BackendChoice;
use nalgebra::{SVector, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn ellipse(count: usize, sigma: f64, seed: u64) -> Vec<Vector2<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let t: f64 = rng.random_range(0.0..TAU);
            let n = Vector2::new(t.cos(), 2.0 * t.sin()).normalize();
            let s: f64 = rng.random_range(-1.0..1.0);
            // Offset from the origin: the stage works relative to the data's centroid.
            Vector2::new(10.0 + 2.0 * t.cos(), -5.0 + t.sin()) + n * (sigma * s)
        })
        .collect()
}

/// Parameter difference, wrapped on closed curves.
fn param_gap<const D: usize>(c: &BSplineCurve<D>, a: f64, b: f64) -> f64 {
    let (lo, hi) = c.knots.domain();
    let d = (a - b).abs();
    if c.is_closed() {
        d.min(hi - lo - d)
    } else {
        d
    }
}

/// Compares the GPU's f32 foot points and forms with the CPU twin's on `points`. A point whose
/// nearest sample is a near-tie between two branches may go to the other local minimum: such
/// points must have (nearly) the same distance, and there may be few of them.
fn compare<const D: usize>(
    name: &str,
    gpu: &GpuFootPoints<D>,
    curve: &BSplineCurve<D>,
    points: &[SVector<f64, D>],
) {
    let (lo, hi) = curve.knots.domain();
    let scale = curve
        .control
        .iter()
        .map(|c| (c - gpu.origin()).norm())
        .fold(0.0, f64::max);
    for method in [Method::Pdm, Method::Tdm, Method::Sdm] {
        let cpu: Vec<FootForm<D>> = fit::curve_foot_forms(curve, points, method, 16);
        let g = gpu.foot_forms(curve, method, 16).expect("gpu stage");
        assert_eq!(g.len(), cpu.len());
        let mut other_minimum = 0;
        let (mut worst_u, mut worst_x, mut worst_a) = (0.0f64, 0.0f64, 0.0f64);
        for ((a, b), p) in g.iter().zip(&cpu).zip(points) {
            let du = param_gap(curve, a.param[0], b.param[0]);
            if du > 1e-3 * (hi - lo) {
                other_minimum += 1;
                let (da, db) = ((p - a.point).norm(), (p - b.point).norm());
                assert!(
                    (da - db).abs() <= 1e-4 * scale,
                    "{name} {method:?}: GPU foot at u={} (distance {da}), CPU at u={} ({db})",
                    a.param[0],
                    b.param[0]
                );
                continue;
            }
            worst_u = worst_u.max(du / (hi - lo));
            worst_x = worst_x.max((a.point - b.point).norm() / scale);
            worst_a = worst_a.max((a.form - b.form).abs().max());
            assert!(
                (a.normal - b.normal).norm() <= 1e-5,
                "{name}: normals {a:?} {b:?}"
            );
        }
        eprintln!(
            "{name} {method:?}: {} points, {other_minimum} at another minimum; worst |du| {worst_u:.1e} \
             of the domain, |dx| {worst_x:.1e} of the size, |dA| {worst_a:.1e}",
            points.len()
        );
        assert!(
            other_minimum * 500 <= points.len(),
            "{name}: {other_minimum} points disagree"
        );
        assert!(
            worst_u <= 1e-6,
            "{name} {method:?}: parameters differ by {worst_u:e}"
        );
        assert!(
            worst_x <= 3e-6,
            "{name} {method:?}: foot points differ by {worst_x:e}"
        );
        assert!(
            worst_a <= 1e-5,
            "{name} {method:?}: forms differ by {worst_a:e}"
        );
    }
}

#[test]
fn gpu_foot_points_match_the_cpu_twin() {
    let Some(ctx) = gpu_common::gpu("gpu_foot_points_match_the_cpu_twin") else {
        return;
    };
    // A closed uniform cubic fitted to a noisy ellipse (the fast closed-form basis on the CPU,
    // the recurrence on the GPU), points off the curve by up to ±0.3.
    let pts = ellipse(3000, 0.3, 1);
    let start = init::circle(Vector2::new(10.0, -5.0), 3.0, 16, 3).unwrap();
    let fitted = fit::fit_curve(&ellipse(500, 0.02, 2), &start, &[], &FitOptions::default())
        .unwrap()
        .curve;
    let gpu = GpuFootPoints::new(ctx.clone(), &pts).unwrap();
    compare("closed cubic", &gpu, &fitted, &pts);

    // An open clamped quintic on non-uniform knots through a wavy arc.
    let knots = KnotVector::clamped(
        vec![
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.35, 0.4, 0.7, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0,
        ],
        5,
    )
    .unwrap();
    let control: Vec<Vector2<f64>> = (0..knots.len())
        .map(|i| {
            let s = i as f64 / (knots.len() - 1) as f64;
            Vector2::new(4.0 * s - 2.0, (5.0 * s).sin())
        })
        .collect();
    let quintic = BSplineCurve::new(knots, control).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let arc: Vec<Vector2<f64>> = (0..2000)
        .map(|_| {
            let u: f64 = rng.random_range(-0.05..1.05);
            let x = quintic.eval(u.clamp(0.0, 1.0)).x;
            x + Vector2::new(rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.2))
        })
        .collect();
    let gpu = GpuFootPoints::new(ctx.clone(), &arc).unwrap();
    compare("open quintic", &gpu, &quintic, &arc);

    // A closed cubic space curve (a trefoil-like loop), 3D points around it.
    let ctrl: Vec<Vector3<f64>> = (0..12)
        .map(|i| {
            let t = TAU * i as f64 / 12.0;
            Vector3::new(
                t.cos() + 2.0 * (2.0 * t).cos(),
                t.sin() - 2.0 * (2.0 * t).sin(),
                (3.0 * t).sin(),
            )
        })
        .collect();
    let loop3 = BSplineCurve::new(KnotVector::periodic_uniform(12, 3).unwrap(), ctrl).unwrap();
    let cloud: Vec<Vector3<f64>> = (0..2000)
        .map(|_| {
            let u: f64 = rng.random_range(0.0..1.0);
            let (lo, hi) = loop3.knots.domain();
            loop3.eval(lo + u * (hi - lo)).x
                + Vector3::new(
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                )
        })
        .collect();
    let gpu = GpuFootPoints::new(ctx, &cloud).unwrap();
    compare("closed space curve", &gpu, &loop3, &cloud);
}

#[test]
fn split_points_give_the_same_records() {
    let Some(ctx) = gpu_common::gpu("split_points_give_the_same_records") else {
        return;
    };
    let pts = ellipse(1000, 0.1, 4);
    let curve = init::circle(Vector2::new(10.0, -5.0), 1.5, 12, 3).unwrap();
    let whole = GpuFootPoints::new(ctx.clone(), &pts)
        .unwrap()
        .records(&curve, Method::Sdm, 16)
        .unwrap();
    // 64 records per binding: 16 dispatches.
    let small = ctx.with_storage_binding_limit(64 * 96);
    let split = GpuFootPoints::new(small, &pts)
        .unwrap()
        .records(&curve, Method::Sdm, 16)
        .unwrap();
    assert_eq!(
        bytemuck::cast_slice::<_, u8>(&whole),
        bytemuck::cast_slice::<_, u8>(&split)
    );
}

#[test]
fn a_fit_on_the_gpu_equals_the_fit_on_the_cpu() {
    let Some(_) = gpu_common::gpu("a_fit_on_the_gpu_equals_the_fit_on_the_cpu") else {
        return;
    };
    // The acceptance fit of tests/fit.rs (noisy ellipse, 16 control points, from a circle of
    // radius 3), and an outer boundary of a band.
    let noisy = ellipse(500, 0.02, 5);
    let band = ellipse(800, 0.1, 6);
    let centre = Vector2::new(10.0, -5.0);
    for (name, pts, opts) in [
        ("sdm", &noisy, FitOptions::default().max_iterations(10)),
        (
            "outer boundary",
            &band,
            FitOptions::default().enclose(Some(Enclose::Outer)),
        ),
    ] {
        let start = init::circle(centre, 3.0, 16, 3).unwrap();
        let cpu = fit::fit_curve(pts, &start, &[], &opts).unwrap();
        let gpu =
            fit::fit_curve(pts, &start, &[], &opts.clone().backend(BackendChoice::Gpu)).unwrap();
        assert_eq!(cpu.backend.kind, "cpu");
        assert_eq!(gpu.backend.kind, "gpu", "{:?}", gpu.backend);
        assert!(gpu.backend.adapter.is_some());
        assert_eq!(gpu.history.len(), cpu.history.len(), "{name}: steps");
        for (a, b) in gpu.history.iter().zip(&cpu.history) {
            let rel = (a.rms_distance - b.rms_distance).abs() / b.rms_distance;
            assert!(
                rel <= 1e-9,
                "{name}: rms {} vs {}",
                a.rms_distance,
                b.rms_distance
            );
            assert!(
                (a.enclose_violation - b.enclose_violation).abs() <= 1e-9,
                "{name}: violation {} vs {}",
                a.enclose_violation,
                b.enclose_violation
            );
        }
        let gap = gpu
            .curve
            .control
            .iter()
            .zip(&cpu.curve.control)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(gap <= 1e-8, "{name}: control points differ by {gap}");
        eprintln!(
            "{name}: {} steps, rms {:.6} on both backends, control points within {gap:.1e}",
            gpu.history.len() - 1,
            gpu.history.last().unwrap().rms_distance
        );
    }
}

#[test]
fn surfaces_refuse_the_gpu_and_say_why() {
    let pts: Vec<Vector3<f64>> = (0..400)
        .map(|i| {
            let (x, y) = ((i % 20) as f64 / 10.0 - 1.0, (i / 20) as f64 / 10.0 - 1.0);
            Vector3::new(x, y, 0.1 * x * y)
        })
        .collect();
    let patch = init::plane_patch(&pts, 4, 4, 3).unwrap();
    let e = fit::fit_surface(
        &pts,
        &patch,
        &[],
        &FitOptions::default().backend(BackendChoice::Gpu),
    )
    .unwrap_err();
    assert!(e.to_string().contains("curves only"), "{e}");
    let auto = fit::fit_surface(
        &pts,
        &patch,
        &[],
        &FitOptions::default().backend(BackendChoice::Auto),
    )
    .unwrap();
    assert_eq!(auto.backend.kind, "cpu");
    assert!(auto.backend.fallback.unwrap().contains("curves only"));
}

#[test]
fn the_cli_fits_on_the_gpu_when_asked_and_says_so() {
    let Some(_) = gpu_common::gpu("the_cli_fits_on_the_gpu_when_asked_and_says_so") else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("d2reg_gpu_fit_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let xy = dir.join("ellipse.xy");
    let text: String = ellipse(500, 0.02, 7)
        .iter()
        .map(|p| format!("{} {}\n", p.x, p.y))
        .collect();
    std::fs::write(&xy, text).unwrap();
    let run = |backend: &str| -> serde_json::Value {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_d2reg"))
            .args(["fit", "curve"])
            .arg(&xy)
            .args(["--closed", "--backend", backend, "--json", "-"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let (gpu, cpu) = (run("gpu"), run("cpu"));
    assert_eq!(gpu["backend"]["kind"], "gpu", "{}", gpu["backend"]);
    assert_eq!(cpu["backend"]["kind"], "cpu");
    let (a, b) = (
        gpu["rms_distance"].as_f64().unwrap(),
        cpu["rms_distance"].as_f64().unwrap(),
    );
    assert!((a - b).abs() <= 1e-9 * b, "rms {a} (gpu) vs {b} (cpu)");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_gpu_failure_mid_fit_finishes_on_the_cpu_and_says_so() {
    use d2reg::gpu::testing::{clear_fault, faults_fired, inject_fault, Fault};
    let Some(_) = gpu_common::gpu("a_gpu_failure_mid_fit_finishes_on_the_cpu_and_says_so") else {
        return;
    };
    let pts = ellipse(500, 0.02, 8);
    let start = init::circle(Vector2::new(10.0, -5.0), 3.0, 16, 3).unwrap();
    let opts = FitOptions::default().max_iterations(6);
    let cpu = fit::fit_curve(&pts, &start, &[], &opts).unwrap();
    // The first foot-point pass runs on the GPU, a later submission runs out of memory.
    let fired = faults_fired();
    inject_fault(Fault::OutOfMemory, 3);
    let gpu = fit::fit_curve(&pts, &start, &[], &opts.clone().backend(BackendChoice::Gpu));
    let unfired = clear_fault();
    let gpu = gpu.unwrap();
    assert!(
        unfired.is_none() && faults_fired() == fired + 1,
        "the fault did not fire"
    );
    assert_eq!(gpu.backend.kind, "cpu", "{:?}", gpu.backend);
    let why = gpu.backend.fallback.as_deref().unwrap_or("");
    assert!(
        why.contains("GPU failed") && why.contains("memory"),
        "{why}"
    );
    // The same fit as on the CPU throughout (the GPU's passes are polished to the CPU's).
    assert_eq!(gpu.history.len(), cpu.history.len());
    let (a, b) = (
        gpu.history.last().unwrap().rms_distance,
        cpu.history.last().unwrap().rms_distance,
    );
    assert!((a - b).abs() <= 1e-9 * b, "rms {a} vs {b}");
}
