//! Parity of every GPU stage with its CPU twin, on random inputs and on a real LiDAR scan, and
//! of whole registrations run on either backend.

mod gpu_common;

use std::sync::Arc;

use d2reg::backend::Backend;
use d2reg::cpu::linearize::{self, LinearSystem, LinearizeParams};
use d2reg::cpu::CpuBackend;
use d2reg::field::{FieldOptions, Model, SquaredDistanceField};
use d2reg::gpu::{GpuBackend, GpuContext};
use d2reg::metric::{Metric, RobustKernel};
use d2reg::{se3, Curvature, PointCloud};
use glam::{DVec3, Vec3};
use nalgebra::{Isometry3, Vector6};
use rand::{Rng, SeedableRng};

const KERNELS: [RobustKernel; 5] = [
    RobustKernel::None,
    RobustKernel::Huber,
    RobustKernel::Tukey,
    RobustKernel::Cauchy,
    RobustKernel::GemanMcClure,
];

/// Curvatures `k1`, `k2` in some tangent frame of the unit normal `n`.
fn frame(n: Vec3, k1: f32, k2: f32) -> Curvature {
    let t = n.any_orthonormal_vector();
    Curvature {
        k1,
        k2,
        e1: t.to_array(),
        e2: n.cross(t).to_array(),
    }
}

/// The model of points with these normals and curvature frames.
fn model_of(pts: Vec<Vec3>, normals: Vec<Vec3>, curv: Vec<Curvature>) -> Arc<Model> {
    let mut c = PointCloud::new(DVec3::ZERO, pts).unwrap();
    c.set_normals(Some(normals)).unwrap();
    c.set_curvatures(Some(curv)).unwrap();
    Arc::new(Model::from_cloud(&c).unwrap())
}

/// A wavy surface z = 0.1 sin(3x) cos(2y) with analytic normals and random curvature frames,
/// plus a few points off the surface.
fn wavy_model(seed: u64) -> Arc<Model> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut pts = Vec::new();
    let mut normals = Vec::new();
    let mut curv = Vec::new();
    for _ in 0..6000 {
        let (x, y) = (
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
        );
        let z = 0.1 * (3.0 * x).sin() * (2.0 * y).cos();
        let zx = 0.3 * (3.0 * x).cos() * (2.0 * y).cos();
        let zy = -0.2 * (3.0 * x).sin() * (2.0 * y).sin();
        let n = Vec3::new(-zx, -zy, 1.0).normalize();
        pts.push(Vec3::new(x, y, z));
        normals.push(n);
        curv.push(frame(
            n,
            rng.random_range(-5.0..5.0),
            rng.random_range(-5.0..5.0),
        ));
    }
    model_of(pts, normals, curv)
}

fn data_near(model: &Model, n: usize, noise: f32, seed: u64) -> Vec<Vec3> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let m = &model.points[rng.random_range(0..model.points.len())];
            Vec3::from(m.p)
                + Vec3::new(
                    rng.random_range(-noise..noise),
                    rng.random_range(-noise..noise),
                    rng.random_range(-noise..noise),
                )
        })
        .collect()
}

fn random_pose(rng: &mut impl Rng, rot: f64, tr: f64) -> Isometry3<f64> {
    se3::exp(&Vector6::from_fn(|i, _| {
        let s = if i < 3 { rot } else { tr };
        rng.random_range(-s..s)
    }))
}

/// GPU and CPU systems agree to what f32 per-point arithmetic and f32 partial sums allow.
/// Inlier counts may differ by the few points that sit on a cell or distance boundary, where
/// a last-bit difference in `R q + t` (fused multiply-adds on the GPU) flips the decision.
fn assert_systems_close(gpu: &LinearSystem, cpu: &LinearSystem, what: &str) {
    let n = cpu.inliers.max(1) as f64;
    let flips = gpu.inliers.abs_diff(cpu.inliers) as f64;
    assert!(
        flips <= 2.0 + 1e-4 * n,
        "{what}: inliers gpu {} cpu {}",
        gpu.inliers,
        cpu.inliers
    );
    // Each flipped point moves a sum by at most one point's contribution; allow that plus
    // f32 rounding.
    let tol = |scale: f64| (2e-5 + 3.0 * flips / n) * scale + 1e-9;
    let hs = cpu.h.abs().max();
    assert!(
        (gpu.h - cpu.h).abs().max() <= tol(hs),
        "{what}: H differs\n{}\n{}",
        gpu.h,
        cpu.h
    );
    // Entry by entry against its own scale √(H_ii H_jj) too: on data far from the centroid
    // (the LiDAR scan, 10-20 m) the rotation block dwarfs the translation block, which the
    // bound above would then hold only to about a percent.
    for i in 0..6 {
        for j in 0..6 {
            let scale = (cpu.h[(i, i)] * cpu.h[(j, j)]).sqrt();
            let d = (gpu.h[(i, j)] - cpu.h[(i, j)]).abs();
            assert!(
                d <= tol(scale) + 1e-6 * tol(hs),
                "{what}: H[{i},{j}] differs by {d:e} (scale {scale:e})\n{}\n{}",
                gpu.h,
                cpu.h
            );
        }
    }
    let bs = cpu.b.abs().max().max(1e-3 * hs);
    assert!(
        (gpu.b - cpu.b).abs().max() <= tol(bs),
        "{what}: b differs {} vs {}",
        gpu.b,
        cpu.b
    );
    assert!(
        (gpu.cost - cpu.cost).abs() <= tol(cpu.cost.abs()),
        "{what}: cost {} vs {}",
        gpu.cost,
        cpu.cost
    );
    assert!(
        (gpu.sq_dist - cpu.sq_dist).abs() <= tol(cpu.sq_dist.abs()),
        "{what}: sq_dist {} vs {}",
        gpu.sq_dist,
        cpu.sq_dist
    );
}

fn wavy_field(model: Arc<Model>) -> SquaredDistanceField {
    SquaredDistanceField::build(
        model,
        &FieldOptions {
            cell: 0.02,
            band: 0.1,
            max_bytes: 1 << 30,
        },
    )
    .unwrap()
}

#[test]
fn linearize_matches_cpu_for_every_metric_and_kernel() {
    let Some(ctx) = gpu_common::gpu("linearize_parity") else {
        return;
    };
    let model = wavy_model(1);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 20_000, 0.02, 2);
    let mut gpu = GpuBackend::new(ctx);
    gpu.set_data(&data).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for metric in Metric::ALL {
        for kernel in KERNELS {
            for _ in 0..2 {
                let pose = random_pose(&mut rng, 0.02, 0.02);
                let p = LinearizeParams::new(&pose, 0.08, metric, kernel, 0.03, data.len() as u32);
                let cpu = linearize::linearize(&field, &data, &p);
                assert!(
                    cpu.inliers > 10_000,
                    "{metric} {kernel:?}: {} inliers",
                    cpu.inliers
                );
                let g = gpu.linearize(&field, &p).unwrap();
                assert_systems_close(&g, &cpu, &format!("{metric} {kernel:?}"));
            }
        }
    }
}

