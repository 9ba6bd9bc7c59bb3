//! One test per error path: each bad input gives its typed error, and the message names the
//! file and the place (line, element, field, value).

use std::path::Path;

use d2reg::io::{read, read_from_bytes, read_matrix4, ReadError, ReadErrorKind};

fn read_as(name: &str, bytes: &[u8]) -> ReadError {
    match read_from_bytes(Path::new(name), bytes.to_vec()) {
        Ok(l) => panic!("{name}: expected an error, read {} points", l.cloud.len()),
        Err(e) => e,
    }
}

fn ply(format: &str, props: &str, n: usize, body: &[u8]) -> Vec<u8> {
    let mut v =
        format!("ply\nformat {format} 1.0\nelement vertex {n}\n{props}end_header\n").into_bytes();
    v.extend_from_slice(body);
    v
}

const XYZ_F: &str = "property float x\nproperty float y\nproperty float z\n";

fn pcd(fields: &str, data: &str, n: usize, body: &[u8]) -> Vec<u8> {
    let k = fields.split(' ').count();
    let mut v = format!(
        "VERSION 0.7\nFIELDS {fields}\nSIZE {}\nTYPE {}\nCOUNT {}\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA {data}\n",
        vec!["4"; k].join(" "),
        vec!["F"; k].join(" "),
        vec!["1"; k].join(" ")
    )
    .into_bytes();
    v.extend_from_slice(body);
    v
}

fn msg(e: &ReadError) -> String {
    e.to_string()
}

#[test]
fn missing_file_is_io_error_naming_the_path() {
    let e = read(Path::new("/no/such/cloud.ply")).unwrap_err();
    assert!(matches!(e.kind, ReadErrorKind::Io(_)));
    assert!(msg(&e).starts_with("/no/such/cloud.ply: "), "{e}");
}

#[test]
fn unknown_format() {
    let e = read_as("blob.bin", b"\x00\x01\x02garbage");
    assert!(
        matches!(e.kind, ReadErrorKind::UnknownFormat { .. }),
        "{e:?}"
    );
    assert!(
        msg(&e).contains("`.bin`") && msg(&e).contains("\\x00"),
        "{e}"
    );
}

#[test]
fn ply_header_without_end_header() {
    let e = read_as("a.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n");
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::UnterminatedHeader {
                expected: "end_header"
            }
        ),
        "{e:?}"
    );
}

#[test]
fn ply_unknown_property_type_names_line_field_and_type() {
    let e = read_as(
        "a.ply",
        &ply("ascii", "property float x\nproperty quad y\n", 0, b""),
    );
    match &e.kind {
        ReadErrorKind::UnknownType { line, field, ty } => {
            assert_eq!((*line, field.as_str(), ty.as_str()), (5, "y", "quad"));
        }
        k => panic!("{k:?}"),
    }
    assert!(
        msg(&e).contains("line 5") && msg(&e).contains("quad"),
        "{e}"
    );
}

#[test]
fn ply_unknown_format_encoding() {
    let e = read_as("a.ply", &ply("binary_middle_endian", XYZ_F, 0, b""));
    assert!(
        matches!(&e.kind, ReadErrorKind::UnsupportedEncoding { line: 2, value } if value == "binary_middle_endian"),
        "{e:?}"
    );
}

#[test]
fn ply_bad_header_keyword() {
    let e = read_as(
        "a.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproprety float x\nend_header\n1\n",
    );
    assert!(
        matches!(&e.kind, ReadErrorKind::BadHeader { line: 4, text, .. } if text.contains("proprety")),
        "{e:?}"
    );
}

#[test]
fn ply_bad_element_count() {
    let e = read_as(
        "a.ply",
        b"ply\nformat ascii 1.0\nelement vertex -5\nend_header\n",
    );
    assert!(
        matches!(e.kind, ReadErrorKind::BadHeader { line: 3, .. }),
        "{e:?}"
    );
}

#[test]
fn ply_without_vertex_element() {
    let e = read_as(
        "a.ply",
        b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int i\nend_header\n",
    );
    assert!(
        matches!(&e.kind, ReadErrorKind::MissingElement { found } if found == "face"),
        "{e:?}"
    );
}

