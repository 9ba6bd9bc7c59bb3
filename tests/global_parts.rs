//! The parts of the global search on their own: the SO(3) grid covers SO(3), FPFH is invariant
//! to rigid motion, RANSAC recovers a motion from correspondences with outliers, and bad options
//! are refused.

use d2reg::cpu::CpuBackend;
use d2reg::global::{
    compute_fpfh, match_features, prepare_features_cloud, ransac, register_global, so3_grid,
    FeatureNormals, GlobalOptions, RansacOptions,
};
use d2reg::{io, se3, PointCloud};
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn bunny() -> PointCloud {
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny/bun000.ply"
    );
    io::read(std::path::Path::new(p)).unwrap().cloud
}

#[test]
fn so3_grid_covers_random_rotations_within_its_spacing() {
    let grid = so3_grid(1024);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut worst = 0.0f64;
    for _ in 0..300 {
        let axis = d2reg::funnel::random_unit(&mut rng);
        let q =
            UnitQuaternion::from_scaled_axis(axis * rng.random_range(0.0..std::f64::consts::PI));
        let best = grid
            .iter()
            .map(|g| g.angle_to(&q))
            .fold(f64::INFINITY, f64::min);
        worst = worst.max(best);
    }
    // 1024 evenly spread rotations: each covers a ball of about (π² · 8 / 1024 · 3/(4π))^(1/3)
    // ≈ 16° radius; a clumped or degenerate set leaves random rotations much farther away.
    eprintln!("worst distance to the grid: {:.1}°", worst.to_degrees());
    assert!(worst.to_degrees() < 25.0, "{:.1}°", worst.to_degrees());
    // And the grid is not degenerate: no two of its first 64 coincide.
    for i in 0..64 {
        for j in 0..i {
            assert!(grid[i].angle_to(&grid[j]) > 1e-3);
        }
    }
}

#[test]
fn fpfh_is_invariant_to_a_rigid_motion() {
    // Normals toward the centroid, which moves with the cloud (the sensor-facing default would
    // see the moved copy's origin 2 m away and fall back to the centroid there).
    let cloud = prepare_features_cloud(&bunny(), 0.005, FeatureNormals::Centroid).unwrap();
    let m = Isometry3::new(Vector3::new(0.3, -0.1, 0.2), Vector3::new(1.0, 2.0, -0.5));
    let moved = cloud.transformed(&m);
    // Recompute normals on the moved cloud too: the orientation convention must move with it.
    let moved = {
        let mut c = moved.clone();
        c.set_normals(None).unwrap();
        let mut d = c.clone();
        let ctr = d.centroid().unwrap().as_dvec3() + d.origin();
        d2reg::preprocess::estimate_normals(
            &mut d,
            &d2reg::preprocess::NormalOptions::default()
                .neighborhood(d2reg::preprocess::Neighborhood::Auto)
                .orientation(d2reg::preprocess::Orientation::Viewpoint(ctr)),
        )
        .unwrap();
        d
    };
    let a = compute_fpfh(&cloud, 0.025, 100).unwrap();
    let b = compute_fpfh(&moved, 0.025, 100).unwrap();
    let mut diffs: Vec<f32> = a
        .iter()
        .zip(&b)
        .map(|(x, y)| x.iter().zip(y).map(|(u, v)| (u - v).abs()).sum())
        .collect();
    diffs.sort_by(f32::total_cmp);
    let (median, max) = (diffs[diffs.len() / 2], diffs[diffs.len() - 1]);
    eprintln!("L1 differences of 300-sum descriptors: median {median}, max {max}");
    // Each descriptor sums to 300. f32 rounding of the moved coordinates (and of the normals
    // re-estimated from them) may move a pair feature across a bin edge, nothing more: a frame
    // or orientation error would change most descriptors by tens.
    assert!(median < 0.5 && max < 15.0, "median {median}, max {max}");
    // Descriptors are informative: matching the cloud to its moved copy pairs most points
    // with themselves.
    let corr = match_features(
        &a,
        &b,
        &d2reg::global::MatchOptions::default()
            .max(usize::MAX)
            .mutual_only(true),
    );
    let right = corr.iter().filter(|m| m.source == m.target).count();
    assert!(right * 10 >= cloud.len() * 9, "{right} of {}", cloud.len());
}

