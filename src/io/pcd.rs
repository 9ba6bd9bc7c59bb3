//! PCD (Point Cloud Library): `DATA ascii`, `binary` and `binary_compressed` (LZF,
//! column-major), any FIELDS/SIZE/TYPE/COUNT, versions 0.5 to 0.7.

use std::io::Write;

use glam::DVec3;

use super::error::ReadErrorKind;
use super::scalar::{decode_column, decode_xyz_f32, push, ScalarType};
use super::table::{Column, CURVATURE_NAMES};
use super::{header_lines, Format, Parsed};
use crate::cloud::PointCloud;

/// How [`super::write_pcd`] encodes the data section.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PcdEncoding {
    /// `DATA ascii`: one line of text per point.
    Ascii,
    /// `DATA binary`: little-endian fixed-size records.
    Binary,
}

/// One PCD field: name (None for `_` padding), type, and its COUNT.
struct Field {
    name: Option<String>,
    ty: ScalarType,
    count: usize,
}

/// Largest expansion LZF can achieve (a 3-byte back-reference copies at most 264 bytes), with
/// slack: an uncompressed size beyond this is a lie, caught before allocating it.
const LZF_MAX_RATIO: u64 = 100;

/// Parses a whole PCD file.
pub(crate) fn read(bytes: &[u8]) -> Result<Parsed, ReadErrorKind> {
    let (lines, data_start) = header_lines(bytes, "DATA", |l| l.starts_with("DATA"))?;
    let mut names: Option<(usize, Vec<String>)> = None;
    let mut sizes: Option<(usize, Vec<usize>)> = None;
    let mut types: Option<(usize, Vec<String>)> = None;
    let mut counts: Option<(usize, Vec<usize>)> = None;
    let (mut width, mut height, mut points) = (None, None, None);
    let mut viewpoint = None;
    let mut data = None;
    for &(line, text) in &lines {
        let bad = |problem: &str| ReadErrorKind::BadHeader {
            line,
            text: text.to_string(),
            problem: problem.to_string(),
        };
        let toks: Vec<&str> = text.split_ascii_whitespace().collect();
        let Some((&key, vals)) = toks.split_first() else {
            continue;
        };
        let nums = |what: &str| -> Result<Vec<usize>, ReadErrorKind> {
            vals.iter()
                .map(|v| v.parse::<usize>().map_err(|_| bad(what)))
                .collect()
        };
        let one = |what: &str| -> Result<u64, ReadErrorKind> {
            match vals {
                [v] => v.parse::<u64>().map_err(|_| bad(what)),
                _ => Err(bad(what)),
            }
        };
        match key {
            k if k.starts_with('#') => {}
            "VERSION" => {}
            "FIELDS" | "COLUMNS" => {
                names = Some((line, vals.iter().map(|s| s.to_string()).collect()));
            }
            "SIZE" => sizes = Some((line, nums("SIZE takes byte counts")?)),
            "TYPE" => types = Some((line, vals.iter().map(|s| s.to_string()).collect())),
            "COUNT" => counts = Some((line, nums("COUNT takes counts")?)),
            "WIDTH" => width = Some((line, one("WIDTH takes one count")?)),
            "HEIGHT" => height = Some((line, one("HEIGHT takes one count")?)),
            "POINTS" => points = Some((line, one("POINTS takes one count")?)),
            "VIEWPOINT" => {
                let v: Vec<f64> = vals
                    .iter()
                    .map(|v| v.parse::<f64>().ok().filter(|x| x.is_finite()))
                    .collect::<Option<_>>()
                    .filter(|v: &Vec<f64>| v.len() == 7)
                    .ok_or_else(|| bad("VIEWPOINT takes 7 finite numbers: tx ty tz qw qx qy qz"))?;
                viewpoint = Some(DVec3::new(v[0], v[1], v[2]));
            }
            "DATA" => {
                data = Some(match vals {
                    ["ascii"] => Format::PcdAscii,
                    ["binary"] => Format::PcdBinary,
                    ["binary_compressed"] => Format::PcdBinaryCompressed,
                    _ => {
                        return Err(ReadErrorKind::UnsupportedEncoding {
                            line,
                            value: vals.join(" "),
                        })
                    }
                })
            }
            _ => return Err(bad("unknown keyword")),
        }
    }
    let data_line = lines.len();
    let format = data.ok_or(ReadErrorKind::UnterminatedHeader { expected: "DATA" })?;
    let (fline, names) = names.ok_or_else(|| ReadErrorKind::MissingField {
        field: "FIELDS".into(),
    })?;
    let n = names.len();
    let check = |what: &str, line: usize, found: usize| {
        if found == n {
            Ok(())
        } else {
            Err(ReadErrorKind::CountMismatch {
                line,
                what: format!("{what} entries (one per field of line {fline})"),
                expected: n as u64,
                found: found as u64,
            })
        }
    };
    // Version 0.5 files may leave out SIZE/TYPE/COUNT: default to single float32 values.
    let (sline, sizes) = sizes.unwrap_or((fline, vec![4; n]));
    let (tline, types) = types.unwrap_or((fline, vec!["F".into(); n]));
    let (cline, counts) = counts.unwrap_or((fline, vec![1; n]));
    check("SIZE", sline, sizes.len())?;
    check("TYPE", tline, types.len())?;
    check("COUNT", cline, counts.len())?;
    let mut fields = Vec::with_capacity(n);
    for i in 0..n {
        let ty = ScalarType::from_pcd(&types[i], sizes[i]).ok_or_else(|| {
            ReadErrorKind::UnknownType {
                line: tline,
                field: names[i].clone(),
                ty: format!("{} with SIZE {}", types[i], sizes[i]),
            }
        })?;
        if counts[i] == 0 {
            return Err(ReadErrorKind::BadHeader {
                line: cline,
                text: format!("COUNT {}", counts[i]),
                problem: format!("field `{}` has COUNT 0", names[i]),
            });
        }
        let name = (names[i] != "_").then(|| names[i].clone());
        fields.push(Field {
            name,
            ty,
            count: counts[i],
        });
    }
    let npts = match (width, height, points) {
        (Some((_, w)), h, p) => {
            let wh = w.saturating_mul(h.map_or(1, |(_, h)| h));
            if let Some((pl, p)) = p {
                if p != wh {
                    return Err(ReadErrorKind::CountMismatch {
                        line: pl,
                        what: "POINTS (WIDTH x HEIGHT)".into(),
                        expected: wh,
                        found: p,
                    });
                }
            }
            wh
        }
        (None, _, Some((_, p))) => p,
        (None, _, None) => {
            return Err(ReadErrorKind::MissingField {
                field: "POINTS".into(),
            })
        }
    };
    let data = &bytes[data_start..];
    // Values per point and bytes per point, checked: a COUNT of 2^64 must not overflow or make
    // us build 2^64 column names. No point can hold more values than the data has bytes.
    let values: u64 = fields
        .iter()
        .fold(0u64, |s, f| s.saturating_add(f.count as u64));
    let stride_bytes: u64 = fields.iter().fold(0u64, |s, f| {
        s.saturating_add((f.ty.size() as u64).saturating_mul(f.count as u64))
    });
    // Binary and text data hold at least one byte per value; LZF data expands at most
    // LZF_MAX_RATIO times.
    let expand = if format == Format::PcdBinaryCompressed {
        LZF_MAX_RATIO
    } else {
        1
    };
    let room = (data.len() as u64).saturating_mul(expand);
    if npts > 0 && (values > room || stride_bytes > room.saturating_mul(8)) {
        return Err(ReadErrorKind::Truncated {
            element: "point".into(),
            count: npts,
            needed: npts.saturating_mul(stride_bytes),
            available: data.len() as u64,
        });
    }
    if npts == 0 {
        return Err(ReadErrorKind::Empty);
    }
    // Output columns: (name, field index, component).
    let mut out = Vec::new();
    for (fi, f) in fields.iter().enumerate() {
        if let Some(name) = &f.name {
            for k in 0..f.count {
                let nm = if f.count == 1 {
                    name.clone()
                } else {
                    format!("{name}_{k}")
                };
                out.push((nm, fi, k));
            }
        }
    }
    let stride: usize = fields.iter().map(|f| f.ty.size() * f.count).sum();
    let truncated = |needed: u64, available: usize| ReadErrorKind::Truncated {
        element: "point".into(),
        count: npts,
        needed,
        available: available as u64,
    };
    let raw;
    // Where each output column's values are: (bytes, record stride, offset in a record).
    let sources: Vec<(&[u8], usize, usize)> = match format {
        Format::PcdAscii => Vec::new(),
        Format::PcdBinary => {
            let needed = npts.saturating_mul(stride as u64);
            if needed > data.len() as u64 {
                return Err(truncated(needed, data.len()));
            }
            crate::io::no_extra_binary(data, needed as usize, || format!("POINTS {npts}"))?;
            let mut offsets = Vec::with_capacity(fields.len());
            let mut o = 0;
            for f in &fields {
                offsets.push(o);
                o += f.ty.size() * f.count;
            }
            out.iter()
                .map(|(_, fi, k)| (data, stride, offsets[*fi] + k * fields[*fi].ty.size()))
                .collect()
        }
        _ => {
            raw = decompress(data, npts, stride)?;
            // Column-major: each field's values for all points, one block after the other.
            let mut starts = Vec::with_capacity(fields.len());
            let mut s = 0;
            for f in &fields {
                starts.push(s);
                s += f.ty.size() * f.count * npts as usize;
            }
            out.iter()
                .map(|(_, fi, k)| {
                    let f = &fields[*fi];
                    let fstride = f.ty.size() * f.count;
                    let block = &raw[starts[*fi]..starts[*fi] + fstride * npts as usize];
                    (block, fstride, k * f.ty.size())
                })
                .collect()
        }
    };
    let (columns, xyz) = if format == Format::PcdAscii {
        (read_ascii(data, data_line, &fields, &out, npts)?, None)
    } else {
        let n = npts as usize;
        let ty = |i: usize| fields[out[i].1].ty;
        let find = |name: &str| {
            out.iter()
                .position(|o| o.0 == name)
                .filter(|&i| ty(i) == ScalarType::F32)
        };
        let xyz = match (find("x"), find("y"), find("z")) {
            (Some(x), Some(y), Some(z)) => Some(decode_xyz_f32(
                [sources[x], sources[y], sources[z]],
                false,
                n,
            )),
            _ => None,
        };
        let columns = out
            .iter()
            .zip(&sources)
            .enumerate()
            .filter(|(_, ((name, _, _), _))| {
                xyz.is_none() || !matches!(name.as_str(), "x" | "y" | "z")
            })
            .map(|(i, ((name, _, _), &(bytes, stride, off)))| Column {
                name: name.clone(),
                data: decode_column(ty(i), false, bytes, stride, off, n),
            })
            .collect();
        (columns, xyz)
    };
    let fields = out.into_iter().map(|(n, _, _)| n).collect();
    Ok(Parsed {
        columns,
        xyz,
        format,
        fields,
        viewpoint,
    })
}

