//! Voxel downsampling, random subsampling, outlier removal and spatial sorting.

use d2reg::preprocess::{
    random_subsample, spatial_sort, spatial_sort_with_cell, statistical_outlier_removal,
    voxel_downsample,
};
use d2reg::{Curvature, Error, PointCloud};
use glam::{DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_cloud(n: usize, seed: u64) -> PointCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pts: Vec<[f64; 3]> = (0..n)
        .map(|_| {
            [
                rng.random::<f64>() * 4.0,
                rng.random::<f64>() * 3.0,
                rng.random::<f64>(),
            ]
        })
        .collect();
    let mut c = PointCloud::from_world(&pts).cloud;
    let ids: Vec<f32> = (0..n).map(|i| i as f32).collect();
    c.set_attribute("id", ids).unwrap();
    c
}

#[test]
fn voxel_centroids_and_attribute_means_are_exact_on_a_hand_built_cloud() {
    // Voxel 1 m. Points 0, 1, 3 share voxel (0,0,0); point 2 is alone in (1,0,0); point 4 is
    // alone in (-1,0,0) (negative coordinates floor downward).
    let pts = vec![
        Vec3::new(0.25, 0.5, 0.5),
        Vec3::new(0.75, 0.5, 0.25),
        Vec3::new(1.5, 0.5, 0.5),
        Vec3::new(0.5, 0.0, 0.75),
        Vec3::new(-0.5, 0.5, 0.5),
    ];
    let mut c = PointCloud::new(DVec3::ZERO, pts).unwrap();
    c.set_attribute("intensity", vec![1.0, 2.0, 10.0, 6.0, 7.0])
        .unwrap();
    c.set_normals(Some(vec![Vec3::Z, Vec3::X, Vec3::Y, Vec3::Z, -Vec3::Y]))
        .unwrap();
    c.set_curvatures(Some(vec![Curvature::default(); 5]))
        .unwrap();
    c.set_viewpoint(Some(DVec3::new(0.0, 0.0, 9.0)));
    let d = voxel_downsample(&c, 1.0).unwrap();
    assert_eq!(d.len(), 3);
    // Sorted by voxel key: x index -1, 0, 1 (same y, z).
    assert_eq!(d.positions()[0], Vec3::new(-0.5, 0.5, 0.5));
    assert_eq!(d.positions()[1], Vec3::new(0.5, 1.0 / 3.0, 0.5));
    assert_eq!(d.positions()[2], Vec3::new(1.5, 0.5, 0.5));
    assert_eq!(d.attribute("intensity").unwrap(), &[7.0, 3.0, 10.0]);
    let n = d.normals().unwrap();
    let expect = Vec3::new(1.0, 0.0, 2.0).normalize();
    assert!((n[1] - expect).length() < 1e-6, "{:?}", n[1]);
    assert_eq!(n[0], -Vec3::Y);
    assert!(d.curvatures().is_none(), "curvature frames must be dropped");
    assert_eq!(d.viewpoint(), c.viewpoint());
}

#[test]
fn voxel_grid_is_aligned_to_world_coordinates_not_the_origin() {
    // The same world points with two different origins give the same voxels.
    let world = [[100.2, 5.1, 0.3], [100.4, 5.3, 0.1], [100.6, 5.1, 0.3]];
    let a = PointCloud::from_world(&world).cloud;
    let shifted: Vec<Vec3> = world
        .iter()
        .map(|p| (DVec3::from(*p) - DVec3::new(100.0, 5.0, 0.0)).as_vec3())
        .collect();
    let b = PointCloud::new(DVec3::new(100.0, 5.0, 0.0), shifted).unwrap();
    let (da, db) = (
        voxel_downsample(&a, 0.5).unwrap(),
        voxel_downsample(&b, 0.5).unwrap(),
    );
    assert_eq!(da.len(), 2); // x in [100, 100.5) and [100.5, 101)
    for i in 0..2 {
        assert!((da.world(i) - db.world(i)).length() < 1e-5);
    }
}

#[test]
fn voxel_cancelling_normals_keep_the_member_nearest_the_centroid() {
    let pts = vec![
        Vec3::new(0.1, 0.1, 0.1),
        Vec3::new(0.3, 0.3, 0.3),
        Vec3::new(0.8, 0.8, 0.8),
    ];
    let mut c = PointCloud::new(DVec3::ZERO, pts).unwrap();
    c.set_normals(Some(vec![Vec3::Z, -Vec3::Z, Vec3::X]))
        .unwrap();
    // Sum is X (length 1 > 3e-3), so no cancellation: the mean normal is X.
    assert_eq!(
        voxel_downsample(&c, 1.0).unwrap().normals().unwrap()[0],
        Vec3::X
    );
    let mut c2 = PointCloud::new(DVec3::ZERO, c.positions()[..2].to_vec()).unwrap();
    c2.set_normals(Some(vec![Vec3::Z, -Vec3::Z])).unwrap();
    // Members at 0.1 and 0.3 (centroid 0.2): equidistant, the first in original order wins.
    assert_eq!(
        voxel_downsample(&c2, 1.0).unwrap().normals().unwrap()[0],
        Vec3::Z
    );
}