#[test]
fn both_reductions_match_cpu() {
    // The subgroup and the tree reductions are separate shader modules; run each one that the
    // device supports by hiding subgroups behind a second context on the same device.
    let Some(ctx) = gpu_common::gpu("reductions") else {
        return;
    };
    let model = wavy_model(4);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 30_000, 0.01, 5);
    let p = LinearizeParams::new(
        &Isometry3::identity(),
        0.05,
        Metric::Plane,
        d2reg::RobustKernel::Huber,
        0.01,
        data.len() as u32,
    );
    let cpu = linearize::linearize(&field, &data, &p);
    let tree_ctx = GpuContext::from_device(ctx.device(), ctx.queue(), None)
        .unwrap()
        .without_subgroups();
    assert!(!tree_ctx.has_subgroups());
    // Where the tests must run on a GPU (CI's lavapipe has subgroups), the default leg is the
    // subgroup one: otherwise both legs would run the tree and this test would test one path.
    if d2reg::gpu::testing::gpu_required() {
        assert!(ctx.has_subgroups(), "the required adapter has no subgroups");
    }
    let norms = linearize::residual_norms(&field, &data, &p);
    for (name, c) in [("default", ctx.clone()), ("tree", tree_ctx)] {
        for ppt in [None, Some(1), Some(7), Some(64)] {
            let mut gpu = GpuBackend::new(c.clone());
            gpu.set_points_per_thread(ppt);
            gpu.set_data(&data).unwrap();
            let g = gpu.linearize(&field, &p).unwrap();
            assert_systems_close(&g, &cpu, &format!("{name} reduction, ppt {ppt:?}"));
            assert_norms_close(&gpu.residual_norms(&field, &p).unwrap(), &norms);
        }
    }
}

#[test]
fn data_larger_than_a_storage_binding_is_split_by_the_limit() {
    // The limit-driven path (as 10M points meet lavapipe's 128 MiB), not the test cap: 50,001
    // points of 16 bytes in 320 KiB bindings are 20,480 points (80 workgroups of 256) per
    // chunk, so 3 chunks. (The field's 1 MB of cells fits the 4 bindings it may split over.)
    let Some(ctx) = gpu_common::gpu("binding_limit_chunks") else {
        return;
    };
    let model = wavy_model(6);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 50_001, 0.02, 8);
    let mut gpu = GpuBackend::new(ctx.with_storage_binding_limit(320 << 10));
    gpu.set_data(&data).unwrap();
    assert_eq!(gpu.data_chunks(), 3);
    let mut whole = GpuBackend::new(ctx);
    whole.set_data(&data).unwrap();
    assert_eq!(whole.data_chunks(), 1);
    for metric in [Metric::Plane, Metric::Quadric] {
        let p = LinearizeParams::new(
            &Isometry3::identity(),
            0.08,
            metric,
            d2reg::RobustKernel::None,
            1.0,
            data.len() as u32,
        );
        let cpu = linearize::linearize(&field, &data, &p);
        assert_systems_close(&gpu.linearize(&field, &p).unwrap(), &cpu, "3 chunks");
        assert_norms_close(
            &gpu.residual_norms(&field, &p).unwrap(),
            &linearize::residual_norms(&field, &data, &p),
        );
    }
}

#[test]
fn chunked_data_matches_unchunked() {
    let Some(ctx) = gpu_common::gpu("chunked") else {
        return;
    };
    let model = wavy_model(6);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 10_001, 0.02, 7);
    let p = LinearizeParams::new(
        &Isometry3::identity(),
        0.08,
        Metric::Quadric,
        d2reg::RobustKernel::None,
        1.0,
        data.len() as u32,
    );
    let cpu = linearize::linearize(&field, &data, &p);
    let mut gpu = GpuBackend::new(ctx);
    gpu.set_max_chunk_points(Some(3000));
    gpu.set_data(&data).unwrap();
    assert_systems_close(&gpu.linearize(&field, &p).unwrap(), &cpu, "4 chunks");
    let norms = gpu.residual_norms(&field, &p).unwrap();
    let cpu_norms = linearize::residual_norms(&field, &data, &p);
    assert_norms_close(&norms, &cpu_norms);
}

#[test]
fn a_data_subset_matches_cpu_on_the_same_prefix() {
    // The coarse stages linearize the leading subset of the data: the GPU sorts and chunks the
    // subset and the rest separately, so both point counts must match the CPU twin on the same
    // points, in several chunks each, and any other count is refused.
    let Some(ctx) = gpu_common::gpu("subset") else {
        return;
    };
    let model = wavy_model(21);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 10_001, 0.02, 22);
    let subset = 3_337;
    let mut gpu = GpuBackend::new(ctx);
    gpu.set_max_chunk_points(Some(1500));
    gpu.set_data_with_subset(&data, subset).unwrap();
    let pose = Isometry3::from_parts(
        nalgebra::Translation3::new(0.01, -0.005, 0.002),
        nalgebra::UnitQuaternion::from_euler_angles(0.01, 0.0, -0.01),
    );
    for n in [subset, data.len()] {
        let p = LinearizeParams::new(
            &pose,
            0.08,
            Metric::Plane,
            d2reg::RobustKernel::None,
            1.0,
            n as u32,
        );
        let cpu = linearize::linearize(&field, &data[..n], &p);
        assert!(
            cpu.inliers as usize > n / 2,
            "{} of {n} matched",
            cpu.inliers
        );
        assert_systems_close(&gpu.linearize(&field, &p).unwrap(), &cpu, "subset");
        let norms = gpu.residual_norms(&field, &p).unwrap();
        assert_norms_close(&norms, &linearize::residual_norms(&field, &data[..n], &p));
        let batch = gpu.linearize_batch(&field, &[p, p]).unwrap();
        assert_systems_close(&batch[1], &cpu, "subset, batched");
    }
    let p = LinearizeParams::new(
        &pose,
        0.08,
        Metric::Plane,
        d2reg::RobustKernel::None,
        1.0,
        5_000,
    );
    assert!(gpu.linearize(&field, &p).is_err());
    assert!(gpu.residual_norms(&field, &p).is_err());
    // One batch, two point counts: refused (one dispatch covers one set of chunks).
    let all = LinearizeParams::new(
        &pose,
        0.08,
        Metric::Plane,
        d2reg::RobustKernel::None,
        1.0,
        10_001,
    );
    let sub = LinearizeParams::new(
        &pose,
        0.08,
        Metric::Plane,
        d2reg::RobustKernel::None,
        1.0,
        subset as u32,
    );
    assert!(gpu.linearize_batch(&field, &[all, sub]).is_err());
    assert!(gpu.set_data_with_subset(&data, data.len() + 1).is_err());
}

#[test]
fn second_level_gpu_reduction_matches_cpu() {
    // Many workgroups per pose: the partial rows are summed by reduce.wgsl before read-back.
    let Some(ctx) = gpu_common::gpu("gpu_reduce") else {
        return;
    };
    let model = wavy_model(19);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 20_000, 0.02, 20);
    let p = LinearizeParams::new(
        &Isometry3::identity(),
        0.08,
        Metric::Quadric,
        d2reg::RobustKernel::Tukey,
        0.03,
        data.len() as u32,
    );
    let cpu = linearize::linearize(&field, &data, &p);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
    let moved = LinearizeParams::new(
        &random_pose(&mut rng, 0.02, 0.01),
        0.08,
        Metric::Quadric,
        d2reg::RobustKernel::Tukey,
        0.03,
        data.len() as u32,
    );
    let cpu_moved = linearize::linearize(&field, &data, &moved);
    for chunk_cap in [None, Some(12_000)] {
        let mut gpu = GpuBackend::new(ctx.clone());
        gpu.set_points_per_thread(Some(1));
        gpu.set_gpu_reduce_above(4);
        gpu.set_max_chunk_points(chunk_cap);
        gpu.set_data(&data).unwrap();
        // 79 workgroups > 4 (47 and 32 in two chunks): the GPU reduction path, prepared once
        // and reused by the iterations after the first (another pose, then the first again).
        let what = format!("reduced on the GPU, chunk cap {chunk_cap:?}");
        for (pose, want) in [(&p, &cpu), (&moved, &cpu_moved), (&p, &cpu)] {
            assert_systems_close(&gpu.linearize(&field, pose).unwrap(), want, &what);
            assert_eq!(gpu.gpu_reduced_chunks(), gpu.data_chunks(), "{what}");
            assert_eq!(gpu.scratch_builds(), 1, "{what}: buffers made again");
        }
        assert_eq!(gpu.data_chunks(), if chunk_cap.is_some() { 2 } else { 1 });
    }
    // More workgroups than one reduce group sums (2048 rows): the host adds several groups'
    // sums. 600,000 points at one point per invocation are 2344 workgroups, 2 reduce groups.
    let big = data_near(&model, 600_000, 0.02, 22);
    let p = LinearizeParams::new(
        &Isometry3::identity(),
        0.08,
        Metric::Plane,
        d2reg::RobustKernel::None,
        1.0,
        big.len() as u32,
    );
    let mut gpu = GpuBackend::new(ctx);
    gpu.set_points_per_thread(Some(1));
    gpu.set_gpu_reduce_above(4);
    gpu.set_data(&big).unwrap();
    let g = gpu.linearize(&field, &p).unwrap();
    assert_eq!(gpu.gpu_reduced_chunks(), 1, "reduced on the GPU");
    assert_systems_close(
        &g,
        &linearize::linearize(&field, &big, &p),
        "2 reduce groups",
    );
}

