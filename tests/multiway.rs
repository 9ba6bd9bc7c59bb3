//! Multiway registration: a synthetic graph with known poses and wrong loop closures, bad
//! inputs, and the ten bunny scans against `bun.conf`.

use std::path::PathBuf;

use d2reg::multiway::{self, EdgeFate, Loops, MultiwayOptions, PairEdge};
use d2reg::{io, se3, Error, PointCloud};
use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};
use rand::{Rng, SeedableRng};

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

/// `H` of point-to-point residuals over `n` points spread in a 2 m box about frame i's origin:
/// what a registration of two overlapping scans reports (`Σ GᵀG`, `G = [−[x]×  I]`).
fn information(n: usize, seed: u64) -> Matrix6<f64> {
    let mut r = rng(seed);
    let mut h = Matrix6::zeros();
    for _ in 0..n {
        let x = Vector3::new(
            r.random_range(-1.0..1.0),
            r.random_range(-1.0..1.0),
            r.random_range(-0.5..0.5),
        );
        let mut g = nalgebra::Matrix3x6::zeros();
        g.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-x.cross_matrix()));
        g.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&nalgebra::Matrix3::identity());
        h += g.transpose() * g;
    }
    h
}

fn noise(r: &mut impl Rng, rot: f64, trans: f64) -> Isometry3<f64> {
    se3::exp(&Vector6::from_fn(|k, _| {
        r.random_range(-1.0..1.0) * if k < 3 { rot } else { trans }
    }))
}

fn edge(i: usize, j: usize, z: Isometry3<f64>, info: Matrix6<f64>, n: f64) -> PairEdge {
    PairEdge {
        i,
        j,
        odometry: j == i + 1,
        transform: se3::to_matrix(&z),
        information: std::array::from_fn(|a| std::array::from_fn(|b| info[(a, b)])),
        converged: true,
        fitness: 0.8,
        rmse: 0.005,
        inliers: n,
        max_distance: 0.03,
        ms: 0.0,
    }
}

#[test]
fn wrong_loop_closures_are_switched_off_and_poses_recovered_to_the_noise() {
    // 16 scans along a loop of radius 4 m, each turned toward the centre.
    let n = 16;
    let truth: Vec<Isometry3<f64>> = (0..n)
        .map(|k| {
            let a = k as f64 / n as f64 * std::f64::consts::TAU;
            Isometry3::from_parts(
                Translation3::new(4.0 * a.cos(), 4.0 * a.sin(), 0.1 * (3.0 * a).sin()),
                UnitQuaternion::from_euler_angles(0.05 * a.sin(), 0.0, a),
            )
        })
        .collect();
    let mut r = rng(7);
    let info = information(400, 1);
    let points = 400.0;
    // Measurement noise: 0.1 degrees and 3 mm per edge.
    let (nr, nt) = (0.1f64.to_radians(), 0.003);
    let mut edges = Vec::new();
    for k in 0..n - 1 {
        let z = truth[k].inverse() * truth[k + 1] * noise(&mut r, nr, nt);
        edges.push(edge(k, k + 1, z, info, points));
    }
    // Loop closures between scans at most 4 apart (they overlap) and across the closure:
    // 30% of them wrong (a random motion of 10 to 90 degrees and up to 2 m).
    let mut wrong = Vec::new();
    let mut loops = 0;
    for i in 0..n {
        for j in i + 2..n {
            let gap = (j - i).min(n - (j - i));
            if gap > 4 {
                continue;
            }
            loops += 1;
            let z = if r.random_range(0.0..1.0) < 0.3 {
                wrong.push(edges.len());
                wrong_motion(&mut r)
            } else {
                truth[i].inverse() * truth[j] * noise(&mut r, nr, nt)
            };
            edges.push(edge(i, j, z, info, points));
        }
    }
    assert!(wrong.len() * 10 >= loops * 2, "{} of {loops}", wrong.len());
    let opts = MultiwayOptions::default();
    let m = multiway::solve(n, edges.clone(), &opts).unwrap();
    assert_eq!(m.components, vec![(0..n).collect::<Vec<_>>()]);
    assert!(m.left_out.is_empty());
    for (k, e) in m.edges.iter().enumerate() {
        let is_wrong = wrong.contains(&k);
        assert_eq!(
            e.fate != EdgeFate::Kept,
            is_wrong,
            "edge {k} ({}, {}): {:?}, wrong: {is_wrong}",
            e.edge.i,
            e.edge.j,
            e.fate
        );
    }
    // Poses relative to scan 0, against the truth: within a few times one edge's noise.
    for k in 0..n {
        let got = m.poses[k].unwrap();
        let want = truth[0].inverse() * truth[k];
        let (rot, trans) = se3::distance(&got, &want);
        assert!(
            rot.to_degrees() < 0.3 && trans < 0.02,
            "scan {k}: {:.3} deg, {trans:.4} m",
            rot.to_degrees()
        );
    }
    // Without the wrong edges, the same poses (the rejected edges have no say).
    let clean: Vec<PairEdge> = edges
        .iter()
        .enumerate()
        .filter(|(k, _)| !wrong.contains(k))
        .map(|(_, e)| e.clone())
        .collect();
    let c = multiway::solve(n, clean, &opts).unwrap();
    for k in 0..n {
        let (rot, trans) = se3::distance(&m.poses[k].unwrap(), &c.poses[k].unwrap());
        assert!(rot < 1e-6 && trans < 1e-6, "scan {k}: {rot} {trans}");
    }
}