#[test]
fn fpfh_needs_normals_and_a_positive_radius() {
    let c = bunny();
    assert!(compute_fpfh(&c, 0.01, 50)
        .unwrap_err()
        .to_string()
        .contains("normals"));
    let d = prepare_features_cloud(&c, 0.01, FeatureNormals::default()).unwrap();
    assert!(compute_fpfh(&d, -1.0, 50)
        .unwrap_err()
        .to_string()
        .contains("radius"));
}

#[test]
fn ransac_recovers_a_motion_from_mostly_wrong_correspondences() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let truth = Isometry3::new(Vector3::new(0.5, -0.2, 0.1), Vector3::new(2.0, -1.0, 0.3));
    let src: Vec<Point3<f64>> = (0..400)
        .map(|_| Point3::new(rng.random(), rng.random(), rng.random()))
        .collect();
    let tgt: Vec<Point3<f64>> = src.iter().map(|p| truth * p).collect();
    // 30% right, 70% random pairs.
    let corr: Vec<(u32, u32)> = (0..400u32)
        .map(|i| {
            if rng.random::<f64>() < 0.3 {
                (i, i)
            } else {
                (i, rng.random_range(0..400))
            }
        })
        .collect();
    let opts = RansacOptions {
        iterations: 5000,
        inlier_distance: 0.01,
        edge_similarity: 0.9,
        min_edge: 0.05,
        seed: 1,
        keep: 3,
    };
    let hyps = ransac(&src, &tgt, &corr, &opts).unwrap();
    let (dr, dt) = se3::distance(&hyps[0].transform, &truth);
    assert!(dr < 1e-9 && dt < 1e-9, "{dr} {dt}");
    let right = corr.iter().filter(|(i, j)| i == j).count();
    assert_eq!(hyps[0].inliers, right);
    // Same seed, same answer; fewer than 3 correspondences, no answer.
    assert_eq!(ransac(&src, &tgt, &corr, &opts).unwrap(), hyps);
    assert!(ransac(&src, &tgt, &corr[..2], &opts).unwrap().is_empty());
    // An index beyond its cloud is an error naming it, not a panic inside a worker.
    let mut bad = corr.clone();
    bad[3].1 = tgt.len() as u32;
    let e = ransac(&src, &tgt, &bad, &opts).unwrap_err().to_string();
    assert!(e.contains("correspondence 3"), "{e}");
}

#[test]
fn global_options_are_checked() {
    let c = bunny();
    let mut be = CpuBackend::new(None).unwrap();
    for (opts, what) in [
        (GlobalOptions::default().voxel(Some(-1.0)), "voxel"),
        (GlobalOptions::default().candidates(0), "candidate"),
        (
            GlobalOptions::default().feature_radius_voxels(f64::NAN),
            "feature radius",
        ),
    ] {
        let e = register_global(&mut be, &c, &c, &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains(what), "{e}");
    }
    let two = PointCloud::new(Default::default(), vec![glam::Vec3::ZERO, glam::Vec3::X]).unwrap();
    let e = register_global(&mut be, &two, &c, &GlobalOptions::default()).unwrap_err();
    assert!(e.to_string().contains("source"), "{e}");
}