fn assert_norms_close(gpu: &[f32], cpu: &[f32]) {
    assert_eq!(gpu.len(), cpu.len());
    let mut flips = 0;
    for (i, (&g, &c)) in gpu.iter().zip(cpu).enumerate() {
        if (g < 0.0) != (c < 0.0) {
            flips += 1;
            continue;
        }
        assert!(
            (g - c).abs() <= 1e-5 * c.abs().max(1e-2),
            "point {i}: gpu {g} cpu {c}"
        );
    }
    assert!(
        flips <= 2 + cpu.len() / 10_000,
        "{flips} points changed correspondence"
    );
}

#[test]
fn residual_norms_match_cpu_in_the_callers_order() {
    let Some(ctx) = gpu_common::gpu("residual_norms") else {
        return;
    };
    let model = wavy_model(8);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 15_000, 0.05, 9);
    let mut gpu = GpuBackend::new(ctx);
    gpu.set_data(&data).unwrap();
    for metric in Metric::ALL {
        let p = LinearizeParams::new(
            &Isometry3::identity(),
            0.03,
            metric,
            d2reg::RobustKernel::None,
            1.0,
            data.len() as u32,
        );
        let g = gpu.residual_norms(&field, &p).unwrap();
        let c = linearize::residual_norms(&field, &data, &p);
        assert!(
            c.iter().filter(|&&v| v < 0.0).count() > 100,
            "some points must be rejected"
        );
        assert_norms_close(&g, &c);
    }
}

#[test]
fn batched_hypotheses_match_one_by_one() {
    let Some(ctx) = gpu_common::gpu("batched") else {
        return;
    };
    let model = wavy_model(10);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 12_000, 0.02, 11);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let poses: Vec<LinearizeParams> = (0..17)
        .map(|_| {
            let t = random_pose(&mut rng, 0.05, 0.05);
            LinearizeParams::new(
                &t,
                0.08,
                Metric::Quadric,
                d2reg::RobustKernel::Cauchy,
                0.02,
                data.len() as u32,
            )
        })
        .collect();
    let mut gpu = GpuBackend::new(ctx);
    // One point per invocation: 47 workgroups per pose, so that a mix-up of the pose and
    // group indices of the partial sums shows (at one group per pose, the default on a CPU
    // adapter, the two layouts coincide).
    gpu.set_points_per_thread(Some(1));
    gpu.set_data(&data).unwrap();
    let batch = gpu.linearize_hypotheses(&field, &poses).unwrap();
    assert_eq!(batch.len(), poses.len());
    for (i, (g, p)) in batch.iter().zip(&poses).enumerate() {
        let cpu = linearize::linearize(&field, &data, p);
        assert_systems_close(g, &cpu, &format!("hypothesis {i}"));
    }
    // Distinct poses give distinct systems: the K accumulators are not mixed up.
    assert!(batch.windows(2).all(|w| w[0].cost != w[1].cost));
}

/// GPU and CPU fields agree cell by cell, except where two model points are (nearly) equally
/// far from a cell centre, and then the chosen points are equally far.
fn assert_fields_match(g: &SquaredDistanceField, c: &SquaredDistanceField) {
    assert_eq!(g.grid, c.grid);
    assert_eq!(g.top, c.top);
    assert_eq!(g.cells.len(), c.cells.len());
    let mut differ = 0;
    for (slot, (gb, cb)) in g.cells.chunks(512).zip(c.cells.chunks(512)).enumerate() {
        for (local, (&gi, &ci)) in gb.iter().zip(cb).enumerate() {
            if gi == ci {
                continue;
            }
            differ += 1;
            let brick = c.top.iter().position(|&s| s == slot as u32).unwrap() as u32;
            let grid = &c.grid;
            let l = local as u32;
            let cell = [
                (brick % grid.bricks[0]) * 8 + l % 8,
                ((brick / grid.bricks[0]) % grid.bricks[1]) * 8 + (l / 8) % 8,
                (brick / (grid.bricks[0] * grid.bricks[1])) * 8 + l / 64,
            ];
            let centre = grid.cell_center(cell);
            let d = |i: u32| -> f32 {
                if i == u32::MAX {
                    grid.band() * grid.band()
                } else {
                    Vec3::from(c.model.points[i as usize].p).distance_squared(centre)
                }
            };
            assert!(
                (d(gi) - d(ci)).abs() <= 1e-6 * d(ci).max(grid.cell * grid.cell),
                "cell {cell:?}: gpu {gi} at {} vs cpu {ci} at {}",
                d(gi),
                d(ci)
            );
        }
    }
    assert!(differ * 10_000 <= c.cells.len(), "{differ} cells differ");
}

#[test]
fn field_build_matches_cpu() {
    let Some(ctx) = gpu_common::gpu("field_build") else {
        return;
    };
    let mut gpu = GpuBackend::new(ctx);
    // On a CPU adapter (lavapipe, as in CI) `build_field` would use the CPU twin and compare
    // it with itself: the shader is asked for explicitly, and counted.
    gpu.set_field_build_on_gpu(true);
    for (seed, cell, band) in [(13u64, 0.02f32, 0.06f32), (14, 0.05, 0.3), (15, 0.01, 0.01)] {
        let model = wavy_model(seed);
        let opts = FieldOptions {
            cell,
            band,
            max_bytes: 1 << 30,
        };
        let c = SquaredDistanceField::build(model.clone(), &opts).unwrap();
        let builds = gpu.gpu_field_builds();
        let g = gpu.build_field(model, &opts).unwrap();
        assert_eq!(
            gpu.gpu_field_builds(),
            builds + 1,
            "built by field_build.wgsl"
        );
        assert!(c.allocated_bricks() > 0);
        assert_fields_match(&g, &c);
    }
}

#[test]
fn dispatches_wrapped_into_two_dimensions_match_cpu() {
    // With at most 3 workgroups per dimension every stage wraps its workgroups into rows
    // (wg.y * groups + wg.x) or, for batched poses, into several dispatches: the field build
    // (5 bricks per dispatch: 3 groups by 2 rows), linearize (more points per invocation),
    // the residual norms (47 blocks: 3 groups by 16 rows) and 5 hypotheses (batches of 3
    // and 2). A device reaches these paths only past 16.7M points in one chunk.
    let Some(ctx) = gpu_common::gpu("wrapped_dispatches") else {
        return;
    };
    let model = wavy_model(10);
    let field = wavy_field(model.clone());
    let data = data_near(&model, 12_000, 0.02, 11);
    let mut gpu = GpuBackend::new(ctx.with_max_workgroups_per_dimension(3));
    gpu.set_field_build_on_gpu(true);
    gpu.set_field_build_batch(Some(5));
    let opts = FieldOptions {
        cell: 0.02,
        band: 0.06,
        max_bytes: 1 << 30,
    };
    let built = gpu.build_field(model.clone(), &opts).unwrap();
    assert_eq!(gpu.gpu_field_builds(), 1);
    assert_fields_match(
        &built,
        &SquaredDistanceField::build(model.clone(), &opts).unwrap(),
    );
    gpu.set_data(&data).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(27);
    let poses: Vec<LinearizeParams> = (0..5)
        .map(|_| {
            let t = random_pose(&mut rng, 0.05, 0.05);
            LinearizeParams::new(
                &t,
                0.08,
                Metric::Quadric,
                d2reg::RobustKernel::Cauchy,
                0.02,
                data.len() as u32,
            )
        })
        .collect();
    let single = gpu.linearize(&field, &poses[0]).unwrap();
    assert_systems_close(
        &single,
        &linearize::linearize(&field, &data, &poses[0]),
        "single",
    );
    for (i, (g, p)) in gpu
        .linearize_hypotheses(&field, &poses)
        .unwrap()
        .iter()
        .zip(&poses)
        .enumerate()
    {
        assert_systems_close(
            g,
            &linearize::linearize(&field, &data, p),
            &format!("pose {i}"),
        );
    }
    assert_norms_close(
        &gpu.residual_norms(&field, &poses[1]).unwrap(),
        &linearize::residual_norms(&field, &data, &poses[1]),
    );
}

