//! Registration on the built-in analytic surface (exact normals and curvatures), so that these
//! tests check the engine alone, independent of normal and curvature estimation.

use d2reg::cpu::CpuBackend;
use d2reg::registration::register_with;
use d2reg::{se3, synthetic, Error, Metric, PointCloud, RegistrationOptions};
use glam::{DVec3, Vec3};
use nalgebra::{Isometry3, Vector6};
use proptest::prelude::*;

fn motion(rx: f64, ry: f64, rz: f64, tx: f64, ty: f64, tz: f64) -> Isometry3<f64> {
    se3::exp(&Vector6::new(rx, ry, rz, tx, ty, tz))
}

fn run(source: &PointCloud, target: &PointCloud, metric: Metric) -> d2reg::Registration {
    let mut be = CpuBackend::new(None).unwrap();
    let opts = RegistrationOptions::default().metric(metric);
    register_with(&mut be, source, target, &opts).unwrap()
}

#[test]
fn every_metric_recovers_a_partial_noisy_scan() {
    let target = synthetic::model(120);
    let m = motion(0.08, -0.12, 0.15, 0.05, -0.08, 0.04);
    let source = synthetic::scan(8000, -0.6, 0.002, &m, 7);
    let truth = m.inverse();
    for metric in Metric::ALL {
        let r = run(&source, &target, metric);
        let (dr, dt) = se3::distance(&r.transform, &truth);
        eprintln!(
            "{metric}: {:.4}° {:.5} after {} iterations, {:?}",
            dr.to_degrees(),
            dt,
            r.iterations,
            r.reason
        );
        // Point-to-point converges linearly and may use its whole iteration budget; it must
        // still get close. The other two must converge, and tightly.
        let (tol_deg, tol_t) = if metric == Metric::Point {
            (3.0, 3e-2)
        } else {
            (0.05, 1e-3)
        };
        assert!(
            metric == Metric::Point || r.converged,
            "{metric}: {:?}",
            r.reason
        );
        assert!(
            dr.to_degrees() < tol_deg && dt < tol_t,
            "{metric}: {:.4}° {:.5} after {} iterations",
            dr.to_degrees(),
            dt,
            r.iterations
        );
        assert!(r.fitness > 0.9, "{metric}: fitness {}", r.fitness);
        assert!(r.rmse < 0.02, "{metric}: rmse {}", r.rmse);
    }
}