#[test]
fn ply_without_z() {
    let e = read_as(
        "a.ply",
        &ply("ascii", "property float x\nproperty float y\n", 1, b"1 2\n"),
    );
    assert!(
        matches!(&e.kind, ReadErrorKind::MissingField { field } if field == "z"),
        "{e:?}"
    );
}

#[test]
fn ply_duplicate_property() {
    let e = read_as(
        "a.ply",
        &ply("ascii", "property float x\nproperty float x\n", 0, b""),
    );
    assert!(
        matches!(&e.kind, ReadErrorKind::DuplicateField { field } if field == "x"),
        "{e:?}"
    );
}

#[test]
fn ply_binary_truncated_names_element_and_sizes() {
    let e = read_as(
        "a.ply",
        &ply("binary_little_endian", XYZ_F, 10, &[0u8; 100]),
    );
    match &e.kind {
        ReadErrorKind::Truncated {
            element,
            count,
            needed,
            available,
        } => {
            assert_eq!(
                (element.as_str(), *count, *needed, *available),
                ("vertex", 10, 120, 100)
            );
        }
        k => panic!("{k:?}"),
    }
    assert!(
        msg(&e).contains("`vertex`") && msg(&e).contains("120"),
        "{e}"
    );
}

#[test]
fn ply_count_claiming_terabytes_is_refused_before_allocating() {
    // 10^12 records of 12 bytes would be 12 TB: must fail fast, not abort on allocation.
    let e = read_as(
        "a.ply",
        &ply("binary_little_endian", XYZ_F, 1_000_000_000_000, &[0u8; 24]),
    );
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::Truncated {
                needed: 12_000_000_000_000,
                ..
            }
        ),
        "{e:?}"
    );
    let e = read_as("a.ply", &ply("ascii", XYZ_F, 1_000_000_000_000, b"1 2 3\n"));
    assert!(
        matches!(e.kind, ReadErrorKind::TooFewRecords { found: 1, .. }),
        "{e:?}"
    );
}

#[test]
fn ply_binary_list_running_past_the_end() {
    let props = "property float x\nproperty float y\nproperty float z\nproperty list uchar int i\n";
    let mut body = vec![0u8; 12];
    body.push(200); // claims 200 ints, none follow
    let e = read_as("a.ply", &ply("binary_little_endian", props, 1, &body));
    assert!(
        matches!(&e.kind, ReadErrorKind::RecordPastEnd { .. }),
        "{e:?}"
    );
    assert!(msg(&e).contains("record 0"), "{e}");
}

#[test]
fn ply_ascii_too_few_records() {
    let e = read_as("a.ply", &ply("ascii", XYZ_F, 3, b"1 2 3\n4 5 6\n"));
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::TooFewRecords {
                expected: 3,
                found: 2,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn ply_ascii_wrong_value_count_names_the_line() {
    let e = read_as("a.ply", &ply("ascii", XYZ_F, 2, b"1 2 3\n4 5\n"));
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::WrongValueCount {
                line: 9,
                expected: 3,
                found: 2
            }
        ),
        "{e:?}"
    );
}