#[test]
fn field_build_in_bounded_dispatches_matches_cpu() {
    // A binding's bricks are built a few per dispatch (a driver's watchdog ends long GPU
    // tasks); each dispatch writes its bricks at its own offset. Three bricks per dispatch,
    // on a field in one binding and on one whose cells span two.
    let Some(ctx) = gpu_common::gpu("field_build_batches") else {
        return;
    };
    let model = wavy_model(22);
    let opts = FieldOptions {
        cell: 0.02,
        band: 0.1,
        max_bytes: 1 << 30,
    };
    let c = SquaredDistanceField::build(model.clone(), &opts).unwrap();
    let bricks = c.allocated_bricks();
    assert!(bricks > 7, "{bricks} bricks");
    let cells_bytes = (bricks * 512 * 4) as u64;
    for limit in [None, Some((cells_bytes / 2).next_multiple_of(512 * 4 * 4))] {
        let ctx = match limit {
            Some(l) => ctx.with_storage_binding_limit(l),
            None => ctx.clone(),
        };
        let mut gpu = GpuBackend::new(ctx);
        gpu.set_field_build_on_gpu(true);
        gpu.set_field_build_batch(Some(3));
        let g = gpu.build_field(model.clone(), &opts).unwrap();
        assert_eq!(gpu.gpu_field_builds(), 1);
        // At least ⌈bricks / 3⌉ dispatches (more where a binding's run does not divide by 3).
        assert!(
            gpu.field_build_dispatches() >= bricks.div_ceil(3),
            "{} dispatches for {bricks} bricks",
            gpu.field_build_dispatches()
        );
        assert_fields_match(&g, &c);
    }
}

fn lidar() -> Option<(Vec<Vec3>, Vec<Vec3>, Isometry3<f64>)> {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/small_gicp/");
    if !std::path::Path::new(dir).exists() {
        assert!(
            !d2reg::gpu::testing::gpu_required(),
            "the GPU tests are required but the scans are missing: {dir}"
        );
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "\n===== SKIPPED: no test data at {dir} =====\n"
        );
        return None;
    }
    let src = gpu_common::read_xyz(&format!("{dir}source.ply"));
    let tgt = gpu_common::read_xyz(&format!("{dir}target.ply"));
    let text = std::fs::read_to_string(format!("{dir}T_target_source.txt")).unwrap();
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    let m = nalgebra::Matrix4::from_row_slice(&v);
    let rot = nalgebra::Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    let t = Isometry3::from_parts(
        nalgebra::Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
    );
    Some((src, tgt, t))
}

#[test]
fn stages_match_cpu_on_a_real_lidar_scan() {
    let Some(ctx) = gpu_common::gpu("lidar_stages") else {
        return;
    };
    let Some((src, tgt, gt)) = lidar() else {
        return;
    };
    let target = gpu_common::cloud(tgt);
    let model = Arc::new(Model::from_cloud(&target).unwrap());
    let opts = FieldOptions {
        cell: 0.25,
        band: 1.0,
        max_bytes: 1 << 30,
    };
    let cpu_field = SquaredDistanceField::build(model.clone(), &opts).unwrap();
    let mut gpu = GpuBackend::new(ctx);
    // The shader, also on a CPU adapter (where `build_field` would use the CPU twin).
    gpu.set_field_build_on_gpu(true);
    let gpu_field = gpu.build_field(model.clone(), &opts).unwrap();
    assert_eq!(gpu.gpu_field_builds(), 1, "built by field_build.wgsl");
    assert_fields_match(&gpu_field, &cpu_field);
    // Data in the field frame at the reference pose: centred source, pose from data to field.
    let center = model.center.as_dvec3();
    let data = src;
    let to_field = Isometry3::translation(-center.x, -center.y, -center.z) * gt;
    gpu.set_data(&data).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(16);
    for _ in 0..3 {
        let pose = random_pose(&mut rng, 0.01, 0.1) * to_field;
        let p = LinearizeParams::new(
            &pose,
            1.0,
            Metric::Point,
            d2reg::RobustKernel::Huber,
            0.3,
            data.len() as u32,
        );
        let cpu = linearize::linearize(&cpu_field, &data, &p);
        assert!(cpu.inliers > 30_000, "{} inliers", cpu.inliers);
        let g = gpu.linearize(&gpu_field, &p).unwrap();
        assert_systems_close(&g, &cpu, "lidar point/huber");
        assert_norms_close(
            &gpu.residual_norms(&gpu_field, &p).unwrap(),
            &linearize::residual_norms(&cpu_field, &data, &p),
        );
    }
}

fn register_both(
    ctx: &GpuContext,
    source: &PointCloud,
    target: &PointCloud,
    opts: &d2reg::RegistrationOptions,
    field_on_gpu: Option<bool>,
) -> (d2reg::Registration, d2reg::Registration) {
    let mut cpu_backend = CpuBackend::new(None).unwrap();
    let cpu = d2reg::register_with(&mut cpu_backend, source, target, opts).unwrap();
    let mut gpu_backend = GpuBackend::new(ctx.clone());
    if let Some(on) = field_on_gpu {
        gpu_backend.set_field_build_on_gpu(on);
    }
    let gpu = d2reg::register_with(&mut gpu_backend, source, target, opts).unwrap();
    assert_eq!(gpu.backend.kind, "gpu");
    // A leg that asks for GPU fields must have built them there: a silent fallback to the CPU
    // twin would make it compare the CPU with itself.
    match field_on_gpu {
        Some(true) => assert!(
            gpu_backend.gpu_field_builds() > 0,
            "no field built on the GPU"
        ),
        Some(false) => assert_eq!(gpu_backend.gpu_field_builds(), 0),
        None => {}
    }
    eprintln!(
        "timings (ms): cpu field {:.0} register {:.0}; gpu (field on gpu: {field_on_gpu:?}) field \
         {:.0} register {:.0}; iterations cpu {} gpu {}",
        cpu.timings.field,
        cpu.timings.register,
        gpu.timings.field,
        gpu.timings.register,
        cpu.iterations,
        gpu.iterations
    );
    // The same iteration counts in nearly all cases: f32 sums in another order may move a
    // stage's stop by an iteration, no more.
    let per_stage = |r: &d2reg::Registration| r.stages.iter().map(|s| s.iterations).collect();
    let (c, g): (Vec<usize>, Vec<usize>) = (per_stage(&cpu), per_stage(&gpu));
    assert!(
        c.len() == g.len() && c.iter().zip(&g).all(|(a, b)| a.abs_diff(*b) <= 1),
        "iterations per stage: cpu {c:?}, gpu {g:?}"
    );
    assert_eq!(cpu.converged, gpu.converged);
    (cpu, gpu)
}