#[test]
fn plane_and_quadric_need_far_fewer_iterations_than_point() {
    let target = synthetic::model(120);
    let m = motion(0.1, 0.05, -0.1, 0.03, 0.02, -0.05);
    let source = synthetic::scan(6000, -0.5, 0.0, &m, 3);
    let it: Vec<usize> = Metric::ALL
        .iter()
        .map(|&mt| run(&source, &target, mt).iterations)
        .collect();
    assert!(
        it[1] * 3 <= it[0] && it[2] * 3 <= it[0],
        "iterations point/plane/quadric: {it:?}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 8, ..ProptestConfig::default() })]
    /// A cloud registered to a rigidly moved copy of itself recovers the motion.
    #[test]
    fn rigidly_moved_copy_recovers_the_motion(
        rx in -0.1f64..0.1, ry in -0.1f64..0.1, rz in -0.1f64..0.1,
        tx in -0.05f64..0.05, ty in -0.05f64..0.05, tz in -0.05f64..0.05,
    ) {
        let target = synthetic::model(90);
        let m = motion(rx, ry, rz, tx, ty, tz);
        let pts: Vec<Vec3> = target.positions().iter().map(|p| {
            let q = m * nalgebra::Point3::new(p.x as f64, p.y as f64, p.z as f64);
            Vec3::new(q.x as f32, q.y as f32, q.z as f32)
        }).collect();
        let source = PointCloud::new(DVec3::ZERO, pts).unwrap();
        let r = run(&source, &target, Metric::Plane);
        let (dr, dt) = se3::distance(&r.transform, &m.inverse());
        prop_assert!(dr < 1e-5 && dt < 1e-5, "{dr} rad, {dt}");
    }
}

#[test]
fn non_overlapping_clouds_report_no_convergence_and_zero_fitness() {
    let target = synthetic::model(60);
    let far = motion(0.0, 0.0, 0.0, 50.0, 0.0, 0.0);
    let source = synthetic::scan(2000, -1.0, 0.0, &far, 1);
    let r = run(&source, &target, Metric::Quadric);
    assert!(!r.converged);
    assert_eq!(r.fitness, 0.0);
}

#[test]
fn bad_inputs_are_rejected_with_a_message() {
    let target = synthetic::model(40);
    let mut be = CpuBackend::new(None).unwrap();
    let two = PointCloud::new(DVec3::ZERO, vec![Vec3::ZERO, Vec3::X]).unwrap();
    let e = register_with(&mut be, &two, &target, &RegistrationOptions::default()).unwrap_err();
    assert!(e.to_string().contains("at least 3"), "{e}");
    let line = PointCloud::new(DVec3::ZERO, (0..50).map(|i| Vec3::X * i as f32).collect()).unwrap();
    let e = register_with(&mut be, &line, &target, &RegistrationOptions::default()).unwrap_err();
    assert!(matches!(e, Error::Degenerate(_)), "{e}");
    assert!(
        e.to_string()
            .contains("source cloud's 50 points are all on one line"),
        "{e}"
    );
    // A target on a line (with normals, so that only its shape is wrong), under every metric.
    let mut line_target = line.clone();
    line_target.set_normals(Some(vec![Vec3::Z; 50])).unwrap();
    for metric in Metric::ALL {
        let o = RegistrationOptions::default().metric(metric);
        let e = register_with(&mut be, &target, &line_target, &o).unwrap_err();
        assert!(matches!(e, Error::Degenerate(_)), "{metric}: {e}");
        assert!(
            e.to_string().contains("target cloud's 50 points"),
            "{metric}: {e}"
        );
    }
    let empty = PointCloud::default();
    let e = register_with(&mut be, &target, &empty, &RegistrationOptions::default()).unwrap_err();
    assert!(e.to_string().contains("target"), "{e}");
    for bad in [0.0, -1.0, f64::NAN] {
        let o = RegistrationOptions::default().max_distance(bad);
        let e = register_with(&mut be, &target, &target, &o).unwrap_err();
        assert!(e.to_string().contains("max distance"), "{e}");
        let o = RegistrationOptions::default().cell(bad);
        assert!(register_with(&mut be, &target, &target, &o).is_err());
    }
    let o = RegistrationOptions::default().cell(1e-9);
    let e = register_with(&mut be, &target, &target, &o).unwrap_err();
    assert!(matches!(e, Error::GridTooLarge { .. }), "{e}");
    // A distance finite in f64 but not in the f32 the field works in.
    let o = RegistrationOptions::default().max_distance(1e300);
    let e = register_with(&mut be, &target, &target, &o).unwrap_err();
    assert!(
        e.to_string().contains("is an f32") && e.to_string().contains("1e300"),
        "{e}"
    );
    // And one that rounds to zero there; and values finite in f32 whose squares are not
    // (the truncated cost of a matched point was 0 · ∞ = NaN, and each stage "converged" at
    // once), or underflow (the Cauchy cost was NaN).
    for (name, o) in [
        (
            "max distance",
            RegistrationOptions::default().max_distance(1e-50),
        ),
        (
            "max distance",
            RegistrationOptions::default().max_distance(1e20),
        ),
        (
            "kernel scale",
            RegistrationOptions::default().kernel_scale(1e-25),
        ),
        (
            "kernel scale",
            RegistrationOptions::default().kernel_scale(2e19),
        ),
    ] {
        let e = register_with(&mut be, &target, &target, &o).unwrap_err();
        assert!(
            e.to_string().contains(name) && e.to_string().contains("is an f32"),
            "{e}"
        );
    }
    // The largest distance allowed still registers.
    let o = RegistrationOptions::default().max_distance(1e19);
    let r = register_with(&mut be, &target, &target, &o).unwrap();
    assert!(r.transform.to_homogeneous().iter().all(|v| v.is_finite()));
    // An initial pose that is not finite, or beyond any coordinate, is refused rather than
    // returned as a NaN transform.
    for (init, needle) in [
        (
            Isometry3::from_parts(
                nalgebra::Translation3::new(f64::NAN, 0.0, 0.0),
                nalgebra::UnitQuaternion::identity(),
            ),
            "non-finite",
        ),
        (Isometry3::translation(0.0, 1e13, 0.0), "largest coordinate"),
    ] {
        let o = RegistrationOptions::default().initial(init);
        let e = register_with(&mut be, &target, &target, &o).unwrap_err();
        assert!(e.to_string().contains(needle), "{e}");
    }
    // A target far too small for a grid (coordinates of order 1e-31) is named as such, not
    // as a cell size nobody gave.
    let tiny: Vec<Vec3> = target.positions().iter().map(|p| *p * 1e-31).collect();
    let mut tiny = PointCloud::new(DVec3::ZERO, tiny).unwrap();
    tiny.set_normals(target.normals().map(|n| n.to_vec()))
        .unwrap();
    tiny.set_curvatures(target.curvatures().map(|c| c.to_vec()))
        .unwrap();
    let e = register_with(&mut be, &tiny, &tiny, &RegistrationOptions::default()).unwrap_err();
    assert!(e.to_string().contains("too small a region"), "{e}");
    // Normals missing for the plane metric.
    let bare = PointCloud::new(DVec3::ZERO, target.positions().to_vec()).unwrap();
    let o = RegistrationOptions::default().metric(Metric::Plane);
    assert!(register_with(&mut be, &target, &bare, &o)
        .unwrap_err()
        .to_string()
        .contains("normals"));
}

#[test]
fn unusable_target_normals_are_refused_or_handled() {
    // A file's normal written as NaN (PCL does this for a point with too few neighbours) or
    // as zero used to make H NaN with a finite cost: the stage stopped at once, "converged",
    // at its starting pose.
    let target = synthetic::model(60);
    let m = motion(0.05, -0.04, 0.03, 0.02, 0.01, -0.02);
    let source = synthetic::scan(3000, -0.5, 0.0, &m, 3);
    let cpu = |metric| {
        RegistrationOptions::default()
            .metric(metric)
            .backend(d2reg::BackendChoice::Cpu)
    };
    let recovers = |r: &d2reg::Registration| {
        let (dr, dt) = se3::distance(&r.transform, &m.inverse());
        r.converged && dr < 1e-3 && dt < 1e-3
    };
    let with_normals = |bad: Vec3, at: &[usize]| {
        let mut t = target.clone();
        let mut normals = t.normals().unwrap().to_vec();
        for &i in at {
            normals[i] = bad;
        }
        t.set_normals(Some(normals)).unwrap();
        t
    };
    for bad in [Vec3::NAN, Vec3::ZERO, Vec3::new(0.0, f32::INFINITY, 0.0)] {
        let t = with_normals(bad, &[7, 100, 101]);
        for metric in [Metric::Plane, Metric::Quadric] {
            let e = register_with(
                &mut CpuBackend::new(None).unwrap(),
                &source,
                &t,
                &cpu(metric),
            )
            .unwrap_err()
            .to_string();
            assert!(
                e.contains("target normal 7 is") && e.contains("3 of the target's 3600"),
                "{metric}: {e}"
            );
            // The one-call path leaves those three points out and registers.
            let r = d2reg::register(&source, &t, &cpu(metric)).unwrap();
            assert!(recovers(&r), "{metric}: {r:?}");
        }
        // The point metric reads no normals: nothing to refuse.
        assert!(register_with(
            &mut CpuBackend::new(None).unwrap(),
            &source,
            &t,
            &cpu(Metric::Point)
        )
        .is_ok());
        // Past a tenth of the points, the normals are estimated anew instead.
        let many: Vec<usize> = (0..3600).step_by(5).collect();
        let t = with_normals(bad, &many);
        let mut prepared = t.clone();
        d2reg::registration::prepare_target(&mut prepared, Metric::Plane).unwrap();
        assert_eq!(prepared.len(), t.len());
        assert!(prepared.normals().unwrap().iter().all(|n| n.is_finite()));
        assert!(recovers(
            &d2reg::register(&source, &t, &cpu(Metric::Plane)).unwrap()
        ));
    }
    // Finite normals that are not of unit length (a file's, written with two decimals) are
    // normalised, not refused: the same result as with the unit normals.
    let long = {
        let mut t = target.clone();
        let n: Vec<Vec3> = t
            .normals()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(i, n)| *n * (1.0 + 0.02 * (i as f32).sin()))
            .collect();
        t.set_normals(Some(n)).unwrap();
        t
    };
    let model = d2reg::field::Model::from_cloud(&long).unwrap();
    assert!(model
        .points
        .iter()
        .all(|p| (Vec3::from(p.n).length() - 1.0).abs() < 1e-6));
    for metric in [Metric::Plane, Metric::Quadric] {
        let a = register_with(
            &mut CpuBackend::new(None).unwrap(),
            &source,
            &long,
            &cpu(metric),
        )
        .unwrap();
        let b = register_with(
            &mut CpuBackend::new(None).unwrap(),
            &source,
            &target,
            &cpu(metric),
        )
        .unwrap();
        let (dr, dt) = se3::distance(&a.transform, &b.transform);
        assert!(
            dr < 1e-6 && dt < 1e-6 && a.iterations == b.iterations,
            "{metric}: {dr} {dt}"
        );
    }
    // A curvature frame with a NaN curvature matters to the quadric metric only.
    let mut t = target.clone();
    let mut frames = t.curvatures().unwrap().to_vec();
    frames[5].k1 = f32::NAN;
    t.set_curvatures(Some(frames)).unwrap();
    let e = register_with(
        &mut CpuBackend::new(None).unwrap(),
        &source,
        &t,
        &cpu(Metric::Quadric),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("target curvature frame 5 is"), "{e}");
    assert!(register_with(
        &mut CpuBackend::new(None).unwrap(),
        &source,
        &t,
        &cpu(Metric::Plane)
    )
    .is_ok());
    let r = d2reg::register(&source, &t, &cpu(Metric::Quadric)).unwrap();
    assert!(recovers(&r), "{r:?}");
}