/// The multi-start's two-pass scoring: with the whole set in the first pass and every rotation
/// rescored it is the one-pass scoring; with a quarter it rescores the first pass's best on all
/// points, on the one-pass scale, and keeps the rest behind them in the first pass's order.
#[test]
fn multistart_two_passes_rescore_the_first_pass_best_on_all_points() {
    use d2reg::field::Model;
    use d2reg::global::multistart::score_rotations_in_two_passes;
    use d2reg::global::{score_poses, score_rotations};
    use std::sync::Arc;
    let tgt = prepare_features_cloud(&bunny(), 0.004, FeatureNormals::default()).unwrap();
    let c = tgt.centroid().unwrap();
    let data: Vec<glam::Vec3> = tgt.positions().iter().map(|x| *x - c).collect();
    let cw = c.as_dvec3() + tgt.origin();
    let centroid = Vector3::new(cw.x, cw.y, cw.z);
    let model = Arc::new(Model::from_cloud(&tgt).unwrap());
    let grid = so3_grid(256);
    let mut be = CpuBackend::new(None).unwrap();
    let (d, far) = (0.012, 1u64 << 30);
    let one = score_rotations(
        &mut be,
        model.clone(),
        &data,
        centroid,
        centroid,
        &grid,
        d,
        far,
    )
    .unwrap();
    let two = |be: &mut CpuBackend, subset, rescore| {
        score_rotations_in_two_passes(
            be,
            model.clone(),
            &data,
            subset,
            centroid,
            centroid,
            &grid,
            rescore,
            d,
            far,
        )
        .unwrap()
    };
    assert_eq!(two(&mut be, data.len(), grid.len()), one);

    let (subset, rescore) = (data.len() / 4, 16);
    let got = two(&mut be, subset, rescore);
    assert_eq!(got.len(), grid.len());
    let first = score_rotations(
        &mut be,
        model.clone(),
        &data[..subset],
        centroid,
        centroid,
        &grid,
        d,
        far,
    )
    .unwrap();
    let mut top: Vec<usize> = first[..rescore].iter().map(|s| s.index).collect();
    let mut rescored: Vec<usize> = got[..rescore].iter().map(|s| s.index).collect();
    top.sort_unstable();
    rescored.sort_unstable();
    assert_eq!(
        rescored, top,
        "the rescored rotations are the first pass's best"
    );
    let poses: Vec<Isometry3<f64>> = got[..rescore].iter().map(|s| s.transform).collect();
    let full = score_poses(
        &mut be,
        model.clone(),
        &data,
        centroid,
        centroid,
        &poses,
        d,
        far,
    )
    .unwrap();
    for f in &full {
        let g = &got[f.index];
        assert_eq!(
            (g.score, g.inliers),
            (f.score, f.inliers),
            "rescored on all points"
        );
        assert_eq!(g.transform, f.transform);
    }
    for w in got[..rescore].windows(2) {
        assert!(w[0].score <= w[1].score, "rescored ones best first");
    }
    let rest: Vec<usize> = got[rescore..].iter().map(|s| s.index).collect();
    let expected: Vec<usize> = first[rescore..].iter().map(|s| s.index).collect();
    assert_eq!(rest, expected, "the rest in the first pass's order");
    // The rotation nearest the identity (the bunny against itself) wins.
    let nearest = (0..grid.len())
        .min_by(|&a, &b| grid[a].angle().total_cmp(&grid[b].angle()))
        .unwrap();
    assert_eq!(got[0].index, nearest);
}

/// The verification's plane fit: on a plane, a pose that lifts the data by `e` scores
/// `(1 − e²/s²)³` per point, 0 from the scale on; sliding within the plane costs nothing; data
/// farther than the maximum distance from every model point score 0. The point-to-point
/// measures beside it are those of `score_poses`; bad distances are refused.
#[test]
fn plane_fit_scores_the_tangent_plane_residual_with_tukeys_weight() {
    use d2reg::field::Model;
    use d2reg::global::multistart::verification_field;
    use d2reg::global::{plane_fit_in, score_poses};
    use std::sync::Arc;
    let h = 0.01;
    let grid: Vec<glam::Vec3> = (-30..=30)
        .flat_map(|i| (-30..=30).map(move |j| glam::Vec3::new(i as f32 * h, j as f32 * h, 0.0)))
        .collect();
    let mut tgt = PointCloud::new(glam::DVec3::ZERO, grid.clone()).unwrap();
    tgt.set_normals(Some(vec![glam::Vec3::Z; grid.len()]))
        .unwrap();
    let model = Arc::new(Model::from_cloud(&tgt).unwrap());
    // The data: the middle of the plane, so that every point keeps model points around it.
    let data: Vec<glam::Vec3> = grid
        .iter()
        .filter(|p| p.x.abs() <= 0.1 && p.y.abs() <= 0.1)
        .copied()
        .collect();
    let zero = Vector3::zeros();
    let (reach, s) = (0.03, 0.01);
    let lift = |x: f64, z: f64| Isometry3::translation(x, 0.0, z);
    let poses = [
        lift(0.0, 0.0),
        lift(0.0, 0.3 * s),
        lift(0.0, 0.7 * s),
        lift(0.0, 1.2 * s),
        lift(0.004, 0.5 * s),
        lift(0.0, 5.0 * reach),
    ];
    let mut be = CpuBackend::new(None).unwrap();
    let field = verification_field(&mut be, model.clone(), reach, 1 << 30).unwrap();
    let got = plane_fit_in(&mut be, &field, &data, zero, zero, &poses, reach, s).unwrap();
    let tukey = |e: f64| (1.0 - (e / s).powi(2)).max(0.0).powi(3);
    let want = [
        1.0,
        tukey(0.3 * s),
        tukey(0.7 * s),
        0.0,
        tukey(0.5 * s),
        0.0,
    ];
    let fits: Vec<f64> = got.iter().map(|f| f.fit).collect();
    eprintln!("plane fit {fits:?}, expected {want:?}");
    for (g, w) in fits.iter().zip(want) {
        assert!((g - w).abs() <= 1e-4, "{fits:?} against {want:?}");
    }
    // Within the maximum distance but the farthest pose; its cost is all truncation.
    let shares: Vec<f64> = got.iter().map(|f| f.share).collect();
    assert_eq!(shares, [1.0, 1.0, 1.0, 1.0, 1.0, 0.0]);
    let scored = score_poses(&mut be, model, &data, zero, zero, &poses, reach, 1 << 30).unwrap();
    for v in &scored {
        let mine = got[v.index].point_cost;
        assert!(
            (mine - v.score).abs() <= 1e-5 * v.score.max(1e-9),
            "{mine} {}",
            v.score
        );
    }
    // No data or no pose: nothing to score; a distance beyond the field's band, or none.
    let none = plane_fit_in(&mut be, &field, &[], zero, zero, &poses, reach, s).unwrap();
    assert!(none.iter().all(|f| f.fit == 0.0 && f.share == 0.0));
    for d in [2.0 * reach, 0.0, f64::NAN] {
        let e = plane_fit_in(&mut be, &field, &data, zero, zero, &poses, d, s).unwrap_err();
        assert!(e.to_string().contains("band"), "{e}");
    }
}