#[test]
fn registration_on_gpu_matches_cpu_on_the_bunny_pairs() {
    // The default metric (the quadric, with normals and curvatures estimated as `register`
    // does) on the Stanford scans, from a perturbed start, against the bun.conf truth.
    let Some(ctx) = gpu_common::gpu("registration_parity_bunny") else {
        return;
    };
    let dir = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny/"
    );
    let read = |n: &str| {
        d2reg::io::read(std::path::Path::new(&format!("{dir}{n}")))
            .unwrap()
            .cloud
    };
    let mut target = read("bun000.ply");
    d2reg::registration::prepare_target(&mut target, Metric::Quadric).unwrap();
    let (lo, hi) = target.bounds().unwrap();
    let extent = (hi - lo).length() as f64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(45);
    for name in ["bun045.ply", "bun315.ply"] {
        let source = read(name);
        let truth = d2reg::funnel::bunny_conf_truth(
            std::path::Path::new(&format!("{dir}bun.conf")),
            name,
            "bun000.ply",
        )
        .unwrap();
        let opts = d2reg::RegistrationOptions::default()
            .initial(random_pose(&mut rng, 0.15, 0.01) * truth);
        let (cpu, gpu) = register_both(&ctx, &source, &target, &opts, None);
        let (rot, tr) = se3::magnitude(&(gpu.transform.inverse() * cpu.transform));
        eprintln!("{name}: gpu vs cpu {rot:.2e} rad {tr:.2e} m (extent {extent:.3} m)");
        assert!(rot <= 1e-4, "{name}: rotation differs by {rot} rad");
        assert!(tr <= 1e-4 * extent, "{name}: translation differs by {tr}");
        let (r_err, t_err) = se3::magnitude(&(truth.inverse() * gpu.transform));
        assert!(
            r_err < 0.25f64.to_radians() && t_err < 5e-4,
            "{name}: gpu result {r_err} rad {t_err} m from the truth"
        );
    }
}

#[test]
fn registration_on_gpu_matches_cpu_on_a_moved_real_scan() {
    // The real LiDAR target against a rigidly moved subsample of itself: the minimum is exact
    // (zero residual), so both backends must land on the same pose.
    let Some(ctx) = gpu_common::gpu("registration_parity_self") else {
        return;
    };
    let Some((_, tgt, _)) = lidar() else { return };
    let target = gpu_common::cloud(tgt.clone());
    let (lo, hi) = target.bounds().unwrap();
    let extent = (hi - lo).length() as f64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(18);
    let motion = random_pose(&mut rng, 0.03, 0.3);
    // source = motion⁻¹ · (every 3rd target point), so T_target_source = motion.
    let inv = motion.inverse();
    let src: Vec<Vec3> = tgt
        .iter()
        .step_by(3)
        .map(|p| {
            let q = inv * nalgebra::Point3::new(p.x as f64, p.y as f64, p.z as f64);
            Vec3::new(q.x as f32, q.y as f32, q.z as f32)
        })
        .collect();
    let source = gpu_common::cloud(src);
    let opts = d2reg::RegistrationOptions::default()
        .metric(Metric::Point)
        .cell(0.1);
    let (cpu, gpu) = register_both(&ctx, &source, &target, &opts, None);
    let (rot, tr) = se3::magnitude(&(gpu.transform.inverse() * cpu.transform));
    eprintln!(
        "moved scan: gpu vs cpu {rot:.2e} rad {tr:.2e} m; its gpu {} cpu {}",
        gpu.iterations, cpu.iterations
    );
    assert!(rot <= 1e-4, "rotation differs by {rot} rad");
    assert!(
        tr <= 1e-4 * extent,
        "translation differs by {tr} (extent {extent})"
    );
    let (re, te) = se3::magnitude(&(motion.inverse() * gpu.transform));
    assert!(
        re < 1e-3 && te < 1e-2,
        "gpu missed the known motion: {re} rad {te} m"
    );
}

#[test]
fn registration_on_gpu_matches_cpu_on_the_real_pair() {
    let Some(ctx) = gpu_common::gpu("registration_parity_pair") else {
        return;
    };
    let Some((src, tgt, gt)) = lidar() else {
        return;
    };
    let source = gpu_common::cloud(src);
    let target = gpu_common::cloud(tgt);
    let (lo, hi) = target.bounds().unwrap();
    let extent = (hi - lo).length() as f64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
    let initial = random_pose(&mut rng, 0.02, 0.2) * gt;
    let opts = d2reg::RegistrationOptions::default()
        .metric(Metric::Point)
        .initial(initial)
        // A fixed 10 cm cell; the quadric test below runs the default cell.
        .cell(0.1);
    // Fields built by the same function on the CPU (the default on a CPU adapter), linearize
    // on the GPU: the strict bound.
    let (cpu, gpu) = register_both(&ctx, &source, &target, &opts, Some(false));
    let (rot, tr) = se3::magnitude(&(gpu.transform.inverse() * cpu.transform));
    eprintln!(
        "real pair, CPU fields: gpu vs cpu {rot:.2e} rad {tr:.2e} m (extent {extent:.1} m); \
         its gpu {} cpu {}",
        gpu.iterations, cpu.iterations
    );
    assert!(rot <= 1e-4, "rotation differs by {rot} rad");
    assert!(tr <= 1e-4 * extent, "translation differs by {tr}");
    let (r_err, t_err) = se3::magnitude(&(gt.inverse() * gpu.transform));
    assert!(
        r_err < 0.05 && t_err < 0.3,
        "gpu result far from reference: {r_err} rad {t_err} m"
    );

    // Fields built on the GPU too. A few cells may pick a different one of two model points
    // equally far from the cell centre to within f32 rounding (the GPU fuses multiply-adds),
    // but the descent on the neighbour graph then reaches the same nearest sample.
    let (_, gpu_f) = register_both(&ctx, &source, &target, &opts, Some(true));
    let (rot, tr) = se3::magnitude(&(gpu_f.transform.inverse() * cpu.transform));
    eprintln!("real pair, GPU fields: gpu vs cpu {rot:.2e} rad {tr:.2e} m");
    assert!(rot <= 1e-4, "rotation differs by {rot} rad");
    assert!(tr <= 1e-4 * extent, "translation differs by {tr}");
}

/// A wavy surface target with normals and a moved copy of every other point as the source.
fn moved_surface(motion: &Isometry3<f64>) -> (PointCloud, PointCloud) {
    let (mut pts, mut normals) = (Vec::new(), Vec::new());
    for i in 0..120 {
        for j in 0..120 {
            let (x, y) = (-1.0 + i as f32 / 60.0, -1.0 + j as f32 / 60.0);
            let z = 0.15 * (3.0 * x).sin() * (2.0 * y).cos();
            let zx = 0.45 * (3.0 * x).cos() * (2.0 * y).cos();
            let zy = -0.3 * (3.0 * x).sin() * (2.0 * y).sin();
            pts.push(Vec3::new(x, y, z));
            normals.push(Vec3::new(-zx, -zy, 1.0).normalize());
        }
    }
    let mut target = PointCloud::new(DVec3::ZERO, pts.clone()).unwrap();
    target.set_normals(Some(normals)).unwrap();
    let inv = motion.inverse();
    let src = pts
        .iter()
        .step_by(2)
        .map(|p| {
            let q = inv * nalgebra::Point3::new(p.x as f64, p.y as f64, p.z as f64);
            Vec3::new(q.x as f32, q.y as f32, q.z as f32)
        })
        .collect();
    (PointCloud::new(DVec3::ZERO, src).unwrap(), target)
}