/// A random motion of 10 to 90 degrees and up to 2 m: a registration in a wrong basin.
fn wrong_motion(r: &mut impl Rng) -> Isometry3<f64> {
    let axis = nalgebra::Unit::new_normalize(Vector3::new(
        r.random_range(-1.0..1.0),
        r.random_range(-1.0..1.0),
        r.random_range(-1.0..1.0),
    ));
    Isometry3::from_parts(
        Translation3::new(
            r.random_range(-2.0..2.0),
            r.random_range(-2.0..2.0),
            r.random_range(-0.5..0.5),
        ),
        UnitQuaternion::from_axis_angle(&axis, r.random_range(10.0f64..90.0).to_radians()),
    )
}

/// The failure pattern of 3DMatch's home_at scene (issue 20), on a synthetic loop of scans.
/// Scan `v` registers wrongly, and consistently, to its predecessor and to `v + 2`: a wrong
/// odometry edge and a wrong loop that close a triangle with the right loop `(v − 1, v + 2)`.
/// Its only right edge is the odometry edge to `v + 1` (less overlap on the wrong side: fewer
/// inliers), and its other loops are wrong at random. Scan `u` overlaps nothing at the fitness
/// threshold but for one wrong loop closure. The old cycle rule let the wrong triangle vouch
/// for its edges, rejected `(v, v + 1)` as the one edge of the failed triangle `(v, v + 1,
/// v + 2)` nothing vouched for, and the line process, trusting the wrong odometry edge, put
/// `v` where it said; the wrong loop to `u`, a bridge, agreed with any graph and was kept.
#[test]
fn a_consistent_wrong_triangle_and_an_unchecked_bridge_are_not_believed() {
    let n = 16;
    let (v, u) = (6, 11);
    let truth: Vec<Isometry3<f64>> = (0..n)
        .map(|k| {
            let a = k as f64 / n as f64 * std::f64::consts::TAU;
            Isometry3::from_parts(
                Translation3::new(4.0 * a.cos(), 4.0 * a.sin(), 0.1 * (3.0 * a).sin()),
                UnitQuaternion::from_euler_angles(0.05 * a.sin(), 0.0, a),
            )
        })
        .collect();
    let mut r = rng(11);
    let (info, points) = (information(400, 1), 400.0);
    let (nr, nt) = (0.1f64.to_radians(), 0.003);
    // Where v's wrong registrations put it: 25 degrees and half a metre off.
    let misplaced = truth[v]
        * Isometry3::from_parts(
            Translation3::new(0.3, -0.4, 0.1),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.35),
        );
    let mut edges = Vec::new();
    let mut wrong = Vec::new();
    for k in 0..n - 1 {
        if k + 1 == v {
            wrong.push(edges.len());
            let z = truth[k].inverse() * misplaced;
            edges.push(edge(k, k + 1, z, information(160, 2), 160.0));
        } else {
            let z = truth[k].inverse() * truth[k + 1] * noise(&mut r, nr, nt);
            let mut e = edge(k, k + 1, z, info, points);
            if k == u || k + 1 == u {
                e.fitness = 0.1;
            }
            edges.push(e);
        }
    }
    for i in 0..n {
        for j in i + 2..n {
            let gap = (j - i).min(n - (j - i));
            if gap > 4 {
                continue;
            }
            let mut e = if (i, j) == (v, v + 2) {
                wrong.push(edges.len());
                edge(i, j, misplaced.inverse() * truth[j], info, points)
            } else if i == v || j == v {
                wrong.push(edges.len());
                edge(i, j, wrong_motion(&mut r), info, points)
            } else {
                let z = truth[i].inverse() * truth[j] * noise(&mut r, nr, nt);
                edge(i, j, z, info, points)
            };
            if i == u || j == u {
                e.fitness = 0.1;
            }
            edges.push(e);
        }
    }
    // The one loop closure scan u has at the threshold, to a scan it does not overlap.
    wrong.push(edges.len());
    let mut e = edge(3, u, wrong_motion(&mut r), info, points);
    e.fitness = 0.31;
    edges.push(e);
    let m = multiway::solve(n, edges, &MultiwayOptions::default()).unwrap();
    let fate = |i: usize, j: usize| {
        m.edges
            .iter()
            .find(|e| (e.edge.i, e.edge.j) == (i, j))
            .map(|e| e.fate)
    };
    assert_eq!(fate(v, v + 1), Some(EdgeFate::Kept), "v's only right edge");
    assert_eq!(fate(3, u), Some(EdgeFate::Unverified), "the bridge");
    for &k in &wrong {
        let e = &m.edges[k];
        assert_ne!(
            e.fate,
            EdgeFate::Kept,
            "wrong edge {k} ({}, {}) kept",
            e.edge.i,
            e.edge.j
        );
    }
    assert_eq!(m.left_out, vec![u]);
    let rest: Vec<usize> = (0..n).filter(|&k| k != u).collect();
    assert_eq!(m.components, vec![rest.clone()]);
    assert!(m.poses[u].is_none());
    for &k in &rest {
        let got = m.poses[k].unwrap();
        let (rot, trans) = se3::distance(&got, &(truth[0].inverse() * truth[k]));
        assert!(
            rot.to_degrees() < 0.3 && trans < 0.02,
            "scan {k}: {:.3} deg, {trans:.4} m",
            rot.to_degrees()
        );
    }
}

