//! Registration on the real scans in `../shared/data` against their ground-truth poses.

use std::path::PathBuf;

use d2reg::cpu::CpuBackend;
use d2reg::preprocess::{remove_zeros, voxel_downsample};
use d2reg::registration::prepare_target;
use d2reg::{io, register_with, se3, Metric, PointCloud, RegistrationOptions};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector6};

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

fn load(rel: &str) -> PointCloud {
    io::read(data(rel)).unwrap_or_else(|e| panic!("{e}")).cloud
}

/// `T_common_scan` from `bun.conf`: p_common = R p_scan + t with R the rotation of the
/// quaternion (−qx, −qy, −qz, qw) (see the data README).
fn bunny_pose(name: &str) -> Isometry3<f64> {
    let conf = std::fs::read_to_string(data("stanford_bunny/bun.conf")).unwrap();
    let line = conf
        .lines()
        .find(|l| l.starts_with("bmesh") && l.contains(name))
        .unwrap();
    let v: Vec<f64> = line
        .split_whitespace()
        .skip(2)
        .map(|t| t.parse().unwrap())
        .collect();
    let q = UnitQuaternion::from_quaternion(Quaternion::new(v[6], -v[3], -v[4], -v[5]));
    Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), q)
}

fn bunny_truth(source: &str) -> Isometry3<f64> {
    bunny_pose("bun000.ply").inverse() * bunny_pose(source)
}

/// Starts around the truth: identity-free perturbations of a few degrees and millimetres.
fn perturbed_starts(truth: &Isometry3<f64>, angle_deg: f64, trans: f64) -> Vec<Isometry3<f64>> {
    let a = angle_deg.to_radians();
    [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.577, -0.577, 0.577],
    ]
    .iter()
    .enumerate()
    .map(|(i, ax)| {
        let s = if i % 2 == 0 { 1.0 } else { -1.0 };
        se3::exp(&Vector6::new(
            ax[0] * a * s,
            ax[1] * a * s,
            ax[2] * a * s,
            trans * s,
            -trans,
            trans * 0.5,
        )) * truth
    })
    .collect()
}

/// Registers `src` to `tgt` with the plane and quadric metrics from every start and asserts
/// each lands within `max_deg` and `max_trans` of `truth` (and, if asked, converged).
fn check_from_starts(
    name: &str,
    src: &PointCloud,
    tgt: &PointCloud,
    truth: &Isometry3<f64>,
    starts: &[Isometry3<f64>],
    (max_deg, max_trans): (f64, f64),
    require_converged: bool,
) {
    for metric in [Metric::Plane, Metric::Quadric] {
        for (k, init) in starts.iter().enumerate() {
            let mut be = CpuBackend::new(None).unwrap();
            let opts = RegistrationOptions::default().metric(metric).initial(*init);
            let r = register_with(&mut be, src, tgt, &opts).unwrap();
            let (dr, dt) = se3::distance(&r.transform, truth);
            eprintln!(
                "{name} {metric} start {k}: {:.3}° {:.5}, {} iterations",
                dr.to_degrees(),
                dt,
                r.iterations
            );
            assert!(
                !require_converged || r.converged,
                "{name} {metric} start {k}: {:?}",
                r.reason
            );
            assert!(
                dr.to_degrees() < max_deg && dt < max_trans,
                "{name} {metric} start {k}: {:.3}° {:.5}",
                dr.to_degrees(),
                dt
            );
        }
    }
}

fn check_bunny(source: &str) {
    let src = load(&format!("stanford_bunny/{source}"));
    let mut tgt = load("stanford_bunny/bun000.ply");
    prepare_target(&mut tgt, Metric::Quadric).unwrap();
    let truth = bunny_truth(source);
    let mut starts = vec![Isometry3::identity()];
    starts.extend(perturbed_starts(&truth, 5.0, 0.005));
    check_from_starts(source, &src, &tgt, &truth, &starts, (0.25, 0.5e-3), true);
}

#[test]
fn bun045_lands_on_bun000() {
    check_bunny("bun045.ply");
}

#[test]
fn bun315_lands_on_bun000() {
    check_bunny("bun315.ply");
}

fn lidar_truth() -> Isometry3<f64> {
    se3::from_matrix(
        &io::read_matrix4(data("small_gicp/T_target_source.txt")).unwrap(),
        1e-4,
    )
    .unwrap()
}