#[test]
fn two_threads_register_on_one_context_at_the_same_time() {
    let Some(ctx) = gpu_common::gpu("two_thread_registration") else {
        return;
    };
    let results: Vec<(Isometry3<f64>, Isometry3<f64>)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..2u64)
            .map(|t| {
                let ctx = ctx.clone();
                s.spawn(move || {
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100 + t);
                    let mut out = Vec::new();
                    for _ in 0..2 {
                        let motion = random_pose(&mut rng, 0.04, 0.05);
                        let (source, target) = moved_surface(&motion);
                        let opts = d2reg::RegistrationOptions::default().metric(Metric::Plane);
                        let mut backend = GpuBackend::new(ctx.clone());
                        backend.set_field_build_on_gpu(true);
                        let r = d2reg::register_with(&mut backend, &source, &target, &opts)
                            .expect("registration");
                        out.push((motion, r.transform));
                    }
                    out
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("thread"))
            .collect()
    });
    assert_eq!(results.len(), 4);
    for (motion, found) in &results {
        let (rot, tr) = se3::magnitude(&(motion.inverse() * found));
        assert!(
            rot < 1e-4 && tr < 1e-4,
            "missed the motion by {rot} rad, {tr}"
        );
    }
}

#[test]
fn quadric_stages_and_registration_match_cpu_on_the_real_pair() {
    // The default metric, with normals and curvature frames estimated from the real scan.
    let Some(ctx) = gpu_common::gpu("registration_parity_quadric") else {
        return;
    };
    let Some((src, tgt, gt)) = lidar() else {
        return;
    };
    let source = gpu_common::cloud(src);
    let mut target = gpu_common::cloud(tgt);
    // A LiDAR sweep: the sensor sits at the origin of its own frame.
    let normal_opts = d2reg::preprocess::NormalOptions::default()
        .orientation(d2reg::preprocess::Orientation::Viewpoint(DVec3::ZERO));
    d2reg::preprocess::estimate_normals_and_curvatures(
        &mut target,
        &normal_opts,
        &Default::default(),
    )
    .unwrap();
    let (lo, hi) = target.bounds().unwrap();
    let extent = (hi - lo).length() as f64;

    // Stage parity with real curvature frames, plane and quadric, two kernels.
    let model = Arc::new(Model::from_cloud(&target).unwrap());
    let field = SquaredDistanceField::build(
        model.clone(),
        &FieldOptions {
            cell: 0.2,
            band: 0.6,
            max_bytes: 1 << 30,
        },
    )
    .unwrap();
    let data: Vec<Vec3> = source.positions().to_vec();
    let c = model.center.as_dvec3();
    let to_field = Isometry3::translation(-c.x, -c.y, -c.z) * gt;
    let mut gpu = GpuBackend::new(ctx.clone());
    gpu.set_data(&data).unwrap();
    for metric in [Metric::Plane, Metric::Quadric] {
        for kernel in [RobustKernel::None, RobustKernel::Tukey] {
            let p = LinearizeParams::new(&to_field, 0.6, metric, kernel, 0.3, data.len() as u32);
            let cpu = linearize::linearize(&field, &data, &p);
            assert!(cpu.inliers > 30_000, "{} inliers", cpu.inliers);
            let g = gpu.linearize(&field, &p).unwrap();
            assert_systems_close(&g, &cpu, &format!("lidar {metric} {kernel:?}"));
        }
    }

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
    let opts = d2reg::RegistrationOptions::default()
        .metric(Metric::Quadric)
        .initial(random_pose(&mut rng, 0.02, 0.2) * gt);
    let (cpu, gpu) = register_both(&ctx, &source, &target, &opts, None);
    let (rot, tr) = se3::magnitude(&(gpu.transform.inverse() * cpu.transform));
    eprintln!(
        "real pair, quadric: gpu vs cpu {rot:.2e} rad {tr:.2e} m; its gpu {} cpu {}",
        gpu.iterations, cpu.iterations
    );
    assert!(rot <= 1e-4, "rotation differs by {rot} rad");
    assert!(tr <= 1e-4 * extent, "translation differs by {tr}");
    let (r_err, t_err) = se3::magnitude(&(gt.inverse() * gpu.transform));
    assert!(
        r_err < 0.05 && t_err < 0.3,
        "gpu result far from reference: {r_err} rad {t_err} m"
    );
}

/// A sparse model: 400 points scattered in a unit cube with random normals and curvature
/// frames. Its fine field has a large dense top grid and few bricks.
fn scattered_model(seed: u64) -> Arc<Model> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut pts = Vec::new();
    let mut normals = Vec::new();
    let mut curv = Vec::new();
    for _ in 0..400 {
        pts.push(Vec3::new(
            rng.random_range(0.0f32..1.0),
            rng.random_range(0.0f32..1.0),
            rng.random_range(0.0f32..1.0),
        ));
        let n = Vec3::new(
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
        )
        .normalize();
        normals.push(n);
        curv.push(frame(
            n,
            rng.random_range(-50.0..50.0),
            rng.random_range(-50.0..50.0),
        ));
    }
    model_of(pts, normals, curv)
}

/// Bytes and element size of the four field arrays the linearize stage binds: top grid,
/// cells, model points, neighbour graph.
fn field_arrays(field: &SquaredDistanceField) -> [(usize, usize); 4] {
    [
        (field.top.len(), 4),
        (field.cells.len(), 4),
        (field.model.points.len(), 48),
        (field.model.rows.len() * d2reg::field::MODEL_NEIGHBORS, 4),
    ]
}