#[test]
fn robust_kernels_with_mad_scale_resist_gross_outliers() {
    use d2reg::RobustKernel;
    let target = synthetic::model(100);
    let m = motion(0.05, -0.04, 0.06, 0.03, -0.02, 0.02);
    let clean = synthetic::scan(5000, -0.6, 0.001, &m, 11);
    // 25% of the points replaced by uniform clutter within the correspondence range.
    let mut pts = clean.positions().to_vec();
    let mut s = 99u64;
    for p in pts.iter_mut().step_by(4) {
        let mut r = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.3
        };
        *p += Vec3::new(r(), r(), r());
    }
    let source = PointCloud::new(DVec3::ZERO, pts).unwrap();
    let truth = m.inverse();
    let err = |kernel| {
        let mut be = CpuBackend::new(None).unwrap();
        let opts = RegistrationOptions::default()
            .metric(Metric::Plane)
            .kernel(kernel)
            .max_distance(0.15);
        let r = register_with(&mut be, &source, &target, &opts).unwrap();
        se3::distance(&r.transform, &truth)
    };
    let (plain_r, plain_t) = err(RobustKernel::None);
    eprintln!(
        "least squares with 25% clutter: {:.4}° {plain_t:.5}",
        plain_r.to_degrees()
    );
    for kernel in [
        RobustKernel::Huber,
        RobustKernel::Tukey,
        RobustKernel::Cauchy,
        RobustKernel::GemanMcClure,
    ] {
        let (dr, dt) = err(kernel);
        assert!(
            dr.to_degrees() < 0.1 && dt < 2e-3,
            "{kernel:?}: {:.3}° {dt:.4} (plain: {:.3}° {plain_t:.4})",
            dr.to_degrees(),
            plain_r.to_degrees()
        );
        assert!(
            dr <= plain_r && dt <= plain_t,
            "{kernel:?} is no better than least squares"
        );
    }
}

