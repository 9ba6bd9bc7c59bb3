//! Writers and readers agree: PLY and PCD round trips keep positions, normals, curvature
//! frames, attributes and (PCD) the viewpoint; LAS/LAZ keep georeferenced coordinates; the
//! less common encodings (big-endian PLY, binary_compressed PCD, lists, text) read correctly.

use std::path::Path;

use d2reg::io::{read, read_from_bytes, write_pcd, write_ply, Format, PcdEncoding};
use d2reg::{Curvature, PointCloud};
use glam::{DVec3, Vec3};

fn sample(world: &[[f64; 3]]) -> PointCloud {
    let mut c = PointCloud::from_world(world).cloud;
    let n = c.len();
    c.set_normals(Some(
        (0..n)
            .map(|i| Vec3::new(i as f32, 1.0, -2.0).normalize())
            .collect(),
    ))
    .unwrap();
    c.set_curvatures(Some(
        (0..n)
            .map(|i| Curvature {
                k1: i as f32 * 0.5,
                k2: -1.25,
                e1: [1.0, 0.0, 0.0],
                e2: [0.0, i as f32, 1.0],
            })
            .collect(),
    ))
    .unwrap();
    c.set_attribute("intensity", (0..n).map(|i| i as f32 * 3.5).collect())
        .unwrap();
    c.set_attribute("red", (0..n).map(|i| (i % 256) as f32).collect())
        .unwrap();
    c.set_viewpoint(Some(DVec3::new(1.5, -2.0, 30.25)));
    c
}

fn small_world() -> Vec<[f64; 3]> {
    (0..50)
        .map(|i| [i as f64 * 0.1, (i as f64).sin(), -3.0 + i as f64 * 0.01])
        .collect()
}

fn utm_world() -> Vec<[f64; 3]> {
    (0..50)
        .map(|i| {
            [
                500_000.123 + i as f64 * 0.0013,
                4_500_000.456 - i as f64 * 0.0021,
                212.5 + i as f64 * 0.001,
            ]
        })
        .collect()
}

fn assert_same(a: &PointCloud, b: &PointCloud, tol: f64) {
    assert_eq!(a.len(), b.len());
    for i in 0..a.len() {
        let d = (a.world(i) - b.world(i)).abs().max_element();
        assert!(d <= tol, "point {i}: {:?} vs {:?}", a.world(i), b.world(i));
    }
    assert_eq!(a.normals(), b.normals());
    assert_eq!(a.curvatures(), b.curvatures());
    assert_eq!(a.attributes(), b.attributes());
}

#[test]
fn ply_round_trip_small_and_georeferenced() {
    let dir = tempfile::tempdir().unwrap();
    for (name, world) in [("small.ply", small_world()), ("utm.ply", utm_world())] {
        let c = sample(&world);
        let p = dir.path().join(name);
        write_ply(&p, &c).unwrap();
        let l = read(&p).unwrap();
        assert_eq!(l.format, Format::PlyBinaryLe);
        assert_same(&c, &l.cloud, 0.0);
        // Against the original f64 input, not just the cloud: sub-mm at UTM magnitudes.
        for (i, w) in world.iter().enumerate() {
            assert!((l.cloud.world(i) - DVec3::from(*w)).abs().max_element() < 1e-4);
        }
        let header = std::fs::read(&p).unwrap();
        let header = String::from_utf8_lossy(&header[..200]);
        let ty = if name == "utm.ply" { "double" } else { "float" };
        assert!(header.contains(&format!("property {ty} x")), "{header}");
    }
}

#[test]
fn pcd_round_trip_ascii_and_binary() {
    let dir = tempfile::tempdir().unwrap();
    for world in [small_world(), utm_world()] {
        for enc in [PcdEncoding::Ascii, PcdEncoding::Binary] {
            let c = sample(&world);
            let p = dir.path().join("c.pcd");
            write_pcd(&p, &c, enc).unwrap();
            let l = read(&p).unwrap();
            let want = if enc == PcdEncoding::Ascii {
                Format::PcdAscii
            } else {
                Format::PcdBinary
            };
            assert_eq!(l.format, want);
            assert_same(&c, &l.cloud, 0.0);
            assert_eq!(l.cloud.viewpoint(), c.viewpoint());
        }
    }
}