#[test]
fn fields_larger_than_one_binding_are_split_and_match_cpu() {
    // The binding limit is lowered (the device is unchanged) so that each of the four field
    // arrays is split over several storage bindings in at least one case, and every stage is
    // compared with the CPU twin on the unsplit field.
    let Some(ctx) = gpu_common::gpu("split_fields") else {
        return;
    };
    // (name, model, cell, band, noise, bindings for the largest array)
    let cases = [
        (
            "wavy, 2 cm cells (cells dominate)",
            wavy_model(22),
            0.02,
            0.1,
            0.02,
            3,
        ),
        // Two bindings' worth of cells, built in three runs of bricks.
        (
            "wavy, 2 cm cells, cells in 2 bindings",
            wavy_model(22),
            0.02,
            0.1,
            0.02,
            2,
        ),
        (
            "wavy, 5 cm cells (model points dominate)",
            wavy_model(23),
            0.05,
            0.1,
            0.02,
            3,
        ),
        (
            "scattered, 2 mm cells (top grid dominates)",
            scattered_model(24),
            0.002,
            0.002,
            0.002,
            3,
        ),
    ];
    let mut split_seen = [false; 4];
    // Which build inputs (model points, the binning's top grid and cells) were split in a
    // case the GPU built.
    let mut inputs_split = [false; 3];
    for (name, model, cell, band, noise, bindings) in cases {
        let opts = FieldOptions {
            cell,
            band,
            max_bytes: 1 << 30,
        };
        let field = SquaredDistanceField::build(model.clone(), &opts).unwrap();
        let arrays = field_arrays(&field);
        // `bindings` bindings' worth for the largest array, 16-byte aligned, at least one data
        // workgroup (256 points of 16 bytes).
        let largest = arrays.iter().map(|(n, e)| n * e).max().unwrap();
        let limit = (largest.div_ceil(bindings).next_multiple_of(16)).max(4096) as u64;
        let expected: Vec<usize> = arrays
            .iter()
            .map(|&(n, e)| n.div_ceil(limit as usize / e).max(1))
            .collect();
        assert!(expected.iter().all(|&p| p <= 4), "{name}: {expected:?}");
        let data = data_near(&model, 20_000, noise, 25);
        let mut gpu = GpuBackend::new(ctx.with_storage_binding_limit(limit));
        gpu.set_data(&data).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(26);
        for metric in Metric::ALL {
            for kernel in [RobustKernel::None, RobustKernel::Huber, RobustKernel::Tukey] {
                let pose = random_pose(&mut rng, 0.002, 0.2 * noise as f64);
                let p = LinearizeParams::new(
                    &pose,
                    4.0 * noise,
                    metric,
                    kernel,
                    noise,
                    data.len() as u32,
                );
                let cpu = linearize::linearize(&field, &data, &p);
                assert!(
                    cpu.inliers > 5_000,
                    "{name} {metric} {kernel:?}: {} inliers",
                    cpu.inliers
                );
                let g = gpu.linearize(&field, &p).unwrap();
                assert_systems_close(&g, &cpu, &format!("{name}: {metric} {kernel:?}"));
            }
        }
        let parts = gpu.device_field_parts();
        assert_eq!(
            parts,
            vec![(field.id, expected.clone().try_into().unwrap())]
        );
        for (seen, &p) in split_seen.iter_mut().zip(&expected) {
            *seen |= p > 1;
        }
        let p = LinearizeParams::new(
            &Isometry3::identity(),
            2.0 * noise,
            Metric::Quadric,
            d2reg::RobustKernel::None,
            1.0,
            data.len() as u32,
        );
        assert_norms_close(
            &gpu.residual_norms(&field, &p).unwrap(),
            &linearize::residual_norms(&field, &data, &p),
        );
        // The split modules with the workgroup-memory tree as well: lavapipe has subgroups, so
        // the default context never runs them.
        let tree = GpuContext::from_device(ctx.device(), ctx.queue(), None)
            .unwrap()
            .without_subgroups()
            .with_storage_binding_limit(limit);
        let mut tree = GpuBackend::new(tree);
        tree.set_data(&data).unwrap();
        assert_norms_close(
            &tree.residual_norms(&field, &p).unwrap(),
            &linearize::residual_norms(&field, &data, &p),
        );
        let q = LinearizeParams::new(
            &Isometry3::identity(),
            4.0 * noise,
            d2reg::Metric::Quadric,
            d2reg::RobustKernel::Huber,
            noise,
            p.n_points,
        );
        assert_systems_close(
            &tree.linearize(&field, &q).unwrap(),
            &linearize::linearize(&field, &data, &q),
            &format!("{name}: tree reduction"),
        );
        assert_eq!(
            tree.device_field_parts()[0].1,
            parts[0].1,
            "{name}: split as well"
        );
        let poses: Vec<LinearizeParams> = (0..5)
            .map(|_| {
                let t = random_pose(&mut rng, 0.002, 0.2 * noise as f64);
                LinearizeParams::new(
                    &t,
                    4.0 * noise,
                    d2reg::Metric::Quadric,
                    d2reg::RobustKernel::Huber,
                    noise,
                    data.len() as u32,
                )
            })
            .collect();
        for (i, (g, p)) in gpu
            .linearize_hypotheses(&field, &poses)
            .unwrap()
            .iter()
            .zip(&poses)
            .enumerate()
        {
            let cpu = linearize::linearize(&field, &data, p);
            assert_systems_close(g, &cpu, &format!("{name}: hypothesis {i}"));
        }
        // The GPU field build reads inputs larger than one binding (model points, the
        // binning, whose top grid is as long as the field's and whose other arrays are no
        // longer than the cells or the model) split over bindings, and writes cells larger
        // than one binding in runs of whole bricks, one buffer each: every case here is built
        // on the GPU, to the CPU backend's cells, and the device copy it keeps linearizes like
        // the CPU on the field built there.
        gpu.set_field_build_on_gpu(true);
        let before = gpu.gpu_field_builds();
        let built = gpu.build_field(model.clone(), &opts).unwrap();
        let on_gpu = gpu.gpu_field_builds() > before;
        eprintln!("{name}: parts {expected:?}, built on the GPU: {on_gpu}");
        assert!(on_gpu, "{name}: built by the CPU twin");
        let (_, bins, _) = d2reg::cpu::field_build::plan_and_bin(&model, &opts).unwrap();
        let input_parts = [
            (
                model.points.len(),
                std::mem::size_of::<d2reg::field::ModelPoint>(),
            ),
            (bins.occ_top.len(), 4),
            (bins.occ_cells.len(), 4),
        ]
        .map(|(n, e)| n.div_ceil(limit as usize / e).max(1));
        eprintln!("{name}: build inputs (points, binning top grid, binning cells) in {input_parts:?} bindings");
        for (seen, &p) in inputs_split.iter_mut().zip(&input_parts) {
            *seen |= p > 1;
        }
        if input_parts.iter().any(|&p| p > 1) {
            // A device with one storage buffer per stage too few for the split build: the CPU
            // twin builds it, to the same cells.
            let few = d2reg::gpu::backend::SPLIT_BUILD_STORAGE_BUFFERS - 1;
            let mut small = GpuBackend::new(
                ctx.with_storage_binding_limit(limit)
                    .with_storage_buffers_per_stage(few),
            );
            small.set_field_build_on_gpu(true);
            let twin = small.build_field(model.clone(), &opts).unwrap();
            assert_eq!(small.gpu_field_builds(), 0, "{name}: {few} storage buffers");
            assert_eq!(twin.cells, field.cells, "{name}");
        }
        // Cell by cell, up to near-ties: a real GPU may fuse the distance's multiply-adds.
        eprintln!("{name}: comparing the GPU-built cells");
        assert_fields_match(&built, &field);
        for metric in Metric::ALL {
            let pose = random_pose(&mut rng, 0.002, 0.2 * noise as f64);
            let n = data.len() as u32;
            let p = LinearizeParams::new(
                &pose,
                4.0 * noise,
                metric,
                d2reg::RobustKernel::Huber,
                noise,
                n,
            );
            let cpu = linearize::linearize(&field, &data, &p);
            assert_systems_close(
                &gpu.linearize(&built, &p).unwrap(),
                &cpu,
                &format!("{name}: field built on the GPU, {metric}"),
            );
        }
    }
    assert_eq!(split_seen, [true; 4], "every array split in some case");
    assert_eq!(
        inputs_split, [true; 3],
        "model points, binning top grid and binning cells each split in a GPU build"
    );
    // Cells that even MAX_FIELD_PARTS bindings cannot hold: the build shader refuses them and
    // the CPU twin builds the field, to the same cells.
    let model = wavy_model(22);
    let opts = FieldOptions {
        cell: 0.02,
        band: 0.1,
        max_bytes: 1 << 30,
    };
    let field = SquaredDistanceField::build(model.clone(), &opts).unwrap();
    let parts = d2reg::gpu::backend::MAX_FIELD_PARTS;
    let limit = ((field.cells.len() * 4)
        .div_ceil(parts + 1)
        .next_multiple_of(16)) as u64;
    let mut gpu = GpuBackend::new(ctx.with_storage_binding_limit(limit));
    gpu.set_field_build_on_gpu(true);
    let built = gpu.build_field(model, &opts).unwrap();
    assert_eq!(
        gpu.gpu_field_builds(),
        0,
        "cells in more than {parts} bindings"
    );
    assert_eq!(built.cells, field.cells);
}