fn decompress(data: &[u8], npts: u64, stride: usize) -> Result<Vec<u8>, ReadErrorKind> {
    let word = |i: usize| -> Result<u64, ReadErrorKind> {
        let b = data.get(i..i + 4).ok_or(ReadErrorKind::Decompress {
            problem: "the two size words after DATA are missing".into(),
        })?;
        Ok(u64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
    };
    let (csize, usize_) = (word(0)?, word(4)?);
    let body = &data[8..];
    if csize > body.len() as u64 {
        return Err(ReadErrorKind::Decompress {
            problem: format!(
                "the first size word after DATA declares {csize} compressed bytes, but only {} \
                 follow (text data under `DATA binary_compressed` reads like this)",
                body.len()
            ),
        });
    }
    let expected = npts.saturating_mul(stride as u64);
    if usize_ != expected {
        return Err(ReadErrorKind::Decompress {
            problem: format!(
                "uncompressed size {usize_} does not match POINTS x record size = {expected}"
            ),
        });
    }
    if usize_ > csize.saturating_mul(LZF_MAX_RATIO) + 1024 {
        return Err(ReadErrorKind::Decompress {
            problem: format!("{csize} compressed bytes cannot expand to {usize_}"),
        });
    }
    crate::io::no_extra_binary(data, 8 + csize as usize, || format!("POINTS {npts}"))?;
    if usize_ == 0 {
        return Ok(Vec::new());
    }
    let raw = lzf::decompress(&body[..csize as usize], usize_ as usize).map_err(|e| {
        ReadErrorKind::Decompress {
            problem: format!("LZF: {e:?}"),
        }
    })?;
    if raw.len() as u64 != usize_ {
        return Err(ReadErrorKind::Decompress {
            problem: format!("LZF gave {} bytes, the header says {usize_}", raw.len()),
        });
    }
    Ok(raw)
}

fn read_ascii(
    data: &[u8],
    header_len: usize,
    fields: &[Field],
    out: &[(String, usize, usize)],
    npts: u64,
) -> Result<Vec<Column>, ReadErrorKind> {
    let per_line: usize = fields.iter().map(|f| f.count).sum();
    let cap = (npts as usize).min(data.len() / (2 * per_line.max(1)) + 1);
    // Token index within a line -> (output column or None for padding, type, field name).
    let mut slots = Vec::with_capacity(per_line);
    let mut cols = Vec::with_capacity(out.len());
    let mut ci = 0;
    for f in fields {
        for _ in 0..f.count {
            if f.name.is_some() {
                slots.push((Some(ci), f.ty, out[ci].0.as_str()));
                cols.push(f.ty.column(cap));
                ci += 1;
            } else {
                slots.push((None, f.ty, "_"));
            }
        }
    }
    let mut lines = data
        .split(|&b| b == b'\n')
        .enumerate()
        .map(|(i, l)| (header_len + 1 + i, l))
        .filter(|(_, l)| !l.iter().all(u8::is_ascii_whitespace));
    for found in 0..npts {
        let Some((line, raw)) = lines.next() else {
            return Err(ReadErrorKind::TooFewRecords {
                element: "point".into(),
                expected: npts,
                found,
            });
        };
        let text = std::str::from_utf8(raw).map_err(|_| ReadErrorKind::NotText { line })?;
        let mut toks = text.split_ascii_whitespace();
        for (k, (slot, ty, name)) in slots.iter().enumerate() {
            let tok = toks.next().ok_or(ReadErrorKind::WrongValueCount {
                line,
                expected: per_line,
                found: k,
            })?;
            let v = ty.parse(tok).ok_or_else(|| ReadErrorKind::BadValue {
                line,
                field: name.to_string(),
                value: tok.to_string(),
                ty: ty.name(),
            })?;
            if let Some(c) = slot {
                push(&mut cols[*c], v);
            }
        }
        let extra = toks.count();
        if extra > 0 {
            return Err(ReadErrorKind::WrongValueCount {
                line,
                expected: per_line,
                found: per_line + extra,
            });
        }
    }
    if let Some((line, _)) = lines.next() {
        return Err(ReadErrorKind::ExtraData {
            at: format!("line {line}"),
            declared: format!("POINTS {npts}"),
        });
    }
    Ok(cols
        .into_iter()
        .zip(out)
        .map(|(data, (name, _, _))| Column {
            name: name.clone(),
            data,
        })
        .collect())
}

/// Writes `cloud` as PCD v0.7 into `out`.
pub(crate) fn write(
    out: &mut impl Write,
    cloud: &PointCloud,
    encoding: PcdEncoding,
) -> std::io::Result<()> {
    let double = cloud.origin() != DVec3::ZERO;
    let mut names: Vec<String> = vec!["x".into(), "y".into(), "z".into()];
    if cloud.normals().is_some() {
        names.extend(["normal_x", "normal_y", "normal_z"].map(String::from));
    }
    if cloud.curvatures().is_some() {
        names.extend(CURVATURE_NAMES.map(String::from));
    }
    names.extend(cloud.attributes().iter().map(|a| a.name.clone()));
    let sizes: Vec<&str> = (0..names.len())
        .map(|i| if i < 3 && double { "8" } else { "4" })
        .collect();
    let vp = cloud.viewpoint().unwrap_or(DVec3::ZERO);
    let mut h = String::from("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n");
    h += &format!("FIELDS {}\n", names.join(" "));
    h += &format!("SIZE {}\n", sizes.join(" "));
    h += &format!("TYPE {}\n", vec!["F"; names.len()].join(" "));
    h += &format!("COUNT {}\n", vec!["1"; names.len()].join(" "));
    h += &format!("WIDTH {}\nHEIGHT 1\n", cloud.len());
    h += &format!("VIEWPOINT {} {} {} 1 0 0 0\n", vp.x, vp.y, vp.z);
    h += &format!("POINTS {}\n", cloud.len());
    h += match encoding {
        PcdEncoding::Ascii => "DATA ascii\n",
        PcdEncoding::Binary => "DATA binary\n",
    };
    out.write_all(h.as_bytes())?;
    let mut buf: Vec<u8> = Vec::with_capacity(1 << 16);
    let mut rest: Vec<f32> = Vec::new();
    for i in 0..cloud.len() {
        rest.clear();
        if let Some(n) = cloud.normals() {
            rest.extend(n[i].to_array());
        }
        if let Some(k) = cloud.curvatures() {
            let k = &k[i];
            rest.extend([
                k.k1, k.k2, k.e1[0], k.e1[1], k.e1[2], k.e2[0], k.e2[1], k.e2[2],
            ]);
        }
        rest.extend(cloud.attributes().iter().map(|a| a.values[i]));
        match encoding {
            PcdEncoding::Ascii => {
                if double {
                    let w = cloud.world(i);
                    write!(buf, "{} {} {}", w.x, w.y, w.z)?;
                } else {
                    let p = cloud.positions()[i];
                    write!(buf, "{} {} {}", p.x, p.y, p.z)?;
                }
                for v in &rest {
                    write!(buf, " {v}")?;
                }
                buf.push(b'\n');
            }
            PcdEncoding::Binary => {
                if double {
                    for c in cloud.world(i).to_array() {
                        buf.extend_from_slice(&c.to_le_bytes());
                    }
                } else {
                    for c in cloud.positions()[i].to_array() {
                        buf.extend_from_slice(&c.to_le_bytes());
                    }
                }
                for v in &rest {
                    buf.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
        if buf.len() >= 1 << 16 {
            out.write_all(&buf)?;
            buf.clear();
        }
    }
    out.write_all(&buf)
}