#[test]
fn planar_mask_estimates_only_theta_tx_ty() {
    use d2reg::DofMask;
    let target = synthetic::model(100);
    let m = motion(0.0, 0.0, 0.12, 0.04, -0.03, 0.0);
    let source = synthetic::scan(5000, -0.6, 0.0, &m, 5);
    let mut be = CpuBackend::new(None).unwrap();
    let opts = RegistrationOptions::default()
        .metric(Metric::Plane)
        .mask(DofMask::PLANAR);
    let r = register_with(&mut be, &source, &target, &opts).unwrap();
    let (dr, dt) = se3::distance(&r.transform, &m.inverse());
    assert!(dr < 1e-4 && dt < 1e-4, "{dr} {dt}");
    // The estimate stays in the plane: no tilt, no z translation.
    let t = r.transform;
    assert!(
        t.translation.z.abs() < 1e-9
            && (t.rotation * nalgebra::Vector3::z() - nalgebra::Vector3::z()).norm() < 1e-9
    );
}

#[test]
fn a_plane_is_reported_degenerate_without_nan() {
    // A flat square: point-to-plane cannot see in-plane translation or rotation about z.
    let pts: Vec<Vec3> = (0..60)
        .flat_map(|i| (0..60).map(move |j| Vec3::new(i as f32 * 0.02, j as f32 * 0.02, 0.0)))
        .collect();
    let mut target = PointCloud::new(DVec3::ZERO, pts.clone()).unwrap();
    target.set_normals(Some(vec![Vec3::Z; pts.len()])).unwrap();
    let source = PointCloud::new(
        DVec3::ZERO,
        pts.iter().map(|p| *p + Vec3::new(0.0, 0.0, 0.01)).collect(),
    )
    .unwrap();
    let mut be = CpuBackend::new(None).unwrap();
    let opts = RegistrationOptions::default().metric(Metric::Plane);
    let r = register_with(&mut be, &source, &target, &opts).unwrap();
    assert!(r.transform.to_homogeneous().iter().all(|v| v.is_finite()));
    assert!(
        r.degeneracy.weak_directions.len() >= 3,
        "{:?}",
        r.degeneracy
    );
    assert!(
        (r.transform.translation.z + 0.01).abs() < 1e-5,
        "the constrained offset is still found: {}",
        r.transform.translation.z
    );
}