#[test]
fn ply_ascii_short_line_counts_every_missing_value() {
    // One value of four: the line needs four (it said "expected 2" before).
    let props = "property float x\nproperty float y\nproperty float z\nproperty float w\n";
    let e = read_as("a.ply", &ply("ascii", props, 2, b"1 2 3 4\n7\n"));
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::WrongValueCount {
                line: 10,
                expected: 4,
                found: 1
            }
        ),
        "{e:?}"
    );
    // A list whose count runs past the line, followed by one more property: 3 + (1 + 5) + 1.
    let props = "property float x\nproperty float y\nproperty float z\n\
                 property list uchar int i\nproperty float w\n";
    let e = read_as("a.ply", &ply("ascii", props, 1, b"1 2 3 5 1 2\n"));
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::WrongValueCount {
                expected: 10,
                found: 6,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn ply_ascii_list_count_must_be_a_whole_number() {
    // PLY allows float count types; `inf` used to overflow the token index (a panic in debug
    // builds, a silently misparsed line in release), and 2.7 was taken as 2.
    let props = "property float x\nproperty float y\nproperty float z\n\
                 property list float int i\n";
    for count in ["inf", "1e300", "2.7", "-1", "nan"] {
        let body = format!("1 2 3 {count} 4 5\n");
        let e = read_as("a.ply", &ply("ascii", props, 1, body.as_bytes()));
        match &e.kind {
            ReadErrorKind::BadValue { field, value, .. } => {
                assert_eq!((field.as_str(), value.as_str()), ("i", count), "{e}")
            }
            k => panic!("{count}: {k:?}"),
        }
    }
    // Whole, finite counts far beyond the line (1e20 as a float, 1e300 as a double): the
    // line is short, and the count of values it needs saturates rather than overflows.
    for (ty, count) in [("float", "1e20"), ("double", "1e300")] {
        let props = format!(
            "property float x\nproperty float y\nproperty float z\nproperty list {ty} int i\n"
        );
        let body = format!("1 2 3 {count} 4 5\n");
        let e = read_as("a.ply", &ply("ascii", &props, 1, body.as_bytes()));
        assert!(
            matches!(e.kind, ReadErrorKind::WrongValueCount { found: 6, .. }),
            "{ty} {count}: {e:?}"
        );
    }
    // A whole float count is fine.
    let ok = ply("ascii", props, 1, b"1 2 3 2.0 4 5\n");
    let cloud = read_from_bytes(Path::new("a.ply"), ok).unwrap().cloud;
    assert_eq!(cloud.len(), 1);
}

#[test]
fn ply_ascii_bad_value_names_line_field_value() {
    let e = read_as("a.ply", &ply("ascii", XYZ_F, 2, b"1 2 3\n4 five 6\n"));
    match &e.kind {
        ReadErrorKind::BadValue {
            line, field, value, ..
        } => {
            assert_eq!((*line, field.as_str(), value.as_str()), (9, "y", "five"));
        }
        k => panic!("{k:?}"),
    }
    assert_eq!(
        msg(&e),
        "a.ply: line 9: field `y`: `five` is not a valid float32"
    );
}

#[test]
fn ply_ascii_integer_out_of_range() {
    let props = "property float x\nproperty float y\nproperty float z\nproperty uchar red\n";
    let e = read_as("a.ply", &ply("ascii", props, 1, b"1 2 3 300\n"));
    assert!(
        matches!(&e.kind, ReadErrorKind::BadValue { field, value, .. } if field == "red" && value == "300"),
        "{e:?}"
    );
}

#[test]
fn ply_not_utf8_data() {
    let e = read_as("a.ply", &ply("ascii", XYZ_F, 1, b"1 \xff 3\n"));
    assert!(
        matches!(e.kind, ReadErrorKind::NotText { line: 8 }),
        "{e:?}"
    );
}

#[test]
fn empty_cloud() {
    let e = read_as("a.ply", &ply("binary_little_endian", XYZ_F, 0, b""));
    assert!(matches!(e.kind, ReadErrorKind::Empty), "{e:?}");
    let e = read_as("a.xyz", b"# only a comment\n\n");
    assert!(matches!(e.kind, ReadErrorKind::Empty), "{e:?}");
}

#[test]
fn only_non_finite_points() {
    let e = read_as("a.pcd", &pcd("x y z", "ascii", 2, b"nan 0 0\n1 inf 2\n"));
    assert!(
        matches!(e.kind, ReadErrorKind::AllInvalid { points: 2 }),
        "{e:?}"
    );
}

#[test]
fn pcd_without_data_line() {
    let e = read_as("a.pcd", b"VERSION 0.7\nFIELDS x y z\nPOINTS 1\n");
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::UnterminatedHeader { expected: "DATA" }
        ),
        "{e:?}"
    );
}

