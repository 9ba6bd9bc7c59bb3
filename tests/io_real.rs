//! Every file in ../shared/data reads with the point count its README lists, and the PLY/PCD
//! copies of the same LiDAR scans agree point for point.

use std::path::{Path, PathBuf};

use d2reg::io::{read, read_matrix4, Format};

fn data(rel: &str) -> PathBuf {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

#[test]
fn stanford_bunny_scans_have_readme_counts() {
    let expected = [
        ("bun000", 40256),
        ("bun045", 40097),
        ("bun090", 30379),
        ("bun180", 40251),
        ("bun270", 31701),
        ("bun315", 35336),
        ("chin", 37738),
        ("ear_back", 32193),
        ("top2", 38298),
        ("top3", 36023),
    ];
    for (name, n) in expected {
        let l = read(data(&format!("stanford_bunny/{name}.ply"))).unwrap();
        assert_eq!(l.format, Format::PlyAscii, "{name}");
        assert_eq!(l.cloud.len(), n, "{name}");
        assert_eq!(l.dropped, 0, "{name}");
        assert_eq!(l.fields, ["x", "y", "z"], "{name}");
        // Metres, a bunny about 15 cm across: catches values read from the wrong column.
        let (lo, hi) = l.cloud.bounds().unwrap();
        let ext = hi - lo;
        assert!(
            ext.max_element() < 0.3 && ext.min_element() > 0.01,
            "{name}: {ext:?}"
        );
    }
}

#[test]
fn bunny_first_and_last_vertex_match_the_text() {
    // Compare against the file's own text, parsed here independently of the reader.
    let path = data("stanford_bunny/bun000.ply");
    let text = std::fs::read_to_string(&path).unwrap();
    // The bunny files have CRLF line ends; `lines()` strips them.
    let body: Vec<&str> = text
        .lines()
        .skip_while(|l| l.trim() != "end_header")
        .skip(1)
        .collect();
    let l = read(&path).unwrap();
    let n = l.cloud.len();
    for (i, line) in [(0, body[0]), (n - 1, body[n - 1])] {
        let v: Vec<f32> = line
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        assert_eq!(l.cloud.positions()[i].to_array(), [v[0], v[1], v[2]]);
    }
}

#[test]
fn pcl_bunnies() {
    let b0 = read(data("pcl/bun0.pcd")).unwrap();
    assert_eq!(b0.format, Format::PcdAscii);
    assert_eq!(b0.cloud.len(), 397);
    let normals = b0.cloud.normals().expect("bun0 has normals");
    // The first data line, parsed here as f32 text.
    let first: Vec<f32> =
        "0.0054215998 0.11349 0.040748999 -0.16884723 -0.45159745 -0.87609947 0.0030943851"
            .split(' ')
            .map(|t| t.parse().unwrap())
            .collect();
    assert_eq!(b0.cloud.positions()[0].to_array(), first[0..3]);
    assert_eq!(normals[0].to_array(), first[3..6]);
    assert_eq!(b0.cloud.attribute("curvature").unwrap()[0], first[6]);
    for n in normals {
        assert!((n.length() - 1.0).abs() < 1e-3, "{n:?}");
    }
    assert_eq!(b0.cloud.viewpoint(), Some(glam::DVec3::ZERO));

    let b4 = read(data("pcl/bun4.pcd")).unwrap();
    assert_eq!(b4.cloud.len(), 361);
    assert_eq!(b4.fields, ["x", "y", "z"]);
    assert!(b4.cloud.normals().is_none());
    assert_eq!(
        b4.cloud.viewpoint(),
        None,
        "bun4 (v.5) has no VIEWPOINT line"
    );
    assert_eq!(
        b4.cloud.positions()[360].to_array(),
        [-0.046917, 0.080411, 0.022365]
    );
}

#[test]
fn lidar_pairs_have_readme_counts_and_agree_point_for_point() {
    for (ply, pcd, n, zeros) in [
        (
            "small_gicp/source.ply",
            "fast_gicp/251371071.pcd",
            69792,
            5107,
        ),
        (
            "small_gicp/target.ply",
            "fast_gicp/251370668.pcd",
            69088,
            5032,
        ),
    ] {
        let a = read(data(ply)).unwrap();
        let b = read(data(pcd)).unwrap();
        assert_eq!(a.format, Format::PlyBinaryLe);
        assert_eq!(b.format, Format::PcdBinary);
        assert_eq!(a.cloud.len(), n, "{ply}");
        assert_eq!(b.cloud.len(), n, "{pcd}");
        assert_eq!(a.fields, ["x", "y", "z", "scalar_intensity"]);
        assert_eq!(b.fields, ["x", "y", "z", "intensity"]);
        let mut max = 0.0f64;
        for i in 0..n {
            max = max.max((a.cloud.world(i) - b.cloud.world(i)).abs().max_element());
        }
        assert_eq!(max, 0.0, "{ply} vs {pcd}");
        assert_eq!(
            a.cloud.attribute("scalar_intensity"),
            b.cloud.attribute("intensity")
        );
        // The invalid returns at the origin are kept by the reader.
        let z = (0..n)
            .filter(|&i| a.cloud.world(i) == glam::DVec3::ZERO)
            .count();
        assert_eq!(z, zeros, "{ply}");
        let (_, removed) = d2reg::preprocess::remove_zeros(&b.cloud);
        assert_eq!(removed, zeros, "{pcd}");
    }
}

#[test]
fn reference_matrices_read_and_agree_roughly() {
    let a = read_matrix4(data("small_gicp/T_target_source.txt")).unwrap();
    let b = read_matrix4(data("fast_gicp/relative.txt")).unwrap();
    assert_eq!(a[0], [0.999925, 0.0121483, -0.00177009, 0.488882]);
    assert_eq!(b[3], [0.0, 0.0, 0.0, 1.0]);
    // README: the two disagree by about 2 cm.
    let dt =
        ((a[0][3] - b[0][3]).powi(2) + (a[1][3] - b[1][3]).powi(2) + (a[2][3] - b[2][3]).powi(2))
            .sqrt();
    assert!(dt > 0.01 && dt < 0.03, "{dt}");
}