#[test]
fn options_that_cannot_mean_anything_are_refused() {
    let target = synthetic::model(40);
    let mut be = CpuBackend::new(None).unwrap();
    let check = |o: RegistrationOptions, needle: &str| {
        let e = register_with(&mut CpuBackend::new(None).unwrap(), &target, &target, &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains(needle), "{e}");
    };
    check(
        RegistrationOptions::default().rotation_tolerance(-1.0),
        "rotation tolerance",
    );
    check(
        RegistrationOptions::default().translation_tolerance(f64::NAN),
        "translation tolerance",
    );
    check(
        RegistrationOptions::default().cost_tolerance(-5.0),
        "cost tolerance",
    );
    check(
        RegistrationOptions::default().mask(d2reg::solver::DofMask([false; 6])),
        "frees no parameter",
    );
    // Zero tolerances are allowed (run to the cap or to no decrease).
    let o = RegistrationOptions::default()
        .rotation_tolerance(0.0)
        .translation_tolerance(0.0)
        .cost_tolerance(0.0);
    assert!(register_with(&mut be, &target, &target, &o).is_ok());
}

#[test]
fn evaluate_scores_a_pose_with_exact_nearest_neighbours() {
    use d2reg::registration::evaluate;
    // A grid plane at spacing s and the same grid lifted by h < s/2: each lifted point's
    // nearest target point is the one right below it, at distance h.
    let s = 0.01;
    let h = 0.3 * s;
    let grid: Vec<[f64; 3]> = (0..30)
        .flat_map(|i| (0..30).map(move |j| [i as f64 * s, j as f64 * s, 0.0]))
        .collect();
    let lifted: Vec<[f64; 3]> = grid.iter().map(|p| [p[0], p[1], p[2] + h]).collect();
    let target = PointCloud::from_world(&grid).cloud;
    let source = PointCloud::from_world(&lifted).cloud;
    let e = evaluate(&source, &target, &Isometry3::identity(), 2.0 * h).unwrap();
    assert_eq!((e.fitness, e.inliers), (1.0, 900));
    assert!((e.rmse - h).abs() < 1e-6, "{}", e.rmse);
    // The right pose scores zero error; a distance below h admits no pair.
    let down = Isometry3::translation(0.0, 0.0, -h);
    let e = evaluate(&source, &target, &down, 2.0 * h).unwrap();
    assert!(e.fitness == 1.0 && e.rmse < 1e-6, "{e:?}");
    let e = evaluate(&source, &target, &Isometry3::identity(), 0.5 * h).unwrap();
    assert_eq!((e.fitness, e.rmse, e.inliers), (0.0, 0.0, 0));
    // Against brute force, on scattered points under a general motion.
    let pts: Vec<[f64; 3]> = (0..400)
        .map(|i| {
            let t = i as f64 * 0.77;
            [t.sin(), (1.3 * t).cos(), (0.7 * t).sin() * 0.5]
        })
        .collect();
    let cloud = PointCloud::from_world(&pts).cloud;
    let m = motion(0.02, -0.01, 0.03, 0.01, 0.02, -0.01);
    let (max_d, e) = (0.05, evaluate(&cloud, &cloud, &m, 0.05).unwrap());
    let d2: Vec<f64> = pts
        .iter()
        .map(|p| {
            let q = m * nalgebra::Point3::new(p[0], p[1], p[2]);
            pts.iter()
                .map(|t| (q - nalgebra::Point3::new(t[0], t[1], t[2])).norm_squared())
                .fold(f64::INFINITY, f64::min)
        })
        .filter(|&d| d <= max_d * max_d)
        .collect();
    assert!(d2.len() > 20 && d2.len() < 400, "{} pairs", d2.len());
    assert_eq!(e.inliers, d2.len());
    let rmse = (d2.iter().sum::<f64>() / d2.len() as f64).sqrt();
    assert!((e.rmse - rmse).abs() < 1e-5 * max_d, "{} vs {rmse}", e.rmse);
    // Bad input.
    assert!(evaluate(&cloud, &cloud, &m, 0.0).is_err());
    assert!(evaluate(&PointCloud::default(), &cloud, &m, 0.1).is_err());
}