#[test]
fn pcd_size_list_shorter_than_fields() {
    let e = read_as(
        "a.pcd",
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n",
    );
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::CountMismatch {
                line: 3,
                expected: 3,
                found: 2,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn pcd_points_disagreeing_with_width_height() {
    let e = read_as(
        "a.pcd",
        b"FIELDS x y z\nWIDTH 4\nHEIGHT 2\nPOINTS 7\nDATA ascii\n",
    );
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::CountMismatch {
                line: 4,
                expected: 8,
                found: 7,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(msg(&e).contains("POINTS"), "{e}");
}

#[test]
fn pcd_unknown_type() {
    let e = read_as(
        "a.pcd",
        b"FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n",
    );
    assert!(
        matches!(&e.kind, ReadErrorKind::UnknownType { line: 3, field, .. } if field == "z"),
        "{e:?}"
    );
}

#[test]
fn pcd_unknown_data_encoding() {
    let e = read_as("a.pcd", &pcd("x y z", "binary_squashed", 1, b""));
    assert!(
        matches!(&e.kind, ReadErrorKind::UnsupportedEncoding { value, .. } if value == "binary_squashed"),
        "{e:?}"
    );
}

#[test]
fn pcd_bad_viewpoint() {
    let e = read_as(
        "a.pcd",
        b"FIELDS x y z\nVIEWPOINT 0 0 0 1 0 0\nPOINTS 1\nDATA ascii\n1 2 3\n",
    );
    assert!(
        matches!(e.kind, ReadErrorKind::BadHeader { line: 2, .. }),
        "{e:?}"
    );
}

#[test]
fn pcd_binary_truncated_and_huge_counts() {
    let e = read_as("a.pcd", &pcd("x y z", "binary", 5, &[0u8; 59]));
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::Truncated {
                needed: 60,
                available: 59,
                ..
            }
        ),
        "{e:?}"
    );
    let e = read_as("a.pcd", &pcd("x y z", "binary", usize::MAX / 2, &[0u8; 12]));
    assert!(matches!(e.kind, ReadErrorKind::Truncated { .. }), "{e:?}");
}

#[test]
fn pcd_compressed_with_lying_sizes() {
    // Missing size words.
    let e = read_as("a.pcd", &pcd("x y z", "binary_compressed", 1, &[1, 0]));
    assert!(matches!(e.kind, ReadErrorKind::Decompress { .. }), "{e:?}");
    // Uncompressed size that does not match POINTS x 12.
    let mut body = 4u32.to_le_bytes().to_vec();
    body.extend(13u32.to_le_bytes());
    body.extend([0u8; 4]);
    let e = read_as("a.pcd", &pcd("x y z", "binary_compressed", 1, &body));
    assert!(matches!(e.kind, ReadErrorKind::Decompress { .. }), "{e:?}");
    // A gigabyte claimed from 4 compressed bytes.
    let n = 100_000_000usize;
    let mut body = 4u32.to_le_bytes().to_vec();
    body.extend(((n * 12) as u32).to_le_bytes());
    body.extend([0u8; 4]);
    let e = read_as("a.pcd", &pcd("x y z", "binary_compressed", n, &body));
    assert!(
        matches!(&e.kind, ReadErrorKind::Decompress { problem } if problem.contains("cannot expand")),
        "{e:?}"
    );
    // More compressed bytes claimed than follow: named as the size word's claim, not as the
    // points' (ASCII data under DATA binary_compressed said "361 records needing 892350000
    // bytes", its first four characters read as a size).
    let mut body = 400u32.to_le_bytes().to_vec();
    body.extend(12u32.to_le_bytes());
    let e = read_as("a.pcd", &pcd("x y z", "binary_compressed", 1, &body));
    assert!(
        matches!(&e.kind, ReadErrorKind::Decompress { problem }
            if problem.contains("declares 400 compressed bytes, but only 0 follow")),
        "{e:?}"
    );
    // Bytes after a valid compressed block (one LZF literal run of the 12 bytes of one point).
    let mut body = 13u32.to_le_bytes().to_vec();
    body.extend(12u32.to_le_bytes());
    body.push(11);
    for v in [1.0f32, 2.0, 3.0] {
        body.extend(v.to_le_bytes());
    }
    let ok = pcd("x y z", "binary_compressed", 1, &body);
    let cloud = read_from_bytes(Path::new("a.pcd"), ok).unwrap().cloud;
    assert_eq!(cloud.world(0), glam::DVec3::new(1.0, 2.0, 3.0));
    body.extend([7u8; 12]);
    let e = read_as("a.pcd", &pcd("x y z", "binary_compressed", 1, &body));
    assert!(
        matches!(&e.kind, ReadErrorKind::ExtraData { at, .. } if at.starts_with("byte 21 ")),
        "{e:?}"
    );
    // Garbage where LZF data should be.
    let mut body = 6u32.to_le_bytes().to_vec();
    body.extend(12u32.to_le_bytes());
    body.extend([0xffu8; 6]);
    let e = read_as("a.pcd", &pcd("x y z", "binary_compressed", 1, &body));
    assert!(matches!(e.kind, ReadErrorKind::Decompress { .. }), "{e:?}");
}

#[test]
fn pcd_field_of_many_components_reads_every_one() {
    // COUNT 200000 on a one-point file: 200,000 columns, read in time linear in their number
    // (the duplicate check and the attribute setter each scanned the earlier names, a
    // quadratic loop that made a 1 MB file take minutes).
    let k = 200_000usize;
    let mut v = format!(
        "VERSION 0.7\nFIELDS x y z a\nSIZE 4 4 4 1\nTYPE F F F U\nCOUNT 1 1 1 {k}\nWIDTH 1\n\
         HEIGHT 1\nPOINTS 1\nDATA binary\n"
    )
    .into_bytes();
    for c in [1.0f32, 2.0, 3.0] {
        v.extend(c.to_le_bytes());
    }
    v.extend((0..k).map(|i| (i % 251) as u8));
    let cloud = read_from_bytes(Path::new("a.pcd"), v).unwrap().cloud;
    let attrs = cloud.attributes();
    assert_eq!(attrs.len(), k);
    for i in [0, 1, 250, 251, k - 1] {
        assert_eq!(attrs[i].name, format!("a_{i}"));
        assert_eq!(attrs[i].values, vec![(i % 251) as f32]);
    }
}

#[test]
fn pcd_ascii_bad_value_and_counts() {
    let e = read_as("a.pcd", &pcd("x y z", "ascii", 2, b"1 2 3\n1 2 x3\n"));
    assert!(
        matches!(&e.kind, ReadErrorKind::BadValue { line: 11, field, value, .. } if field == "z" && value == "x3"),
        "{e:?}"
    );
    let e = read_as("a.pcd", &pcd("x y z", "ascii", 1, b"1 2 3 4\n"));
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::WrongValueCount {
                line: 10,
                expected: 3,
                found: 4
            }
        ),
        "{e:?}"
    );
    let e = read_as("a.pcd", &pcd("x y z", "ascii", 3, b"1 2 3\n"));
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::TooFewRecords {
                expected: 3,
                found: 1,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn text_wrong_column_count_and_bad_number() {
    let e = read_as("a.xyz", b"1 2 3\n4 5\n");
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::WrongValueCount {
                line: 2,
                expected: 3,
                found: 2
            }
        ),
        "{e:?}"
    );
    let e = read_as("a.csv", b"x,y,z\n1,2,3\n4,,6\n");
    assert!(
        matches!(&e.kind, ReadErrorKind::BadValue { line: 3, field, .. } if field == "y"),
        "{e:?}"
    );
    let e = read_as("a.xyz", b"a b c\n1 2 3\n");
    assert!(
        matches!(&e.kind, ReadErrorKind::MissingField { field } if field == "x"),
        "{e:?}"
    );
}