/// Fragment `k` of a 3DMatch scene in `../shared`, as read.
fn fragment(scene: &str, k: usize) -> PointCloud {
    let p = format!(
        "{}/../shared/data/3dmatch/fragments/{scene}/cloud_bin_{k}.ply",
        env!("CARGO_MANIFEST_DIR")
    );
    io::read(std::path::Path::new(&p)).unwrap().cloud
}

/// The confidence is a threshold a pipeline can use: a right registration of two overlapping
/// room fragments scores above 0.3, fragments of two different rooms (no pose is right)
/// below the 0.2 that the docs suggest.
#[test]
fn confidence_tells_an_overlapping_pair_from_fragments_of_different_rooms() {
    use d2reg::global::register_global_unprepared;
    let (kitchen, home) = (
        "7-scenes-redkitchen",
        "sun3d-home_at-home_at_scan1_2013_jan_1",
    );
    let mut be = CpuBackend::new(None).unwrap();
    let opts = GlobalOptions::default();
    let run = |be: &mut CpuBackend, s: &PointCloud, t: &PointCloud| {
        register_global_unprepared(be, s, t, &opts).unwrap().0
    };
    let right = run(&mut be, &fragment(kitchen, 1), &fragment(kitchen, 0));
    // gt.log's (0, 1) entry: T_target_source of this pair.
    let truth = se3::from_matrix(
        &[
            [0.996926560, 0.0668735757, -0.0406664421, -0.115576939],
            [-0.0661289946, 0.997617877, 0.0194008687, -0.0387705398],
            [0.0418675510, -0.0166517807, 0.998977765, 0.114874890],
            [0.0, 0.0, 0.0, 1.0],
        ],
        1e-4, // gt.log prints 9 digits
    )
    .unwrap();
    let (dr, dt) = se3::distance(&right.registration.transform, &truth);
    assert!(
        dr.to_degrees() < 5.0 && dt < 0.1,
        "{:.2}°, {dt:.3} m",
        dr.to_degrees()
    );
    let mut wrong = Vec::new();
    for (h, k) in [(3, 0), (10, 20), (40, 5)] {
        wrong.push(run(&mut be, &fragment(home, h), &fragment(kitchen, k)).confidence);
    }
    eprintln!(
        "right pair {:.3}, other rooms {wrong:.3?}",
        right.confidence
    );
    assert!(right.confidence > 0.3, "{}", right.confidence);
    assert!(wrong.iter().all(|&c| c < 0.2), "{wrong:?}");
}

/// The ranking's names, as the command line spells them; an unknown one is named in the error.
#[test]
fn rankings_parse_by_name() {
    use d2reg::global::Ranking;
    assert_eq!("plane-fit".parse::<Ranking>().unwrap(), Ranking::PlaneFit);
    assert_eq!("fitness".parse::<Ranking>().unwrap(), Ranking::Fitness);
    let e = "best".parse::<Ranking>().unwrap_err().to_string();
    assert!(e.contains("'best'") && e.contains("plane-fit"), "{e}");
    assert_eq!(Ranking::default(), Ranking::PlaneFit);
}