#[test]
fn correspondences_are_the_brute_force_nearest_pairs() {
    use d2reg::registration::correspondences;
    // Scattered source and target clouds (not the same points) under a general motion: each
    // pair must be the source point's nearest target point within the distance, and every
    // source point with one must be listed, in order.
    let cloud = |n: usize, a: f64| -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                let t = i as f64 * a;
                [t.sin(), (1.3 * t).cos(), (0.7 * t).sin() * 0.5]
            })
            .collect()
    };
    let (src, tgt) = (cloud(300, 0.77), cloud(500, 0.41));
    let source = PointCloud::from_world(&src).cloud;
    let target = PointCloud::from_world(&tgt).cloud;
    let m = motion(0.02, -0.01, 0.03, 0.01, 0.02, -0.01);
    let max_d = 0.08;
    let got = correspondences(&source, &target, &m, max_d).unwrap();
    let want: Vec<(usize, usize, f64)> = src
        .iter()
        .enumerate()
        .filter_map(|(i, p)| {
            let q = m * nalgebra::Point3::new(p[0], p[1], p[2]);
            let (j, d) = tgt
                .iter()
                .map(|t| (q - nalgebra::Point3::new(t[0], t[1], t[2])).norm())
                .enumerate()
                .fold((usize::MAX, f64::INFINITY), |b, (j, d)| {
                    if d < b.1 {
                        (j, d)
                    } else {
                        b
                    }
                });
            (d <= max_d).then_some((i, j, d))
        })
        .collect();
    assert!(want.len() > 30 && want.len() < 300, "{} pairs", want.len());
    assert_eq!(got.len(), want.len());
    for (c, w) in got.iter().zip(&want) {
        assert_eq!((c.source, c.target), (w.0, w.1), "{c:?} vs {w:?}");
        assert!((c.distance - w.2).abs() < 1e-5, "{c:?} vs {w:?}");
    }
    // evaluate scores exactly these pairs.
    let e = d2reg::registration::evaluate(&source, &target, &m, max_d).unwrap();
    assert_eq!(e.inliers, got.len());
    assert!(correspondences(&source, &PointCloud::default(), &m, max_d).is_err());
    assert!(correspondences(&source, &target, &m, f64::NAN).is_err());
}