#[test]
fn lidar_pair_lands_within_0_3_degrees_and_5_cm() {
    let src = voxel_downsample(&remove_zeros(&load("small_gicp/source.ply")).0, 0.1).unwrap();
    let mut tgt = voxel_downsample(&remove_zeros(&load("small_gicp/target.ply")).0, 0.1).unwrap();
    prepare_target(&mut tgt, Metric::Quadric).unwrap();
    let truth = lidar_truth();
    let mut starts = vec![Isometry3::identity()];
    starts.extend(perturbed_starts(&truth, 2.0, 0.2));
    check_from_starts("lidar", &src, &tgt, &truth, &starts, (0.3, 0.05), true);
}

#[test]
fn classic_icp_reference_agrees_with_the_field_method_on_bun045() {
    let src = load("stanford_bunny/bun045.ply");
    let mut tgt = load("stanford_bunny/bun000.ply");
    prepare_target(&mut tgt, Metric::Plane).unwrap();
    let truth = bunny_truth("bun045.ply");
    for metric in [Metric::Point, Metric::Plane] {
        let opts = RegistrationOptions::default()
            .metric(metric)
            .max_iterations(100);
        let icp = d2reg::icp::register_icp(&src, &tgt, &opts).unwrap();
        assert_eq!(icp.backend.kind, "cpu-icp");
        let mut be = CpuBackend::new(None).unwrap();
        let field = register_with(&mut be, &src, &tgt, &opts).unwrap();
        let (dr, dt) = se3::distance(&icp.transform, &truth);
        eprintln!(
            "icp {metric}: {:.3}° {:.3} mm, {} iterations (field {})",
            dr.to_degrees(),
            dt * 1e3,
            icp.iterations,
            field.iterations
        );
        assert!(
            icp.converged && dr.to_degrees() < 0.25 && dt < 0.5e-3,
            "icp {metric}: {:.3}° {:.3} mm",
            dr.to_degrees(),
            dt * 1e3
        );
        let (dr, dt) = se3::distance(&icp.transform, &field.transform);
        assert!(
            dr.to_degrees() < 0.05 && dt < 0.2e-3,
            "icp {metric} vs field: {:.3}° {:.3} mm",
            dr.to_degrees(),
            dt * 1e3
        );
    }
}

#[test]
fn plane_and_quadric_settle_3x_faster_than_point() {
    let src = load("stanford_bunny/bun045.ply");
    let mut tgt = load("stanford_bunny/bun000.ply");
    prepare_target(&mut tgt, Metric::Quadric).unwrap();
    let truth = bunny_truth("bun045.ply");
    let c = tgt.centroid().unwrap().as_dvec3() + tgt.origin();
    let c = nalgebra::Vector3::new(c.x, c.y, c.z);
    // Three 30° starts about different axes through the target's centroid.
    let starts: Vec<Isometry3<f64>> = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.577, 0.577, -0.577]]
        .iter()
        .map(|a| {
            let w = nalgebra::Vector3::new(a[0], a[1], a[2]).normalize() * 30f64.to_radians();
            let r = se3::exp(&Vector6::new(w.x, w.y, w.z, 0.0, 0.0, 0.0));
            Translation3::from(c) * r * Translation3::from(-c) * truth
        })
        .collect();
    let mut stats = Vec::new();
    for metric in Metric::ALL {
        let (mut ok, mut its) = (0, Vec::new());
        for init in &starts {
            let mut be = CpuBackend::new(None).unwrap();
            let opts = RegistrationOptions::default()
                .metric(metric)
                .initial(*init)
                .max_iterations(100);
            let r = register_with(&mut be, &src, &tgt, &opts).unwrap();
            let (dr, dt) = se3::distance(&r.transform, &truth);
            ok += (dr.to_degrees() < 1.0 && dt < 2e-3) as usize;
            its.push(r.iterations);
        }
        its.sort_unstable();
        stats.push((ok, its[1]));
    }
    eprintln!("(successes, median iterations) point/plane/quadric: {stats:?}");
    let (point, plane, quadric) = (stats[0], stats[1], stats[2]);
    assert!(
        plane.1 * 3 <= point.1 && quadric.1 * 3 <= point.1,
        "{stats:?}"
    );
    // Every metric succeeds from these 30° starts: they measure speed, not the basin (see
    // the test below for that).
    assert!(stats.iter().all(|s| s.0 == 3), "{stats:?}");
}

