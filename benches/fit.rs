//! Curve and surface fitting steps, and the dual active-set QP against Clarabel on the QPs the
//! fits produce. Also writes those QPs as JSON to `target/fit_qps/` for
//! `benches/peers/qp_peers.py` (Python quadprog and Clarabel on the same problems).
//! Run: `cargo bench --bench fit -- --warm-up-time 1 --measurement-time 3`

#[path = "../tests/clarabel_qp/mod.rs"]
mod clarabel_qp;

use std::f64::consts::TAU;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use d2reg::fit::{self, init, Enclose, FitOptions, Method};
use d2reg::qp::{self, OwnedQp, QpOptions};
use nalgebra::{Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn pool(n: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .expect("thread pool")
}

fn ellipse_noisy(count: usize, sigma: f64, seed: u64) -> Vec<Vector2<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let t: f64 = rng.random_range(0.0..TAU);
            let n = Vector2::new(t.cos(), 2.0 * t.sin()).normalize();
            let s: f64 = rng.random_range(-1.0..1.0);
            Vector2::new(2.0 * t.cos(), t.sin()) + n * (sigma * s)
        })
        .collect()
}

fn band(count: usize, seed: u64) -> Vec<Vector2<f64>> {
    ellipse_noisy(count, 0.1, seed)
}

/// One SDM step on 10,000 points with 64 control points: `fit_curve` with one step minus
/// `fit_curve` with none (which computes the foot points once) is the cost of the first step
/// (foot points, terms, assembly, solve, and the fit's second set of foot-point records, whose
/// fresh pages fault in once per fit); `(5 steps − 1 step) / 4` is the cost of each further
/// step of a long fit, which reuses memory the first step touched.
fn bench_curve_step(c: &mut Criterion) {
    let pts = ellipse_noisy(10_000, 0.02, 1);
    // Start from a converged fit, as the loop's later steps are.
    // Start one step into the fit from a circle: the next step is accepted at once (on a
    // converged curve every trial is rejected and the step control retries with growing μ).
    let start = init::circle(Vector2::zeros(), 3.0, 64, 3).unwrap();
    let opts = FitOptions::default().max_iterations(1);
    let warm = fit::fit_curve(&pts, &start, &[], &opts).unwrap().curve;
    let check = fit::fit_curve(
        &pts,
        &warm,
        &[],
        &FitOptions::default().max_iterations(1).tolerance(0.0),
    )
    .unwrap();
    eprintln!(
        "curve step: trials {}, rms {:.5} -> {:.5}",
        check.history[1].trials, check.history[0].rms_distance, check.history[1].rms_distance
    );
    let mut g = c.benchmark_group("fit_curve_10k_64");
    for threads in [1, 2] {
        let p = pool(threads);
        for steps in [0usize, 1, 5] {
            let o = FitOptions::default().max_iterations(steps).tolerance(0.0);
            g.bench_with_input(
                BenchmarkId::new(format!("sdm_{steps}_steps"), threads),
                &threads,
                |b, _| b.iter(|| p.install(|| fit::fit_curve(&pts, &warm, &[], &o).unwrap())),
            );
        }
    }
    g.finish();
}

/// The foot-point pass alone on 10,000 points and 64 control points: the CPU pass (2 threads)
/// against the GPU stage (`fit::gpu`, on whatever adapter `GpuContext::shared` finds: lavapipe
/// here), raw f32 records and polished as the fitting loop uses them (one SDM step with
/// `backend = Gpu`, minus none, as in `bench_curve_step`).
fn bench_foot_points(c: &mut Criterion) {
    let pts = ellipse_noisy(10_000, 0.02, 1);
    let start = init::circle(Vector2::zeros(), 3.0, 64, 3).unwrap();
    let warm = fit::fit_curve(&pts, &start, &[], &FitOptions::default().max_iterations(1))
        .unwrap()
        .curve;
    let mut g = c.benchmark_group("foot_points_10k_64");
    let p = pool(2);
    g.bench_function("cpu_2_threads", |b| {
        b.iter(|| p.install(|| fit::curve_foot_forms(&warm, &pts, Method::Sdm, 16)))
    });
    #[cfg(feature = "gpu")]
    match d2reg::gpu::GpuContext::shared() {
        Ok(ctx) => {
            eprintln!("foot points on the GPU: {}", ctx.adapter_report().name);
            let stage = fit::gpu::GpuFootPoints::new(ctx, &pts).unwrap();
            g.bench_function("gpu_records", |b| {
                b.iter(|| stage.records(&warm, Method::Sdm, 16).unwrap())
            });
            for steps in [0usize, 1] {
                let o = FitOptions::default()
                    .max_iterations(steps)
                    .tolerance(0.0)
                    .backend(d2reg::BackendChoice::Gpu);
                g.bench_function(format!("gpu_fit_sdm_{steps}_steps_2_threads"), |b| {
                    b.iter(|| p.install(|| fit::fit_curve(&pts, &warm, &[], &o).unwrap()))
                });
            }
        }
        Err(e) => eprintln!("foot_points_10k_64: no GPU adapter, GPU rows skipped: {e}"),
    }
    g.finish();
}

