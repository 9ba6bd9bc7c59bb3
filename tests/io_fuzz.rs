//! Mutated files (truncated, bytes flipped, header counts edited) read as `Ok` or `Err`, never a
//! panic, never an abort on a huge allocation.

use std::path::Path;
use std::sync::OnceLock;

use d2reg::io::{read_from_bytes, write_pcd, write_ply, PcdEncoding};
use d2reg::PointCloud;
use glam::Vec3;
use proptest::prelude::*;

/// (file name for detection, bytes) of small valid files in every format.
fn corpus() -> &'static Vec<(String, Vec<u8>)> {
    static C: OnceLock<Vec<(String, Vec<u8>)>> = OnceLock::new();
    C.get_or_init(|| {
        let mut v: Vec<(String, Vec<u8>)> = Vec::new();
        let pts: Vec<[f64; 3]> =
            (0..20).map(|i| [i as f64 * 0.3, (i * i) as f64 * 0.01, 5.0 - i as f64]).collect();
        let mut c = PointCloud::from_world(&pts).cloud;
        c.set_normals(Some(vec![Vec3::Z; 20])).unwrap();
        c.set_attribute("intensity", (0..20).map(|i| i as f32).collect()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.ply");
        write_ply(&p, &c).unwrap();
        v.push(("a.ply".into(), std::fs::read(&p).unwrap()));
        for (enc, name) in [(PcdEncoding::Ascii, "a.pcd"), (PcdEncoding::Binary, "b.pcd")] {
            let p = dir.path().join(name);
            write_pcd(&p, &c, enc).unwrap();
            v.push((name.into(), std::fs::read(&p).unwrap()));
        }
        // PLY ascii with a list element before the vertices, and big-endian with a list property.
        v.push((
            "c.ply".into(),
            b"ply\nformat ascii 1.0\ncomment x\nelement face 2\nproperty list uchar int vi\n\
              element vertex 3\nproperty float x\nproperty float y\nproperty double z\n\
              property uchar red\nend_header\n3 0 1 2\n2 1 2\n0 0 0 1\n1 0 0 2\n0 1 0 255\n"
                .to_vec(),
        ));
        let mut be = b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\n\
                       property float y\nproperty float z\nproperty list uint8 int16 l\nend_header\n"
            .to_vec();
        for i in 0..3u8 {
            for k in 0..3 {
                be.extend((f32::from(i) + k as f32).to_be_bytes());
            }
            be.push(i);
            for _ in 0..i {
                be.extend(7i16.to_be_bytes());
            }
        }
        v.push(("d.ply".into(), be));
        // PCD binary_compressed.
        let mut raw = Vec::new();
        for k in 0..3 {
            for i in 0..16 {
                raw.extend(((i % 4) as f32 + k as f32).to_le_bytes());
            }
        }
        let comp = lzf::compress(&raw).unwrap();
        let mut f = b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n\
                      WIDTH 16\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 16\nDATA binary_compressed\n"
            .to_vec();
        f.extend((comp.len() as u32).to_le_bytes());
        f.extend((raw.len() as u32).to_le_bytes());
        f.extend(comp);
        v.push(("c.pcd".into(), f));
        v.push(("a.xyz".into(), b"# c\n1 2 3\n4 5 6 \n\n7 8 9\n".to_vec()));
        v.push(("a.csv".into(), b"x,y,z,i\n1,2,3,4\n5,6,7,8\n".to_vec()));
        #[cfg(feature = "las")]
        for (name, compressed) in [("a.las", false), ("a.laz", true)] {
            let mut b = las::Builder::from((1, 2));
            b.point_format = las::point::Format::new(1).unwrap();
            b.point_format.is_compressed = compressed;
            let mut w = las::Writer::new(std::io::Cursor::new(Vec::new()), b.into_header().unwrap()).unwrap();
            for p in &pts {
                w.write_point(las::Point { x: p[0], y: p[1], z: p[2], gps_time: Some(1.0), ..Default::default() })
                    .unwrap();
            }
            v.push((name.into(), w.into_inner().unwrap().into_inner()));
        }
        let real = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/");
        for f in ["pcl/bun0.pcd", "pcl/bun4.pcd"] {
            v.push((f.into(), std::fs::read(format!("{real}{f}")).unwrap()));
        }
        // The first 200 points of a real binary PLY, with its count edited to match.
        let src = std::fs::read(format!("{real}small_gicp/source.ply")).unwrap();
        let end = src.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let head = String::from_utf8_lossy(&src[..end]).replace("69792", "200");
        let mut s = head.into_bytes();
        s.extend(&src[end..end + 200 * 16]);
        v.push(("source.ply".into(), s));
        // Every corpus file must itself be valid, or the mutations test nothing.
        for (name, bytes) in &v {
            read_from_bytes(Path::new(name), bytes.clone())
                .unwrap_or_else(|e| panic!("corpus file {name} does not read: {e}"));
        }
        v
    })
}