#[test]
fn binary_garbage_with_a_text_extension() {
    let e = read_as("a.xyz", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR");
    assert!(
        matches!(e.kind, ReadErrorKind::NotText { line: 1 }),
        "{e:?}"
    );
}

#[cfg(feature = "las")]
fn las_bytes(compressed: bool) -> Vec<u8> {
    let mut b = las::Builder::from((1, 2));
    b.point_format = las::point::Format::new(0).unwrap();
    b.point_format.is_compressed = compressed;
    let mut w =
        las::Writer::new(std::io::Cursor::new(Vec::new()), b.into_header().unwrap()).unwrap();
    for i in 0..100 {
        let p = las::Point {
            x: i as f64,
            y: 2.0,
            z: 3.0,
            ..Default::default()
        };
        w.write_point(p).unwrap();
    }
    w.into_inner().unwrap().into_inner()
}

#[cfg(feature = "las")]
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

#[cfg(not(feature = "las"))]
#[test]
fn las_without_the_feature_names_the_feature() {
    let e = read_as("a.las", b"LASF\0\0\0\0");
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::FeatureDisabled { feature: "las", .. }
        ),
        "{e:?}"
    );
    assert!(msg(&e).contains("`las` feature"), "{}", msg(&e));
}

#[cfg(feature = "las")]
#[test]
fn las_garbage_header() {
    let mut bytes = b"LASF".to_vec();
    bytes.extend([0u8; 50]);
    let e = read_as("a.las", &bytes);
    assert!(matches!(e.kind, ReadErrorKind::Las(_)), "{e:?}");
}