fn wave(count: usize, seed: u64) -> Vec<Vector3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let (x, y): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let n: f64 = rng.random_range(-0.005..0.005);
            Vector3::new(x, y, 0.3 * (2.0 * x).sin() * (2.0 * y).cos() + n)
        })
        .collect()
}

/// One SDM surface step, 16 x 16 control net, 50,000 points (as for curves).
fn bench_surface_step(c: &mut Criterion) {
    let pts = wave(50_000, 2);
    let patch = init::plane_patch(&pts, 16, 16, 3).unwrap();
    let warm = fit::fit_surface(&pts, &patch, &[], &FitOptions::default().max_iterations(1))
        .unwrap()
        .surface;
    let mut g = c.benchmark_group("fit_surface_50k_16x16");
    g.sample_size(10);
    let p = pool(2);
    for steps in [0usize, 1] {
        let o = FitOptions::default().max_iterations(steps).tolerance(0.0);
        g.bench_function(format!("sdm_{steps}_steps_2_threads"), |b| {
            b.iter(|| p.install(|| fit::fit_surface(&pts, &warm, &[], &o).unwrap()))
        });
    }
    g.finish();
}

/// The first constrained step's QP of an outer-boundary fit (after the unconstrained warm-up:
/// a fit that converged without constraints).
fn fit_qp(ctrl: usize, count: usize) -> OwnedQp {
    let pts = band(count, 4);
    let start = init::circle(Vector2::zeros(), 3.0, ctrl, 3).unwrap();
    let near = fit::fit_curve(&pts, &start, &[], &FitOptions::default().max_iterations(4))
        .unwrap()
        .curve;
    let opts = FitOptions::default()
        .enclose(Some(Enclose::Outer))
        .method(Method::Sdm);
    fit::curve_step_qp(&pts, &near, &[], &opts).unwrap()
}

/// Clarabel at its default tolerances (1e-8): the comparison of speed is at its usual accuracy.
fn clarabel_solve(q: &qp::Qp<'_>) -> Vec<f64> {
    clarabel_qp::solve(q.n, q.h, q.g, q.a, q.b, None).0
}

fn bench_qp(c: &mut Criterion) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fit_qps");
    let _ = std::fs::create_dir_all(&dir);
    let mut g = c.benchmark_group("qp");
    for (ctrl, count) in [(16usize, 500usize), (16, 800), (50, 5000)] {
        let owned = fit_qp(ctrl, count);
        let q = owned.as_qp();
        let name = format!("n{}_m{}", q.n, q.m());
        let _ = std::fs::write(
            dir.join(format!("{name}.json")),
            serde_json::to_vec(&owned).unwrap(),
        );
        let ours = qp::solve(&q, &QpOptions::default()).unwrap();
        let theirs = clarabel_solve(&q);
        let diff = ours
            .x
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "{name}: {} active, {} iterations; |x - x_clarabel| = {diff:e} (Clarabel at its \
             default 1e-8 tolerances)",
            ours.active.len(),
            ours.iterations
        );
        g.bench_function(BenchmarkId::new("goldfarb_idnani", &name), |b| {
            b.iter(|| qp::solve(&q, &QpOptions::default()).unwrap())
        });
        g.bench_function(BenchmarkId::new("clarabel", &name), |b| {
            b.iter(|| clarabel_solve(&q))
        });
    }
    g.finish();
}

criterion_group!(
    benches,
    bench_curve_step,
    bench_foot_points,
    bench_surface_step,
    bench_qp
);
criterion_main!(benches);