#[test]
fn writes_are_atomic_and_replace_the_target() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("out.ply");
    std::fs::write(&p, b"old").unwrap();
    write_ply(&p, &sample(&small_world())).unwrap();
    assert_eq!(read(&p).unwrap().cloud.len(), 50);
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "no temporary file left behind: {names:?}");
    // A bad attribute name is refused before anything is written.
    let mut c = sample(&small_world());
    c.set_attribute("two words", vec![0.0; 50]).unwrap();
    let e = write_ply(&p, &c).unwrap_err();
    assert!(e.to_string().contains("two words"), "{e}");
    assert_eq!(read(&p).unwrap().cloud.len(), 50, "old file untouched");
    // Writing into a missing folder is an I/O error, not a panic.
    assert!(write_pcd(dir.path().join("no/such/dir.pcd"), &c, PcdEncoding::Ascii).is_err());
    // A directory and a read-only file are refused, and no temporary file is left.
    let sub = dir.path().join("sub");
    std::fs::create_dir(&sub).unwrap();
    let e = d2reg::io::write_file_atomic(&sub, b"x").unwrap_err();
    assert!(e.to_string().contains("directory"), "{e}");
    let mut ro = std::fs::metadata(&p).unwrap().permissions();
    ro.set_readonly(true);
    std::fs::set_permissions(&p, ro).unwrap();
    let e = write_ply(&p, &sample(&small_world())).unwrap_err();
    assert!(e.to_string().contains("read-only"), "{e}");
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 2, "only out.ply and sub: {names:?}");
}

/// A PLY header plus data, built by hand (independent of the writer).
fn ply_bytes(format: &str, header_props: &str, n: usize, body: &[u8]) -> Vec<u8> {
    let mut v = format!(
        "ply\nformat {format} 1.0\ncomment test\nelement face 2\nproperty list uchar int vertex_indices\n\
         element vertex {n}\n{header_props}end_header\n"
    )
    .into_bytes();
    v.extend_from_slice(body);
    v
}

#[test]
fn ply_big_endian_with_mixed_types_and_a_list_element_first() {
    let props = "property double x\nproperty float y\nproperty int16 z\nproperty uchar red\n\
                 property list uint8 float32 extra\n";
    let mut body = Vec::new();
    // face element: two faces of 3 and 0 indices.
    body.push(3);
    for k in [0i32, 1, 2] {
        body.extend(k.to_be_bytes());
    }
    body.push(0);
    let pts = [(1.5f64, -2.5f32, 7i16, 200u8), (-0.25, 1e-3, -300, 0)];
    for (i, (x, y, z, r)) in pts.iter().enumerate() {
        body.extend(x.to_be_bytes());
        body.extend(y.to_be_bytes());
        body.extend(z.to_be_bytes());
        body.push(*r);
        body.push(i as u8); // list of i floats
        for _ in 0..i {
            body.extend(9.0f32.to_be_bytes());
        }
    }
    let bytes = ply_bytes("binary_big_endian", props, 2, &body);
    let l = read_from_bytes(Path::new("t.ply"), bytes).unwrap();
    assert_eq!(l.format, Format::PlyBinaryBe);
    assert_eq!(l.fields, ["x", "y", "z", "red"]);
    assert_eq!(l.cloud.world(0), DVec3::new(1.5, f64::from(-2.5f32), 7.0));
    assert_eq!(
        l.cloud.world(1),
        DVec3::new(-0.25, f64::from(1e-3f32), -300.0)
    );
    assert_eq!(l.cloud.attribute("red").unwrap(), &[200.0, 0.0]);
}

#[test]
fn ply_ascii_with_lists_and_non_finite_points() {
    let props = "property float x\nproperty float y\nproperty float z\nproperty list uchar int idx\nproperty float intensity\n";
    let body = b"3 0 1 2\n0\n1 2 3 2 7 8 0.5\nnan 0 0 0 1.5\n4 5 inf 1 9 2.5\n-1 -2 -3 0 3.5\n";
    let l = read_from_bytes(Path::new("t"), ply_bytes("ascii", props, 4, body)).unwrap();
    assert_eq!(l.format, Format::PlyAscii);
    assert_eq!(l.dropped, 2);
    assert_eq!(l.cloud.len(), 2);
    assert_eq!(l.cloud.positions()[1], Vec3::new(-1.0, -2.0, -3.0));
    assert_eq!(l.cloud.attribute("intensity").unwrap(), &[0.5, 3.5]);
}