#[cfg(feature = "las")]
#[test]
fn las_zero_or_non_finite_scale() {
    // LAS 1.2 scale factors: x, y, z as f64 at bytes 131, 139, 147. A zero scale would collapse
    // every point onto a plane through the offset.
    for (at, axis, scale) in [
        (139, 'y', 0.0),
        (147, 'z', f64::NAN),
        (131, 'x', f64::INFINITY),
    ] {
        let mut b = las_bytes(false);
        b[at..at + 8].copy_from_slice(&scale.to_le_bytes());
        let e = read_as("a.las", &b);
        assert!(
            matches!(e.kind, ReadErrorKind::LasBadScale { axis: a, .. } if a == axis),
            "{e:?}"
        );
        assert!(
            msg(&e).contains(&format!("the {axis} scale factor is")),
            "{}",
            msg(&e)
        );
    }
}

#[cfg(feature = "las")]
#[test]
fn las_point_count_beyond_the_file() {
    let mut b = las_bytes(false);
    assert!(read_from_bytes(Path::new("a.las"), b.clone()).is_ok());
    // LAS 1.2 "number of point records" is the u32 at byte 107.
    b[107..111].copy_from_slice(&4_000_000_000u32.to_le_bytes());
    let e = read_as("a.las", &b);
    // The bytes that follow the header and its records, not the whole file: 100 points of 20
    // bytes each (format 0) after them.
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::Truncated {
                available: 2000,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::Truncated {
                count: 4_000_000_000,
                ..
            }
        ),
        "{e:?}"
    );
}

#[cfg(feature = "las")]
#[test]
fn laz_chunk_table_and_point_count_lies() {
    let good = las_bytes(true);
    assert!(read_from_bytes(Path::new("a.laz"), good.clone()).is_ok());
    // The chunk-table offset is the first i64 of the point data; its chunk count the u32 at +4.
    let data = u32_at(&good, 96) as usize;
    let table = u64::from_le_bytes(good[data..data + 8].try_into().unwrap()) as usize;
    let mut b = good.clone();
    b[table + 4..table + 8].copy_from_slice(&u32::MAX.to_le_bytes());
    let e = read_as("a.laz", &b);
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::LasTooLarge {
                what: "LAZ chunk table",
                ..
            }
        ),
        "{e:?}"
    );
    let mut b = good;
    b[107..111].copy_from_slice(&u32::MAX.to_le_bytes());
    let e = read_as("a.laz", &b);
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::LasTooLarge {
                what: "compressed points",
                ..
            }
        ),
        "{e:?}"
    );
    assert!(
        msg(&e).starts_with("a.laz: LAS/LAZ: compressed points claims 4294967295"),
        "{e}"
    );
}

fn matrix_err(text: &str) -> ReadError {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.txt");
    std::fs::write(&p, text).unwrap();
    read_matrix4(&p).unwrap_err()
}