#[test]
fn registration_on_split_fields_matches_cpu() {
    let Some(ctx) = gpu_common::gpu("split_registration") else {
        return;
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(27);
    let motion = random_pose(&mut rng, 0.04, 0.05);
    let (source, target) = moved_surface(&motion);
    let opts = d2reg::RegistrationOptions::default().metric(Metric::Plane);
    let mut cpu_backend = CpuBackend::new(None).unwrap();
    let cpu = d2reg::register_with(&mut cpu_backend, &source, &target, &opts).unwrap();
    // 14,400 model points (691 KB) in 256 KiB bindings: 3 parts, the neighbour graph 2.
    let mut gpu_backend = GpuBackend::new(ctx.with_storage_binding_limit(256 << 10));
    let gpu = d2reg::register_with(&mut gpu_backend, &source, &target, &opts).unwrap();
    let parts = gpu_backend.device_field_parts();
    assert!(!parts.is_empty());
    for (_, p) in &parts {
        assert_eq!(p[2..], [3, 2], "model points and graph split: {parts:?}");
    }
    eprintln!("split registration: field parts {parts:?}");
    let (rot, tr) = se3::magnitude(&(gpu.transform.inverse() * cpu.transform));
    assert!(rot <= 1e-4 && tr <= 1e-4, "gpu vs cpu: {rot} rad, {tr}");
    let (rot, tr) = se3::magnitude(&(motion.inverse() * gpu.transform));
    assert!(
        rot < 1e-4 && tr < 1e-4,
        "missed the motion by {rot} rad, {tr}"
    );
}

#[test]
fn a_field_beyond_four_bindings_is_a_typed_error_naming_the_array() {
    let Some(ctx) = gpu_common::gpu("split_too_large") else {
        return;
    };
    let model = wavy_model(28);
    let field = SquaredDistanceField::build(
        model.clone(),
        &FieldOptions {
            cell: 0.05,
            band: 0.1,
            max_bytes: 1 << 30,
        },
    )
    .unwrap();
    let data = data_near(&model, 1000, 0.02, 29);
    let p = LinearizeParams::new(
        &Isometry3::identity(),
        0.08,
        Metric::Point,
        d2reg::RobustKernel::None,
        1.0,
        data.len() as u32,
    );
    let names = [
        "field top grid",
        "field cells",
        "model points",
        "model neighbour graph",
    ];
    let bytes: Vec<u64> = field_arrays(&field)
        .iter()
        .map(|(n, e)| (n * e) as u64)
        .collect();
    // The 6000 model points are 288,000 bytes, the largest array: more than four bindings of a
    // fifth of that.
    assert_eq!(bytes[2], 288_000);
    assert!(bytes.iter().all(|&b| b <= bytes[2]), "{bytes:?}");
    let limit = 288_000 / 5 / 48 * 48;
    let first_over = |cap: u64| (0..4).find(|&i| bytes[i] > cap).unwrap();
    let mut gpu = GpuBackend::new(ctx.with_storage_binding_limit(limit));
    gpu.set_data(&data).unwrap();
    let e = gpu.linearize(&field, &p).unwrap_err();
    let i = first_over(4 * limit);
    match &e {
        d2reg::Error::Gpu(d2reg::gpu::GpuError::TooLarge {
            what,
            bytes: b,
            limit: l,
        }) => {
            assert!(what.starts_with(names[i]), "{e}");
            assert_eq!(*b, bytes[i]);
            assert_eq!(*l, 4 * limit);
        }
        _ => panic!("expected TooLarge, got {e}"),
    }
    assert!(d2reg::backend::recoverable_on_cpu(&e));
    eprintln!("{e}");
    // A device with too few storage buffers per stage to split at all: also named.
    let limit = 288_000 / 3;
    let mut gpu = GpuBackend::new(
        ctx.with_storage_binding_limit(limit)
            .with_storage_buffers_per_stage(8),
    );
    gpu.set_data(&data).unwrap();
    let e = gpu.linearize(&field, &p).unwrap_err();
    let i = first_over(limit);
    assert!(
        matches!(&e, d2reg::Error::Gpu(d2reg::gpu::GpuError::TooLarge { what, bytes: b, .. })
            if what.starts_with(names[i]) && what.contains("allows 8") && *b == bytes[i]),
        "{e}"
    );
    eprintln!("{e}");
    // Within the limits the same field and data work.
    let mut gpu = GpuBackend::new(ctx.with_storage_binding_limit(limit));
    gpu.set_data(&data).unwrap();
    let cpu = linearize::linearize(&field, &data, &p);
    assert_systems_close(
        &gpu.linearize(&field, &p).unwrap(),
        &cpu,
        "128 KiB bindings",
    );
}

/// The global search's field verification (every candidate pose scored in one batched call)
/// ranks and scores poses on the GPU as its CPU twin does: the bunny against itself at poses
/// from the truth to 40° and 5 cm off.
#[test]
fn global_verification_scores_poses_as_the_cpu_does() {
    let Some(ctx) = gpu_common::gpu("global_verification") else {
        return;
    };
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/stanford_bunny/bun000.ply");
    let full = d2reg::io::read(&p).unwrap().cloud;
    let tgt = d2reg::global::prepare_features_cloud(
        &full,
        0.004,
        d2reg::global::FeatureNormals::default(),
    )
    .unwrap();
    let c = tgt.centroid().unwrap();
    let data: Vec<Vec3> = tgt.positions().iter().map(|x| *x - c).collect();
    let cw = c.as_dvec3() + tgt.origin();
    let centroid = nalgebra::Vector3::new(cw.x, cw.y, cw.z);
    let poses: Vec<Isometry3<f64>> = (0..12)
        .map(|k| {
            let a = (k as f64 * 3.5).to_radians();
            let about = nalgebra::Translation3::from(centroid);
            about
                * nalgebra::Translation3::new(0.004 * (k % 3) as f64, 0.0, 0.0)
                * nalgebra::UnitQuaternion::from_euler_angles(a, -0.5 * a, 0.2 * a)
                * about.inverse()
        })
        .collect();
    let model = Arc::new(Model::from_cloud(&tgt).unwrap());
    let score = |be: &mut dyn Backend| {
        d2reg::global::score_poses(
            be,
            model.clone(),
            &data,
            centroid,
            centroid,
            &poses,
            0.012,
            1 << 30,
        )
        .unwrap()
    };
    let cpu = score(&mut CpuBackend::new(None).unwrap());
    let gpu = score(&mut GpuBackend::new(ctx));
    // The truth scores best; the scores agree to f32 sums.
    assert_eq!(cpu[0].index, 0);
    for (a, b) in cpu.iter().zip(&gpu) {
        assert_eq!(a.index, b.index, "ranking");
        assert_eq!(a.inliers, b.inliers);
        assert!(
            (a.score - b.score).abs() <= 1e-4 * a.score.abs().max(1e-6),
            "{} {}",
            a.score,
            b.score
        );
    }
}

/// A prepared target on the GPU (fields built once on the device) registers and scores as on
/// the CPU: the same pose to f32 precision, the same inliers and costs to f32 sums.
#[test]
fn prepared_target_registers_and_scores_as_the_cpu_does() {
    let Some(ctx) = gpu_common::gpu("prepared_target") else {
        return;
    };
    let target = d2reg::synthetic::model(60);
    let motion = se3::exp(&Vector6::new(0.05, -0.02, 0.03, 0.03, 0.01, 0.0));
    let source = d2reg::synthetic::scan(3000, -0.5, 0.0, &motion, 4);
    let cpu_opts = d2reg::RegistrationOptions::default().backend(d2reg::BackendChoice::Cpu);
    let mut cpu = d2reg::PreparedTarget::new(&target, &cpu_opts).unwrap();
    // The GPU target from the CPU one's prepared cloud, so both see the same normals.
    let mut gpu = d2reg::PreparedTarget::with_backend(
        Box::new(GpuBackend::new(ctx)),
        cpu.target(),
        &cpu_opts,
    )
    .unwrap();
    assert_eq!(gpu.backend().kind, "gpu");
    let a = cpu.register(&source, &Isometry3::identity()).unwrap();
    let b = gpu.register(&source, &Isometry3::identity()).unwrap();
    let (rot, trans) = se3::distance(&a.transform, &b.transform);
    assert!(rot < 1e-4 && trans < 1e-4, "{rot} {trans}");
    let poses: Vec<Isometry3<f64>> = (0..8)
        .map(|k| {
            se3::exp(&Vector6::new(
                0.01 * k as f64,
                0.0,
                0.0,
                0.0,
                0.005 * k as f64,
                0.0,
            )) * a.transform
        })
        .collect();
    let sa = cpu.score(&source, &poses).unwrap();
    let sb = gpu.score(&source, &poses).unwrap();
    for (x, y) in sa.iter().zip(&sb) {
        assert!(x.inliers.abs_diff(y.inliers) <= 2, "{x:?} {y:?}");
        assert!(
            (x.cost - y.cost).abs() <= 1e-3 * x.cost.abs().max(1e-9),
            "{x:?} {y:?}"
        );
    }
}