#[test]
fn pcd_binary_compressed_is_column_major() {
    // 64 points, fields x y z (F4) and a COUNT-2 field `t` (U2), compressed with lzf
    // (repetitive values, so that LZF finds something to compress).
    let pts: Vec<[f32; 3]> = (0..64)
        .map(|i| [(i % 4) as f32, 2.0, -0.5 * (i % 3) as f32])
        .collect();
    let ts: Vec<[u16; 2]> = (0..64).map(|i| [i as u16, 7]).collect();
    let mut raw = Vec::new();
    for c in 0..3 {
        for p in &pts {
            raw.extend(p[c].to_le_bytes());
        }
    }
    for t in &ts {
        raw.extend(t[0].to_le_bytes());
        raw.extend(t[1].to_le_bytes());
    }
    let comp = lzf::compress(&raw).expect("compressible test data");
    let mut f = b"VERSION 0.7\nFIELDS x y z t\nSIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 2\nWIDTH 64\nHEIGHT 1\nVIEWPOINT 1 2 3 1 0 0 0\nPOINTS 64\nDATA binary_compressed\n".to_vec();
    f.extend((comp.len() as u32).to_le_bytes());
    f.extend((raw.len() as u32).to_le_bytes());
    f.extend(&comp);
    let l = read_from_bytes(Path::new("c.pcd"), f).unwrap();
    assert_eq!(l.format, Format::PcdBinaryCompressed);
    assert_eq!(l.fields, ["x", "y", "z", "t_0", "t_1"]);
    for (i, p) in pts.iter().enumerate() {
        assert_eq!(l.cloud.positions()[i].to_array(), *p);
    }
    assert_eq!(l.cloud.attribute("t_0").unwrap()[63], 63.0);
    assert!(l.cloud.attribute("t_1").unwrap().iter().all(|&v| v == 7.0));
    assert_eq!(l.cloud.viewpoint(), Some(DVec3::new(1.0, 2.0, 3.0)));
}

#[test]
fn xyz_and_csv_text() {
    let xyz = b"# a comment\n1 2 3 0.5\n\n4 5 6 0.25\n";
    let l = read_from_bytes(Path::new("p.xyz"), xyz.to_vec()).unwrap();
    assert_eq!(l.format, Format::Xyz);
    assert_eq!(l.fields, ["x", "y", "z", "field3"]);
    assert_eq!(l.cloud.world(1), DVec3::new(4.0, 5.0, 6.0));
    let csv = b"X,Y,Z,intensity,nx,ny,nz\n1,2,3,10,0,0,1\n500000.25,4500000.5,7,20,0,1,0\n";
    let l = read_from_bytes(Path::new("p.csv"), csv.to_vec()).unwrap();
    assert_eq!(l.format, Format::Csv);
    assert_eq!(l.cloud.world(1), DVec3::new(500000.25, 4500000.5, 7.0));
    assert_eq!(l.cloud.normals().unwrap()[1], Vec3::Y);
    assert_eq!(l.cloud.attribute("intensity").unwrap(), &[10.0, 20.0]);
}

#[cfg(feature = "las")]
fn write_las(path: &Path, world: &[[f64; 3]]) {
    let mut b = las::Builder::from((1, 2));
    b.point_format = las::point::Format::new(2).unwrap();
    b.point_format.is_compressed = path.extension().is_some_and(|e| e == "laz");
    b.transforms = las::Vector {
        x: las::Transform {
            scale: 0.0001,
            offset: 500_000.0,
        },
        y: las::Transform {
            scale: 0.0001,
            offset: 4_500_000.0,
        },
        z: las::Transform {
            scale: 0.0001,
            offset: 0.0,
        },
    };
    let header = b.into_header().unwrap();
    let mut w = las::Writer::from_path(path, header).unwrap();
    for (i, p) in world.iter().enumerate() {
        w.write_point(las::Point {
            x: p[0],
            y: p[1],
            z: p[2],
            intensity: i as u16 * 10,
            color: Some(las::Color {
                red: i as u16,
                green: 2,
                blue: 3,
            }),
            ..Default::default()
        })
        .unwrap();
    }
    w.close().unwrap();
}

#[cfg(feature = "las")]
#[test]
fn las_and_laz_keep_utm_coordinates_to_submillimetre() {
    let dir = tempfile::tempdir().unwrap();
    let world = utm_world();
    for (name, fmt) in [("g.las", Format::Las), ("g.laz", Format::Laz)] {
        let p = dir.path().join(name);
        write_las(&p, &world);
        let l = read(&p).unwrap();
        assert_eq!(l.format, fmt);
        assert_eq!(l.cloud.len(), world.len());
        assert!(
            l.cloud.origin().x > 400_000.0,
            "origin {:?}",
            l.cloud.origin()
        );
        for (i, w) in world.iter().enumerate() {
            let d = (l.cloud.world(i) - DVec3::from(*w)).abs().max_element();
            assert!(
                d < 1e-4,
                "{name} point {i}: {:?} vs {w:?}",
                l.cloud.world(i)
            );
        }
        assert_eq!(l.cloud.attribute("intensity").unwrap()[3], 30.0);
        assert_eq!(l.cloud.attribute("red").unwrap()[4], 4.0);
    }
}