#[test]
fn information_about_a_point_is_the_sum_of_its_jacobians_there() {
    // A cloud registered to itself under the point metric (no robust kernel): every source point
    // matches itself, so H about any point p is Σ JᵀJ with J = [−[y]×, I], y = x − p (the
    // left-perturbation Jacobian of a point, se3's convention). Checked in the field frame
    // (p = field_center, which is what `information` is) and about two other points.
    let cloud = synthetic::model(40);
    let o = RegistrationOptions::default()
        .metric(Metric::Point)
        .backend(d2reg::BackendChoice::Cpu);
    let r = d2reg::register(&cloud, &cloud, &o).unwrap();
    assert!(
        r.converged && r.fitness == 1.0,
        "{:?} {}",
        r.reason,
        r.fitness
    );
    let expected = |p: nalgebra::Vector3<f64>| {
        let mut h = nalgebra::Matrix6::<f64>::zeros();
        for i in 0..cloud.len() {
            let w = cloud.world(i);
            let y = r.transform * nalgebra::Point3::new(w.x, w.y, w.z) - nalgebra::Point3::from(p);
            let mut j = nalgebra::Matrix3x6::<f64>::zeros();
            j.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&(-y.cross_matrix()));
            j.fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&nalgebra::Matrix3::identity());
            h += j.transpose() * j;
        }
        h
    };
    let c = nalgebra::Vector3::from(r.field_center);
    for p in [
        c,
        nalgebra::Vector3::new(0.0, 0.0, 0.0),
        c + nalgebra::Vector3::new(0.3, -0.5, 0.2),
    ] {
        let got = r.information_about(p.into());
        let want = expected(p);
        let err = (got - want).norm() / want.norm();
        assert!(
            err < 1e-4,
            "about {p:?}: relative error {err:e}\n{got}\n{want}"
        );
    }
    let err = (r.information_about(r.field_center) - r.information).norm();
    assert!(err <= 1e-9 * r.information.norm(), "{err:e}");
}