#[test]
fn matrix_errors_name_line_and_token() {
    let e = matrix_err("1 0 0 0\n0 1 0 0\n0 0 1 zero\n0 0 0 1\n");
    assert!(
        matches!(&e.kind, ReadErrorKind::BadValue { line: 3, value, .. } if value == "zero"),
        "{e:?}"
    );
    assert!(
        msg(&e).contains("line 3") && msg(&e).contains("zero"),
        "{e}"
    );
    let e = matrix_err("1 0 0 0\n0 1 0 0\n0 0 1 0\nNaN 0 0 1\n");
    assert!(
        matches!(&e.kind, ReadErrorKind::NonFinite { line: 4, value } if value == "NaN"),
        "{e:?}"
    );
    let e = matrix_err("1 0 0 0\n0 1 0 inf\n0 0 1 0\n0 0 0 1\n");
    assert!(
        matches!(e.kind, ReadErrorKind::NonFinite { line: 2, .. }),
        "{e:?}"
    );
    let e = matrix_err("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n");
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::WrongValueCount {
                line: 2,
                expected: 4,
                found: 3
            }
        ),
        "{e:?}"
    );
    let e = matrix_err("1 0 0 0\n0 1 0 0\n0 0 1 0\n");
    assert!(
        matches!(e.kind, ReadErrorKind::WrongRowCount { found: 3 }),
        "{e:?}"
    );
    let e = matrix_err("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n0 0 0 1\n");
    assert!(
        matches!(e.kind, ReadErrorKind::WrongRowCount { found: 5 }),
        "{e:?}"
    );
}

#[test]
fn absurd_coordinates_are_refused_not_turned_into_infinities() {
    let e = read_as("a.xyz", b"1 2 3\n4 5e300 6\n");
    assert!(
        matches!(e.kind, ReadErrorKind::CoordinateOutOfRange { point: 1, value, .. } if value == 5e300),
        "{e:?}"
    );
    assert!(msg(&e).contains("point 1"), "{e}");
}

#[cfg(feature = "las")]
#[test]
fn las14_extended_vlr_longer_than_the_file() {
    let mut b = las::Builder::from((1, 4));
    b.point_format = las::point::Format::new(6).unwrap();
    b.evlrs.push(las::Vlr {
        user_id: "test".into(),
        record_id: 1,
        description: "x".into(),
        data: vec![7; 100],
    });
    let mut w =
        las::Writer::new(std::io::Cursor::new(Vec::new()), b.into_header().unwrap()).unwrap();
    w.write_point(las::Point {
        x: 1.0,
        y: 2.0,
        z: 3.0,
        gps_time: Some(0.0),
        ..Default::default()
    })
    .unwrap();
    let good = w.into_inner().unwrap().into_inner();
    assert!(read_from_bytes(Path::new("a.las"), good.clone()).is_ok());
    // LAS 1.4: start of the first EVLR is the u64 at byte 235; its record length is at +20.
    let start = u64::from_le_bytes(good[235..243].try_into().unwrap()) as usize;
    let mut b = good;
    b[start + 20..start + 28].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let e = read_as("a.las", &b);
    assert!(
        matches!(e.kind, ReadErrorKind::LasTooLarge { what: "extended VLR", claimed, .. } if claimed == 1 << 40),
        "{e:?}"
    );
}

#[test]
fn data_beyond_the_declared_counts() {
    // Headers that declare fewer records than the file holds: an error naming where the
    // undeclared data begins, not a silently shortened cloud.
    let rec = |n: usize| -> Vec<u8> {
        (0..3 * n)
            .flat_map(|i| (i as f32 + 1.0).to_le_bytes())
            .collect()
    };
    let e = read_as("a.ply", &ply("binary_little_endian", XYZ_F, 2, &rec(3)));
    assert!(matches!(e.kind, ReadErrorKind::ExtraData { .. }), "{e:?}");
    assert!(
        msg(&e).starts_with("a.ply: byte 24 of the data (12 bytes after the declared records)")
            && msg(&e).contains("element `vertex`: 2 records"),
        "{e}"
    );
    let e = read_as("a.ply", &ply("ascii", XYZ_F, 2, b"1 2 3\n4 5 6\n\n7 8 9\n"));
    assert!(
        msg(&e).starts_with("a.ply: line 11: more data than the header declares"),
        "{e}"
    );
    let e = read_as("a.pcd", &pcd("x y z", "binary", 2, &rec(3)));
    assert!(
        msg(&e).starts_with("a.pcd: byte 24 of the data") && msg(&e).contains("POINTS 2"),
        "{e}"
    );
    let e = read_as("a.pcd", &pcd("x y z", "ascii", 2, b"1 2 3\n4 5 6\n7 8 9\n"));
    assert!(msg(&e).starts_with("a.pcd: line 12: more data"), "{e}");
    // Elements after the vertices are part of the declared data; a newline or NUL padding at
    // the end is not undeclared data.
    let face = "property float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n";
    let mut body = rec(3);
    body.push(3);
    for i in 0..3i32 {
        body.extend(i.to_le_bytes());
    }
    body.extend(b"\n\0");
    let ok = ply("binary_little_endian", face, 3, &body);
    assert_eq!(
        read_from_bytes(Path::new("a.ply"), ok).unwrap().cloud.len(),
        3
    );
    let ok = ply("ascii", face, 3, b"1 2 3\n4 5 6\n7 8 9\n3 0 1 2\n\n");
    assert_eq!(
        read_from_bytes(Path::new("a.ply"), ok).unwrap().cloud.len(),
        3
    );
    // A face element declared but missing is a shortfall like any other.
    let e = read_as("a.ply", &ply("ascii", face, 3, b"1 2 3\n4 5 6\n7 8 9\n"));
    assert!(
        matches!(e.kind, ReadErrorKind::TooFewRecords { ref element, found: 0, .. } if element == "face"),
        "{e:?}"
    );
    let mut b = pcd("x y z", "binary", 2, &rec(2));
    b.push(b'\n');
    assert_eq!(
        read_from_bytes(Path::new("a.pcd"), b).unwrap().cloud.len(),
        2
    );
}