/// The features' normals face the cloud's recorded viewpoint, else the origin of its
/// coordinates when that could be the sensor, else its centroid; and the viewpoint moves with
/// the cloud, so a moved scan keeps facing its own sensor.
#[test]
fn feature_normals_face_the_sensor_the_cloud_implies() {
    use d2reg::glam::{DVec3, Vec3};
    // A patch 1-3 m in front of the origin, as an RGB-D frame stores it.
    let pts: Vec<Vec3> = (0..400)
        .map(|k| {
            Vec3::new(
                (k % 20) as f32 * 0.1 - 1.0,
                (k / 20) as f32 * 0.1 - 1.0,
                2.0,
            )
        })
        .collect();
    let near = PointCloud::new(DVec3::ZERO, pts).unwrap();
    let centroid = near.centroid().unwrap().as_dvec3() + near.origin();
    assert_eq!(FeatureNormals::Sensor.toward(&near), DVec3::ZERO);
    assert_eq!(FeatureNormals::Centroid.toward(&near), centroid);
    // Moved 100 m away (map coordinates): the origin says nothing of the sensor.
    let far = near.transformed(&Isometry3::translation(100.0, 0.0, 0.0));
    let far_centroid = far.centroid().unwrap().as_dvec3() + far.origin();
    assert!((FeatureNormals::Sensor.toward(&far) - far_centroid).length() < 1e-9);
    // A recorded viewpoint wins, and moves with the cloud.
    let mut seen = near.clone();
    seen.set_viewpoint(Some(DVec3::new(0.0, 0.0, 5.0)));
    assert_eq!(
        FeatureNormals::Sensor.toward(&seen),
        DVec3::new(0.0, 0.0, 5.0)
    );
    let moved = seen.transformed(&Isometry3::translation(100.0, 0.0, 0.0));
    assert!((FeatureNormals::Sensor.toward(&moved) - DVec3::new(100.0, 0.0, 5.0)).length() < 1e-9);
    // The normals of the downsampled cloud face that point.
    let d = prepare_features_cloud(&near, 0.15, FeatureNormals::Sensor).unwrap();
    let n = d.normals().unwrap();
    assert!((0..d.len()).all(|i| {
        let w = d.world(i);
        n[i].as_dvec3().dot(-w) > 0.0
    }));
}

/// On low-overlap room fragments (3DLoMatch pairs of redkitchen), normals that face each
/// fragment's sensor give far more right FPFH matches than normals that face each fragment's
/// centroid: the centroids of two partly overlapping fragments lie in different places, so
/// the surfaces between them get opposite signs in the two and their descriptors differ.
#[test]
fn sensor_facing_normals_give_more_right_matches_on_low_overlap_fragments() {
    let scene = "7-scenes-redkitchen";
    let gt = d2reg::eval::read_gt_log(format!(
        "{}/../shared/data/3dmatch/benchmarks/3DLoMatch/{scene}/gt.log",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let voxel = 0.05;
    let mut right = [0usize; 2];
    // Every 50th pair of the list: ten pairs spread over the scene.
    for p in gt.iter().step_by(50).take(10) {
        let (target, source) = (fragment(scene, p.i), fragment(scene, p.j));
        for (k, normals) in [FeatureNormals::Sensor, FeatureNormals::Centroid]
            .into_iter()
            .enumerate()
        {
            let s = prepare_features_cloud(&source, voxel, normals).unwrap();
            let t = prepare_features_cloud(&target, voxel, normals).unwrap();
            let (fs, ft) = (
                compute_fpfh(&s, 0.25, 100).unwrap(),
                compute_fpfh(&t, 0.25, 100).unwrap(),
            );
            let matches =
                match_features(&fs, &ft, &d2reg::global::MatchOptions::default().max(3000));
            right[k] += matches
                .iter()
                .filter(|m| {
                    let (a, b) = (s.world(m.source as usize), t.world(m.target as usize));
                    let a = p.transform * Point3::new(a.x, a.y, a.z);
                    (a - Point3::new(b.x, b.y, b.z)).norm() < 0.1
                })
                .count();
        }
    }
    eprintln!(
        "right matches of 10 pairs: sensor {}, centroid {}",
        right[0], right[1]
    );
    assert!(2 * right[0] >= 3 * right[1], "{right:?}");
}