#[test]
fn voxel_bad_sizes_are_errors_naming_the_value() {
    let c = random_cloud(100, 1);
    for v in [0.0, -0.1, f64::NAN, f64::INFINITY] {
        match voxel_downsample(&c, v) {
            Err(Error::InvalidInput(m)) => assert!(m.contains(&format!("{v:?}")), "{m}"),
            other => panic!("voxel {v}: {other:?}"),
        }
    }
    // 1e-19 m voxels: indices of about 4e19 overflow 64 bits.
    match voxel_downsample(&c, 1e-19) {
        Err(Error::InvalidInput(m)) => {
            assert!(m.contains("1e-19") && m.contains("overflow"), "{m}")
        }
        other => panic!("{other:?}"),
    }
    // 1e-7 m: indices fit but the grid of 4e7 x 3e7 x 1e7 cells overflows the key.
    match voxel_downsample(&c, 1e-7) {
        Err(Error::InvalidInput(m)) => assert!(m.contains("overflow"), "{m}"),
        other => panic!("{other:?}"),
    }
    assert!(voxel_downsample(&PointCloud::default(), 0.1)
        .unwrap()
        .is_empty());
}

#[test]
fn voxel_downsample_matches_a_brute_force_grouping_and_thread_counts_agree() {
    let c = random_cloud(20_000, 2);
    // 0.25: 768 voxels (keys sorted as u32); 0.001: 1.2e10 voxels in the bounding grid, more
    // than 2^32 (keys sorted as u64).
    for voxel in [0.25, 0.001] {
        check_voxel_downsample(&c, voxel);
    }
}

fn check_voxel_downsample(c: &PointCloud, voxel: f64) {
    let d = voxel_downsample(c, voxel).unwrap();
    // Brute force: group by integer index triple in a BTreeMap.
    let mut groups = std::collections::BTreeMap::<(i64, i64, i64), Vec<usize>>::new();
    for i in 0..c.len() {
        let w = c.world(i) / voxel;
        groups
            .entry((w.z.floor() as i64, w.y.floor() as i64, w.x.floor() as i64))
            .or_default()
            .push(i);
    }
    assert_eq!(d.len(), groups.len());
    for (k, (_, members)) in groups.iter().enumerate() {
        let mean = members
            .iter()
            .fold(DVec3::ZERO, |s, &i| s + c.positions()[i].as_dvec3())
            / members.len() as f64;
        assert!((d.positions()[k].as_dvec3() - mean).length() < 1e-6);
        let id_mean = members.iter().map(|&i| i as f64).sum::<f64>() / members.len() as f64;
        assert!((d.attribute("id").unwrap()[k] as f64 - id_mean).abs() < 1e-2);
    }
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| voxel_downsample(c, voxel).unwrap());
    assert_eq!(one, d);
}

#[test]
fn random_subsample_is_deterministic_ordered_and_seed_dependent() {
    let c = random_cloud(10_000, 3);
    let a = random_subsample(&c, 1234, 42);
    let b = random_subsample(&c, 1234, 42);
    let other = random_subsample(&c, 1234, 43);
    assert_eq!(a.len(), 1234);
    assert_eq!(a, b);
    assert_ne!(a, other);
    let ids = a.attribute("id").unwrap();
    assert!(
        ids.windows(2).all(|w| w[0] < w[1]),
        "original order kept, no duplicates"
    );
    assert_eq!(random_subsample(&c, 20_000, 1), c);
    assert!(random_subsample(&c, 0, 1).is_empty());
    // Roughly uniform: each tenth of the index range gets about a tenth of the sample.
    let mut bins = [0usize; 10];
    for id in ids {
        bins[(*id as usize) / 1000] += 1;
    }
    assert!(bins.iter().all(|&n| n > 80 && n < 170), "{bins:?}");
}

#[test]
fn outlier_removal_removes_injected_far_points_only() {
    // A dense plane patch plus 20 points far off it.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut pts: Vec<[f64; 3]> = (0..5000)
        .map(|_| {
            [
                rng.random::<f64>(),
                rng.random::<f64>(),
                0.001 * rng.random::<f64>(),
            ]
        })
        .collect();
    for _ in 0..20 {
        pts.push([
            rng.random::<f64>() * 3.0 - 1.0,
            rng.random::<f64>() * 3.0 - 1.0,
            0.5 + rng.random::<f64>(),
        ]);
    }
    let mut c = PointCloud::from_world(&pts).cloud;
    c.set_attribute("id", (0..pts.len()).map(|i| i as f32).collect())
        .unwrap();
    let (kept, removed) = statistical_outlier_removal(&c, 10, 2.0).unwrap();
    let ids = kept.attribute("id").unwrap();
    assert!(ids.iter().all(|&id| id < 5000.0), "an outlier survived");
    // Some inliers on the patch border may go too, but few.
    assert!((20..20 + 50).contains(&removed), "removed {removed}");
    assert_eq!(kept.len() + removed, c.len());
    assert!(matches!(
        statistical_outlier_removal(&c, 0, 1.0),
        Err(Error::InvalidInput(_))
    ));
    assert!(matches!(
        statistical_outlier_removal(&c, 5, f32::NAN),
        Err(Error::InvalidInput(_))
    ));
}

#[test]
fn spatial_sort_is_a_permutation_with_locality() {
    let c = random_cloud(20_000, 5);
    let (s, perm) = spatial_sort(&c);
    let mut seen = perm.clone();
    seen.sort_unstable();
    assert_eq!(seen, (0..c.len()).collect::<Vec<_>>());
    for (i, &p) in perm.iter().enumerate() {
        assert_eq!(s.positions()[i], c.positions()[p]);
        assert_eq!(s.attribute("id").unwrap()[i], p as f32);
    }
    // Locality: consecutive points are much closer in Z-order than in the random input.
    let step = |pc: &PointCloud| {
        pc.positions()
            .windows(2)
            .map(|w| w[0].distance(w[1]) as f64)
            .sum::<f64>()
    };
    assert!(step(&s) < 0.2 * step(&c), "{} vs {}", step(&s), step(&c));
    assert!(spatial_sort_with_cell(&c, 0.0).is_err());
    let (t, _) = spatial_sort_with_cell(&c, 0.05).unwrap();
    assert_eq!(t.len(), c.len());
}