#[test]
fn devices_and_endless_headers_are_refused_before_reading() {
    // /dev/zero would be read forever.
    #[cfg(unix)]
    {
        let e = read(Path::new("/dev/zero")).unwrap_err();
        assert!(
            msg(&e).starts_with("/dev/zero: ") && msg(&e).contains("device"),
            "{e}"
        );
    }
    // A large PLY whose header never ends: refused after its first few MiB, not read whole.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("big.ply");
    let f = std::fs::File::create(&p).unwrap();
    use std::io::Write;
    let mut w = std::io::BufWriter::new(&f);
    w.write_all(b"ply\nformat ascii 1.0\n").unwrap();
    drop(w);
    // Sparse: a gigabyte of holes costs no disk.
    f.set_len(1 << 30).unwrap();
    let e = read(&p).unwrap_err();
    assert!(
        matches!(
            e.kind,
            ReadErrorKind::HeaderTooLong {
                expected: "end_header",
                ..
            }
        ),
        "{e:?}"
    );
    // A valid file past the limit reads whole: its first bytes, checked, then the rest.
    let n = 500_000;
    let body: Vec<u8> = (0..3 * n)
        .flat_map(|i| (i as f32 * 1e-3).to_le_bytes())
        .collect();
    let big = dir.path().join("valid.ply");
    std::fs::write(&big, ply("binary_little_endian", XYZ_F, n, &body)).unwrap();
    assert!(std::fs::metadata(&big).unwrap().len() > 4 << 20);
    let cloud = read(&big).unwrap().cloud;
    assert_eq!(cloud.len(), n);
    let last = cloud.world(n - 1);
    let want = ((3 * n - 1) as f32 * 1e-3) as f64;
    assert!((last.z - want).abs() < 1e-3, "{last:?}");
}

#[test]
fn ply_with_two_vertex_elements() {
    let mut b = ply("ascii", XYZ_F, 1, b"");
    let at = b.windows(10).position(|w| w == b"end_header").unwrap();
    b.splice(at..at, format!("element vertex 1\n{XYZ_F}").into_bytes());
    b.extend(b"1 2 3\n4 5 6\n");
    let e = read_as("a.ply", &b);
    assert!(
        matches!(e.kind, ReadErrorKind::BadHeader { line: 7, .. })
            && msg(&e).contains("already declared"),
        "{e:?}"
    );
}

#[cfg(unix)]
#[test]
fn devices_are_refused_before_reading() {
    // `/dev/zero` never ends: a cloud or a matrix read from it would fill the memory.
    let zero = Path::new("/dev/zero");
    let e = read(zero).unwrap_err();
    assert!(
        matches!(&e.kind, ReadErrorKind::Io(_)) && msg(&e).contains("not a point cloud file"),
        "{e}"
    );
    let e = read_matrix4(zero).unwrap_err();
    assert!(msg(&e).contains("device or socket, not a text file"), "{e}");
}
