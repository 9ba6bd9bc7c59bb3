//! Global registration is deterministic: the same inputs and seed give bit-identical results,
//! whatever the number of CPU threads; another seed still lands on the same pose.

use d2reg::cpu::CpuBackend;
use d2reg::global::{
    register_global, register_global_scans, register_global_unprepared, GlobalMethod,
    GlobalOptions, GlobalRegistration, GlobalScan,
};
use d2reg::preprocess::voxel_downsample;
use d2reg::registration::prepare_target;
use d2reg::{io, se3, Metric, PointCloud, RegistrationOptions};
use nalgebra::{Isometry3, Vector3};

fn load(n: &str) -> PointCloud {
    let p = format!(
        "{}/../shared/data/stanford_bunny/{n}",
        env!("CARGO_MANIFEST_DIR")
    );
    voxel_downsample(&io::read(std::path::Path::new(&p)).unwrap().cloud, 0.002).unwrap()
}

/// Fragment `k` of 3DMatch's redkitchen, as read.
fn redkitchen(k: usize) -> PointCloud {
    let p = format!(
        "{}/../shared/data/3dmatch/fragments/7-scenes-redkitchen/cloud_bin_{k}.ply",
        env!("CARGO_MANIFEST_DIR")
    );
    io::read(std::path::Path::new(&p)).unwrap().cloud
}

fn run(src: &PointCloud, tgt: &PointCloud, threads: usize, seed: u64) -> GlobalRegistration {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut be = CpuBackend::new(Some(threads)).unwrap();
        let opts = GlobalOptions::default()
            .method(GlobalMethod::Both)
            .seed(seed)
            .registration(RegistrationOptions::default().metric(Metric::Plane));
        register_global(&mut be, src, tgt, &opts).unwrap()
    })
}

#[test]
fn same_seed_same_bits_on_one_and_two_threads() {
    let m = Isometry3::new(
        Vector3::new(0.02, -0.01, 0.03),
        Vector3::new(0.5, 2.5, -1.0),
    );
    let src = load("bun045.ply").transformed(&m);
    let mut tgt = load("bun000.ply");
    prepare_target(&mut tgt, Metric::Plane).unwrap();
    let a = run(&src, &tgt, 1, 5);
    let b = run(&src, &tgt, 2, 5);
    let bits = |g: &GlobalRegistration| {
        let mut v: Vec<u64> = se3::to_matrix(&g.registration.transform)
            .iter()
            .flatten()
            .map(|x| x.to_bits())
            .collect();
        for c in &g.candidates {
            v.extend(
                se3::to_matrix(&c.refined)
                    .iter()
                    .flatten()
                    .map(|x| x.to_bits()),
            );
            v.push(c.fitness.to_bits());
            v.push(c.score.to_bits());
        }
        v
    };
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(a.initial_from, b.initial_from);
    assert_eq!(a.correspondences, b.correspondences);
    // A different seed draws other RANSAC samples but must find the same pose.
    let c = run(&src, &tgt, 2, 6);
    let (dr, dt) = se3::distance(&a.registration.transform, &c.registration.transform);
    assert!(
        dr.to_degrees() < 0.05 && dt < 2e-4,
        "{} {}",
        dr.to_degrees(),
        dt
    );
}

/// Preparing the target beside the search (`register_global_unprepared`) gives the result of
/// preparing it first and then searching, bit for bit, with the default (quadric) metric on a
/// 3DMatch pair, and hands back the same prepared target.
#[test]
fn preparing_beside_the_search_changes_no_bit() {
    let (src, tgt) = (redkitchen(1), redkitchen(0));
    assert!(tgt.normals().is_none(), "the fragments carry no normals");
    let opts = GlobalOptions::default().registration(RegistrationOptions::default().threads(2));
    let mut be = CpuBackend::new(Some(2)).unwrap();
    let mut prepared = tgt.clone();
    d2reg::cpu::in_pool(Some(2), || prepare_target(&mut prepared, Metric::Quadric))
        .unwrap()
        .unwrap();
    let first = register_global(&mut be, &src, &prepared, &opts).unwrap();
    let (beside, copy) = register_global_unprepared(&mut be, &src, &tgt, &opts).unwrap();
    let m = |g: &GlobalRegistration| se3::to_matrix(&g.registration.transform);
    assert_eq!(m(&first), m(&beside));
    assert_eq!(first.initial_from, beside.initial_from);
    assert_eq!(first.candidates.len(), beside.candidates.len());
    for (a, b) in first.candidates.iter().zip(&beside.candidates) {
        assert_eq!(se3::to_matrix(&a.refined), se3::to_matrix(&b.refined));
        assert_eq!(a.fitness.to_bits(), b.fitness.to_bits());
    }
    assert_eq!(copy.positions(), prepared.positions());
    assert_eq!(copy.normals(), prepared.normals());
    assert_eq!(copy.curvatures(), prepared.curvatures());
    // A target that has its normals already is prepared first, then searched: as before.
    let (again, _) = register_global_unprepared(&mut be, &src, &prepared, &opts).unwrap();
    assert_eq!(m(&first), m(&again));
}

/// A scan's part of the search made beforehand (`GlobalScan`, as multiway registration makes
/// one per scan) changes no bit: on a 3DMatch pair whose two fragments have different voxels
/// (so one scan's part is used and the other's is not), with either or both handed over, and
/// with one made under another voxel (not used).
#[test]
fn precomputed_scans_change_no_bit() {
    let frag = |k: usize| {
        let mut c = redkitchen(k);
        d2reg::cpu::in_pool(Some(2), || prepare_target(&mut c, Metric::Quadric))
            .unwrap()
            .unwrap();
        c
    };
    let (src, tgt) = (frag(1), frag(0));
    let opts = GlobalOptions::default().registration(RegistrationOptions::default().threads(2));
    let mut be = CpuBackend::new(Some(2)).unwrap();
    let plain = register_global(&mut be, &src, &tgt, &opts).unwrap();
    let (s, t) = (
        GlobalScan::new(&src, &opts).unwrap(),
        GlobalScan::new(&tgt, &opts).unwrap(),
    );
    assert_ne!(
        s.voxel(),
        t.voxel(),
        "the pair should exercise a scan made at another voxel"
    );
    let other = GlobalScan::new(&src, &opts.clone().voxel(0.08)).unwrap();
    // A bad voxel is refused by name, as the search refuses it.
    for v in [0.0, -1.0, f64::NAN] {
        let err = GlobalScan::new(&src, &opts.clone().voxel(v)).err().unwrap();
        assert!(
            err.to_string()
                .contains("global voxel size must be positive"),
            "{err}"
        );
    }
    let m = |g: &GlobalRegistration| se3::to_matrix(&g.registration.transform);
    for scans in [
        [Some(&s), Some(&t)],
        [Some(&s), None],
        [None, Some(&t)],
        [Some(&other), Some(&t)],
    ] {
        let g = register_global_scans(&mut be, &src, &tgt, scans, &opts).unwrap();
        assert_eq!(m(&g), m(&plain));
        assert_eq!(g.candidates.len(), plain.candidates.len());
        for (a, b) in g.candidates.iter().zip(&plain.candidates) {
            assert_eq!(se3::to_matrix(&a.refined), se3::to_matrix(&b.refined));
            assert_eq!(a.fitness.to_bits(), b.fitness.to_bits());
            assert_eq!(a.verified_cost.to_bits(), b.verified_cost.to_bits());
        }
    }
}