#[derive(Clone, Debug)]
enum Mutation {
    Truncate(usize),
    Flip(Vec<(usize, u8)>),
    /// Replace the `n`th run of digits in the first 600 bytes by `value`.
    EditCount(usize, String),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        any::<usize>().prop_map(Mutation::Truncate),
        prop::collection::vec((any::<usize>(), any::<u8>()), 1..8).prop_map(Mutation::Flip),
        (
            any::<usize>(),
            prop_oneof![
                Just("0".to_string()),
                Just("1".to_string()),
                Just("4294967295".to_string()),
                Just("18446744073709551615".to_string()),
                Just("99999999999999999999999".to_string()),
                Just("-1".to_string()),
                (0u64..100_000).prop_map(|v| v.to_string()),
            ]
        )
            .prop_map(|(i, v)| Mutation::EditCount(i, v)),
    ]
}

fn apply(bytes: &[u8], m: &Mutation) -> Vec<u8> {
    match m {
        Mutation::Truncate(n) => bytes[..n % (bytes.len() + 1)].to_vec(),
        Mutation::Flip(flips) => {
            let mut b = bytes.to_vec();
            for (pos, x) in flips {
                let i = pos % b.len();
                b[i] ^= x | 1;
            }
            b
        }
        Mutation::EditCount(n, value) => {
            let head = &bytes[..bytes.len().min(600)];
            let mut runs = Vec::new();
            let mut i = 0;
            while i < head.len() {
                if head[i].is_ascii_digit() {
                    let s = i;
                    while i < head.len() && head[i].is_ascii_digit() {
                        i += 1;
                    }
                    runs.push((s, i));
                } else {
                    i += 1;
                }
            }
            if runs.is_empty() {
                return bytes.to_vec();
            }
            let (s, e) = runs[n % runs.len()];
            let mut b = bytes[..s].to_vec();
            b.extend(value.as_bytes());
            b.extend(&bytes[e..]);
            b
        }
    }
}

proptest! {
    // 400 cases run in well under a second; set PROPTEST_CASES for a longer hunt.
    #![proptest_config(ProptestConfig {
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(400),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn mutated_files_never_panic(file in any::<usize>(), m in mutation()) {
        let c = corpus();
        let (name, bytes) = &c[file % c.len()];
        let mutated = apply(bytes, &m);
        if std::env::var_os("D2REG_FUZZ_TRACE").is_some() { eprintln!("{name} {m:?}"); }
        match read_from_bytes(Path::new(name), mutated) {
            Ok(l) => {
                // A successful read is a valid cloud.
                prop_assert!(!l.cloud.is_empty());
                prop_assert!(l.cloud.positions().iter().all(|p| p.is_finite()));
            }
            Err(e) => {
                // And an error names the file.
                prop_assert!(e.to_string().starts_with(name.as_str()));
            }
        }
    }
}