#[test]
fn isolated_scans_and_components_are_reported() {
    // Scans 0-1-2 linked, 3-4 linked, 5 alone (its one edge below the fitness threshold).
    let info = information(200, 2);
    let z = se3::exp(&Vector6::new(0.0, 0.0, 0.1, 0.5, 0.0, 0.0));
    let mut edges = vec![
        edge(0, 1, z, info, 200.0),
        edge(1, 2, z, info, 200.0),
        edge(3, 4, z, info, 200.0),
        edge(4, 5, z, info, 200.0),
    ];
    edges[3].fitness = 0.05;
    let m = multiway::solve(6, edges, &MultiwayOptions::default()).unwrap();
    assert_eq!(m.components, vec![vec![0, 1, 2], vec![3, 4]]);
    assert_eq!(m.left_out, vec![5]);
    assert!(m.poses[5].is_none() && m.poses[3].is_some());
    assert_eq!(m.edges[3].fate, EdgeFate::LowFitness);
    // Each component's poses are in the frame of its first scan.
    let (rot, trans) = se3::distance(&m.poses[4].unwrap(), &z);
    assert!(rot < 1e-9 && trans < 1e-9);
}

#[test]
fn bad_inputs_are_typed_errors() {
    let cloud = d2reg::synthetic::model(20);
    let one = multiway::register_scans(
        std::slice::from_ref(&cloud),
        &MultiwayOptions::default(),
        &|_, _| {},
    );
    assert!(matches!(&one, Err(Error::InvalidInput(m)) if m.contains("at least 2 scans")));
    let mut opts = MultiwayOptions::default();
    opts.initial_poses = Some(vec![Isometry3::identity()]);
    let e = multiway::register_scans(&[cloud.clone(), cloud.clone()], &opts, &|_, _| {});
    assert!(matches!(&e, Err(Error::InvalidInput(m)) if m.contains("1 initial poses for 2 scans")));
    let e = multiway::pairs(
        &[cloud.clone(), cloud.clone(), cloud.clone()],
        Loops::Overlap,
        None,
    );
    assert!(matches!(&e, Err(Error::InvalidInput(m)) if m.contains("initial poses")));
    let z = Isometry3::identity();
    let e = multiway::solve(2, vec![edge(0, 2, z, information(10, 3), 10.0)], &opts);
    assert!(matches!(&e, Err(Error::InvalidInput(m)) if m.contains("1 initial poses for 2 scans")));
    let e = multiway::solve(
        2,
        vec![edge(0, 2, z, information(10, 3), 10.0)],
        &MultiwayOptions::default(),
    );
    assert!(matches!(&e, Err(Error::InvalidInput(m)) if m.contains("scans 0 and 2 of 2")));
}

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

