//! Normals, curvatures and voxel downsampling on a real range scan (Stanford bunny bun000).

use d2reg::preprocess::{
    estimate_normals, estimate_normals_and_curvatures, voxel_downsample, CurvatureOptions, KdTree,
    Neighborhood, NormalOptions, Orientation,
};
use d2reg::PointCloud;
use glam::Vec3;

/// TEST-ONLY loader for the bunny scans' ASCII PLY: header up to `end_header`, then
/// `element vertex N` lines whose first three numbers are x y z; later elements are ignored.
/// Not a PLY reader (the library's reader lives in src/io).
fn load_bunny(name: &str) -> PointCloud {
    let path = format!(
        "{}/../shared/data/stanford_bunny/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).expect("read bunny scan");
    let mut lines = text.lines();
    let mut n = None;
    for l in lines.by_ref() {
        if let Some(v) = l.strip_prefix("element vertex ") {
            n = v.trim().parse::<usize>().ok();
        }
        if l.trim() == "end_header" {
            break;
        }
    }
    let n = n.expect("vertex count");
    let pts: Vec<[f64; 3]> = lines
        .take(n)
        .map(|l| {
            let v: Vec<f64> = l
                .split_whitespace()
                .take(3)
                .map(|x| x.parse().expect("number"))
                .collect();
            [v[0], v[1], v[2]]
        })
        .collect();
    assert_eq!(pts.len(), n);
    PointCloud::from_world(&pts).cloud
}

#[test]
fn bunny_normals_face_the_scanner_and_the_convex_body_curves_away_from_them() {
    let mut cloud = load_bunny("bun000.ply");
    assert_eq!(cloud.len(), 40256);
    // The scanner looks down -z: +z is outward for this front view.
    let nopts = NormalOptions::default()
        .neighborhood(Neighborhood::Auto)
        .orientation(Orientation::Direction(Vec3::Z));
    let (nrep, crep) =
        estimate_normals_and_curvatures(&mut cloud, &nopts, &CurvatureOptions::default()).unwrap();
    eprintln!("bun000: {nrep:?}\n{crep:?}");
    let normals = cloud.normals().unwrap();
    assert!(normals.iter().all(|n| n.z >= 0.0));
    // A range scan mostly sees surface roughly facing the scanner.
    let facing = normals.iter().filter(|n| n.z > 0.5).count() as f64 / normals.len() as f64;
    assert!(facing > 0.7, "{facing}");
    // The bunny is mostly convex: with outward normals the mean curvature (k1 + k2) / 2 is
    // negative at most points (the surface bends away from +n). Its body is about 15 cm
    // across, so typical |k| is of order 1 / (5 cm) = 20 per metre.
    let curv = cloud.curvatures().unwrap();
    let mut h: Vec<f32> = curv.iter().map(|c| (c.k1 + c.k2) / 2.0).collect();
    h.sort_by(f32::total_cmp);
    let med = h[h.len() / 2];
    assert!(
        med < -5.0 && med > -100.0,
        "median mean curvature {med} per metre"
    );
    let convex = h.iter().filter(|&&x| x < 0.0).count() as f64 / h.len() as f64;
    assert!(convex > 0.6, "{convex}");
    // The scanner's noise is well below the point spacing (about 0.5 mm): the fit residual
    // should be a small fraction of a millimetre.
    assert!(
        crep.median_residual_rms > 0.0 && crep.median_residual_rms < 2e-4,
        "{crep:?}"
    );
}

#[test]
fn bunny_knn_and_radius_normals_agree() {
    let base = load_bunny("bun000.ply");
    let mut a = base.clone();
    let mut b = base.clone();
    let orient = Orientation::Direction(Vec3::Z);
    estimate_normals(
        &mut a,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Knn(20))
            .orientation(orient),
    )
    .unwrap();
    // About 2.5 spacings of 0.5 mm + margin: a similar neighbourhood chosen by radius.
    let rb = estimate_normals(
        &mut b,
        &NormalOptions::default()
            .neighborhood(Neighborhood::Radius(0.0015))
            .orientation(orient),
    )
    .unwrap();
    let agree = a
        .normals()
        .unwrap()
        .iter()
        .zip(b.normals().unwrap())
        .filter(|(x, y)| x.dot(**y) > 10f32.to_radians().cos())
        .count() as f64
        / base.len() as f64;
    assert!(agree > 0.9, "only {agree} agree within 10 degrees; {rb:?}");
}

#[test]
fn bunny_voxel_downsample_keeps_the_shape() {
    let cloud = load_bunny("bun000.ply");
    let d = voxel_downsample(&cloud, 0.003).unwrap();
    assert!(d.len() < cloud.len() / 5 && d.len() > 500, "{}", d.len());
    // Each output point is a centroid of members inside its voxel, and each input point's
    // voxel has an output point: both lie within a voxel diagonal of each other.
    let diag = 0.003 * 3f32.sqrt();
    let (t_in, t_out) = (KdTree::new(cloud.positions()), KdTree::new(d.positions()));
    assert!(d
        .positions()
        .iter()
        .all(|p| t_in.nearest(*p).unwrap().dist2.sqrt() < diag));
    assert!(cloud
        .positions()
        .iter()
        .all(|p| t_out.nearest(*p).unwrap().dist2.sqrt() < diag));
}