/// The start `Trans(c + t) · Rot(axis, angle) · Trans(−c) · truth`, with `c` the source's
/// centroid in the target frame (the funnel's convention), `t` in millimetres.
fn moved_start(
    src: &PointCloud,
    truth: &Isometry3<f64>,
    axis: [f64; 3],
    deg: f64,
    t_mm: [f64; 3],
) -> Isometry3<f64> {
    let s = src.centroid().unwrap().as_dvec3() + src.origin();
    let c = truth * nalgebra::Point3::new(s.x, s.y, s.z);
    let w = nalgebra::Vector3::from(axis).normalize() * deg.to_radians();
    let rot = se3::exp(&Vector6::new(w.x, w.y, w.z, 0.0, 0.0, 0.0));
    let t = nalgebra::Vector3::from(t_mm) * 1e-3;
    Translation3::from(c.coords + t) * rot * Translation3::from(-c.coords) * truth
}

#[test]
fn the_basins_differ_by_direction_and_no_metric_is_widest_everywhere() {
    // Whether point-to-plane and the quadric have at least as wide a basin as point-to-point
    // depends on the direction of the start (BENCHMARKS.md, "Basins by direction"): each start
    // below sits well inside a region where the verdicts are the same (the neighbouring starts
    // ±5°, ±5 mm and with the axis tilted 5° agree), far from a knife edge, and each verdict
    // holds with a cap of 50 and of 300 iterations per stage. Verdicts: point, plane, quadric.
    let mut tgt = load("stanford_bunny/bun000.ply");
    prepare_target(&mut tgt, Metric::Quadric).unwrap();
    /// Pair, rotation axis, angle (°), translation (mm), and whether point, plane, quadric succeed.
    type Case = (&'static str, [f64; 3], f64, [f64; 3], [bool; 3]);
    let cases: [Case; 4] = [
        // A 60° turn about z on bun045: only point-to-plane finds the truth; point-to-point and
        // the quadric settle 50–56° away.
        (
            "bun045.ply",
            [0.0, 0.0, 1.0],
            60.0,
            [0.0, 0.0, 0.0],
            [false, true, false],
        ),
        // 110° about y with 5 cm along −z on bun315: plane and quadric succeed, point does not.
        (
            "bun315.ply",
            [0.0, 1.0, 0.0],
            110.0,
            [0.0, 0.0, -50.0],
            [false, true, true],
        ),
        // −85° about y with 3.5 cm along −x on bun315: point-to-point succeeds (in about 90
        // iterations), plane and quadric settle 75–87° away. Here the claim fails.
        (
            "bun315.ply",
            [0.0, 1.0, 0.0],
            -85.0,
            [-35.0, 0.0, 0.0],
            [true, false, false],
        ),
        (
            "bun315.ply",
            [0.0, 1.0, 0.0],
            -80.0,
            [-25.0, 0.0, 0.0],
            [true, false, false],
        ),
    ];
    let mut verdicts = Vec::new();
    for (name, axis, deg, t_mm, want) in cases {
        let src = load(&format!("stanford_bunny/{name}"));
        let truth = bunny_truth(name);
        let init = moved_start(&src, &truth, axis, deg, t_mm);
        let got: Vec<bool> = Metric::ALL
            .iter()
            .map(|&metric| {
                let opts = RegistrationOptions::default().metric(metric).initial(init);
                let r =
                    register_with(&mut CpuBackend::new(None).unwrap(), &src, &tgt, &opts).unwrap();
                let (dr, dt) = se3::distance(&r.transform, &truth);
                eprintln!(
                    "{name} {deg}° about {axis:?}, {t_mm:?} mm, {metric}: {:.2}° {:.2} mm, {} \
                     iterations",
                    dr.to_degrees(),
                    dt * 1e3,
                    r.iterations
                );
                dr.to_degrees() < 1.0 && dt < 2e-3
            })
            .collect();
        verdicts.push((name, deg, got.clone(), want));
    }
    for (name, deg, got, want) in &verdicts {
        assert_eq!(got, want, "{name} {deg}°: {verdicts:?}");
    }
}