/// `T_common_scan` from `bun.conf` (the library's reader, which the funnel's truth uses).
fn bunny_pose(name: &str) -> Isometry3<f64> {
    let path = data("stanford_bunny/bun.conf");
    let conf = std::fs::read_to_string(&path).unwrap();
    d2reg::funnel::bunny_conf_pose(&conf, &path, name).unwrap()
}

#[test]
fn the_ten_bunny_scans_from_no_initial_poses() {
    let names = [
        "bun000.ply",
        "bun045.ply",
        "bun090.ply",
        "bun180.ply",
        "bun270.ply",
        "bun315.ply",
        "chin.ply",
        "ear_back.ply",
        "top2.ply",
        "top3.ply",
    ];
    let scans: Vec<PointCloud> = names
        .iter()
        .map(|n| {
            io::read(data(&format!("stanford_bunny/{n}")))
                .unwrap()
                .cloud
        })
        .collect();
    let mut opts = MultiwayOptions::default();
    // Full resolution: at a 2 mm voxel the pairwise results of the low-overlap pairs are off
    // by up to 3.8 degrees and the map by 2.6 (the global search has its own voxel anyway).
    opts.registration.backend = d2reg::BackendChoice::Cpu;
    let m = multiway::register_scans(&scans, &opts, &|_, _| {}).unwrap();
    let kept = m.edges.iter().filter(|e| e.fate == EdgeFate::Kept).count();
    eprintln!(
        "bunny multiway: {} pairs, {kept} kept, components {:?}, left out {:?}, {:?}",
        m.edges.len(),
        m.components,
        m.left_out,
        m.timings
    );
    let base = bunny_pose(names[0]);
    for e in &m.edges {
        let z = se3::from_matrix(&e.edge.transform, 1e-4).unwrap();
        let want = bunny_pose(names[e.edge.i]).inverse() * bunny_pose(names[e.edge.j]);
        let (rot, trans) = se3::distance(&z, &want);
        eprintln!(
            "  edge {}-{}: fitness {:.3} {:?} residual {:?}: truth error {:.3} deg {:.2} mm",
            e.edge.i,
            e.edge.j,
            e.edge.fitness,
            e.fate,
            e.residual.map(|r| r * 1e3),
            rot.to_degrees(),
            trans * 1e3
        );
    }
    let mut worst = (0.0f64, 0.0f64);
    for (k, name) in names.iter().enumerate() {
        let Some(p) = m.poses[k] else {
            panic!("{name} was left out");
        };
        let want = base.inverse() * bunny_pose(name);
        let (rot, trans) = se3::distance(&p, &want);
        eprintln!(
            "  {name}: {:.3} deg, {:.2} mm",
            rot.to_degrees(),
            trans * 1e3
        );
        worst = (worst.0.max(rot.to_degrees()), worst.1.max(trans));
    }
    assert!(worst.0 < 1.0 && worst.1 < 0.002, "{worst:?}");
}
