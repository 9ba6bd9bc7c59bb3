//! PLY (Stanford polygon file format): ASCII, binary little- and big-endian, any elements and
//! properties, list properties skipped.
//!
//! Written by hand rather than with a PLY crate: the crates we looked at parse each record
//! into a map of property name to dynamically typed value, which costs an allocation and a
//! hash lookup per property per point and runs far below the 300 MB/s this reader is meant to
//! reach. Here a binary vertex element of scalar properties is a fixed-stride array: each
//! property is decoded by one monomorphic strided loop (see [`decode_column`]).

use std::io::Write;

use super::error::{Location, ReadErrorKind};
use super::scalar::{decode_column, decode_xyz_f32, push, ScalarType};
use super::table::{Column, ColumnData, CURVATURE_NAMES};
use super::{header_lines, Format, Parsed};
use crate::cloud::PointCloud;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Scalar(ScalarType),
    List { count: ScalarType, item: ScalarType },
}

#[derive(Debug)]
struct Prop {
    name: String,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Prop>,
}

impl Element {
    /// Record size when every property is a scalar.
    fn fixed_stride(&self) -> Option<usize> {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(t) => Some(t.size()),
                Kind::List { .. } => None,
            })
            .sum()
    }

    /// Smallest possible record (lists empty): bounds how many records the bytes can hold.
    fn min_record(&self) -> usize {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(t) => t.size(),
                Kind::List { count, .. } => count.size(),
            })
            .sum()
    }
}

/// Parses a whole PLY file.
pub(crate) fn read(bytes: &[u8]) -> Result<Parsed, ReadErrorKind> {
    let (lines, data_start) = header_lines(bytes, "end_header", |l| l == "end_header")?;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    // Element names, and (element, property) names, declared so far: a set, because a 4 MB
    // header can declare 200,000 properties and scanning the earlier ones is quadratic.
    let mut names: std::collections::HashSet<(Option<usize>, String)> = Default::default();
    for &(line, text) in &lines {
        let bad = |problem: &str| ReadErrorKind::BadHeader {
            line,
            text: text.to_string(),
            problem: problem.to_string(),
        };
        let toks: Vec<&str> = text.split_ascii_whitespace().collect();
        match toks.as_slice() {
            ["ply"] if line == 1 => {}
            _ if line == 1 => return Err(bad("a PLY file starts with `ply`")),
            [] | ["comment", ..] | ["obj_info", ..] | ["end_header"] => {}
            ["format", enc, _version] => {
                format = Some(match *enc {
                    "ascii" => Format::PlyAscii,
                    "binary_little_endian" => Format::PlyBinaryLe,
                    "binary_big_endian" => Format::PlyBinaryBe,
                    other => {
                        return Err(ReadErrorKind::UnsupportedEncoding {
                            line,
                            value: other.to_string(),
                        })
                    }
                })
            }
            ["format", ..] => return Err(bad("expected `format ENCODING VERSION`")),
            ["element", name, count] => {
                let count = count
                    .parse::<u64>()
                    .map_err(|_| bad("element count is not a count"))?;
                if !names.insert((None, name.to_string())) {
                    // Which one holds the points would be a guess.
                    return Err(bad("an element of this name is already declared"));
                }
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            ["element", ..] => return Err(bad("expected `element NAME COUNT`")),
            ["property", rest @ ..] => {
                let which = elements.len();
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before any element"))?;
                let ty = |t: &str, name: &str| {
                    ScalarType::from_ply(t).ok_or_else(|| ReadErrorKind::UnknownType {
                        line,
                        field: name.to_string(),
                        ty: t.to_string(),
                    })
                };
                let prop = match rest {
                    ["list", c, i, name] => Prop {
                        name: name.to_string(),
                        kind: Kind::List {
                            count: ty(c, name)?,
                            item: ty(i, name)?,
                        },
                    },
                    [t, name] if *t != "list" => Prop {
                        name: name.to_string(),
                        kind: Kind::Scalar(ty(t, name)?),
                    },
                    _ => {
                        return Err(bad(
                            "expected `property TYPE NAME` or `property list T T NAME`",
                        ))
                    }
                };
                if !names.insert((Some(which), prop.name.clone())) {
                    return Err(ReadErrorKind::DuplicateField { field: prop.name });
                }
                el.props.push(prop);
            }
            _ => return Err(bad("unknown keyword")),
        }
    }
    let format = format.ok_or_else(|| ReadErrorKind::BadHeader {
        line: lines.len(),
        text: "end_header".into(),
        problem: "no `format` line before `end_header`".into(),
    })?;
    let Some(vi) = elements.iter().position(|e| e.name == "vertex") else {
        let found: Vec<&str> = elements.iter().map(|e| e.name.as_str()).collect();
        return Err(ReadErrorKind::MissingElement {
            found: found.join(", "),
        });
    };
    let data = &bytes[data_start..];
    let (columns, xyz) = match format {
        Format::PlyAscii => (read_ascii(data, lines.len(), &elements, vi)?, None),
        _ => read_binary(data, format == Format::PlyBinaryBe, &elements, vi)?,
    };
    let fields = elements[vi]
        .props
        .iter()
        .filter(|p| matches!(p.kind, Kind::Scalar(_)))
        .map(|p| p.name.clone())
        .collect();
    Ok(Parsed {
        columns,
        xyz,
        format,
        fields,
        viewpoint: None,
    })
}

/// The header's element counts, for [`ReadErrorKind::ExtraData`].
fn declared(elements: &[Element]) -> String {
    elements
        .iter()
        .map(|e| format!("element `{}`: {} records", e.name, e.count))
        .collect::<Vec<_>>()
        .join(", ")
}

fn truncated(el: &Element, needed: u64, available: usize) -> ReadErrorKind {
    ReadErrorKind::Truncated {
        element: el.name.clone(),
        count: el.count,
        needed,
        available: available as u64,
    }
}

/// Decoded scalar columns, and the positions when x, y, z are float32 (then not in the columns).
type Decoded = (Vec<Column>, Option<Vec<glam::Vec3>>);

fn read_binary(
    data: &[u8],
    big: bool,
    elements: &[Element],
    vi: usize,
) -> Result<Decoded, ReadErrorKind> {
    let mut pos = 0usize;
    for el in &elements[..vi] {
        pos = skip_binary(data, pos, el, big)?;
    }
    let el = &elements[vi];
    let rest = &data[pos..];
    let compacted;
    // Scalar-only layout of one record: (name, type, offset).
    let mut layout = Vec::new();
    let mut stride = 0;
    for p in &el.props {
        if let Kind::Scalar(t) = p.kind {
            layout.push((p.name.as_str(), t, stride));
            stride += t.size();
        }
    }
    if stride == 0 {
        return Err(ReadErrorKind::MissingField { field: "x".into() });
    }
    let n;
    let vertex_end;
    let records: &[u8] = if let Some(full) = el.fixed_stride() {
        let needed = el.count.saturating_mul(stride as u64);
        if needed > rest.len() as u64 {
            return Err(truncated(el, needed, rest.len()));
        }
        n = el.count as usize;
        vertex_end = pos + n * full;
        rest
    } else {
        // Lists in the vertex element: copy the scalars of each record into a fixed-stride
        // buffer, then decode that with the fast path.
        let min = el.min_record().max(1) as u64;
        if el.count.saturating_mul(min) > rest.len() as u64 {
            return Err(truncated(el, el.count.saturating_mul(min), rest.len()));
        }
        n = el.count as usize;
        let mut buf = Vec::with_capacity(n * stride);
        let mut p = 0;
        for index in 0..n {
            p = walk_record(rest, p, el, big, index, |b| buf.extend_from_slice(b))?;
        }
        vertex_end = pos + p;
        compacted = buf;
        &compacted
    };
    // The elements after the vertices, then nothing but padding: a header whose counts fall
    // short of the data is an error, not a silently shortened cloud.
    let mut end = vertex_end;
    for later in &elements[vi + 1..] {
        end = skip_binary(data, end, later, big)?;
    }
    crate::io::no_extra_binary(data, end, || declared(elements))?;
    let find = |name: &str| {
        layout
            .iter()
            .find(|l| l.0 == name && l.1 == ScalarType::F32)
    };
    let xyz = match (find("x"), find("y"), find("z")) {
        (Some(x), Some(y), Some(z)) => {
            let parts = [
                (records, stride, x.2),
                (records, stride, y.2),
                (records, stride, z.2),
            ];
            Some(decode_xyz_f32(parts, big, n))
        }
        _ => None,
    };
    let columns = layout
        .into_iter()
        .filter(|l| xyz.is_none() || !matches!(l.0, "x" | "y" | "z"))
        .map(|(name, t, off)| Column {
            name: name.to_string(),
            data: decode_column(t, big, records, stride, off, n),
        })
        .collect();
    Ok((columns, xyz))
}

/// Skips a whole element in binary data, returning the position after it.
fn skip_binary(data: &[u8], pos: usize, el: &Element, big: bool) -> Result<usize, ReadErrorKind> {
    let avail = data.len() - pos;
    if let Some(stride) = el.fixed_stride() {
        let needed = el.count.saturating_mul(stride as u64);
        if needed > avail as u64 {
            return Err(truncated(el, needed, avail));
        }
        return Ok(pos + needed as usize);
    }
    // Every record holds at least one list count, so a count beyond the bytes is caught here
    // before the loop runs for long.
    let min = el.min_record() as u64;
    if el.count.saturating_mul(min) > avail as u64 {
        return Err(truncated(el, el.count.saturating_mul(min), avail));
    }
    let mut p = pos;
    for index in 0..el.count as usize {
        p = walk_record(data, p, el, big, index, |_| {})?;
    }
    Ok(p)
}

/// Walks one variable-size binary record from `pos`, handing each scalar's bytes to `scalar`.
fn walk_record(
    data: &[u8],
    mut pos: usize,
    el: &Element,
    big: bool,
    index: usize,
    mut scalar: impl FnMut(&[u8]),
) -> Result<usize, ReadErrorKind> {
    let past_end = || ReadErrorKind::RecordPastEnd {
        at: Location::Record {
            element: el.name.clone(),
            index,
        },
    };
    for p in &el.props {
        match p.kind {
            Kind::Scalar(t) => {
                let b = data.get(pos..pos + t.size()).ok_or_else(past_end)?;
                scalar(b);
                pos += t.size();
            }
            Kind::List { count, item } => {
                let b = data.get(pos..pos + count.size()).ok_or_else(past_end)?;
                let k = count.read_u64(b, big).ok_or_else(past_end)?;
                pos += count.size();
                let len = k.saturating_mul(item.size() as u64);
                if len > (data.len() - pos) as u64 {
                    return Err(past_end());
                }
                pos += len as usize;
            }
        }
    }
    Ok(pos)
}

/// Skips the `el.count` records (non-blank lines) of an element that is not read.
fn skip_lines<'a>(
    lines: &mut impl Iterator<Item = (usize, &'a [u8])>,
    el: &Element,
) -> Result<(), ReadErrorKind> {
    for found in 0..el.count {
        if lines.next().is_none() {
            return Err(ReadErrorKind::TooFewRecords {
                element: el.name.clone(),
                expected: el.count,
                found,
            });
        }
    }
    Ok(())
}

fn read_ascii(
    data: &[u8],
    header_len: usize,
    elements: &[Element],
    vi: usize,
) -> Result<Vec<Column>, ReadErrorKind> {
    // One record per line, as every PLY writer does it; blank lines are skipped.
    let mut lines = data
        .split(|&b| b == b'\n')
        .enumerate()
        .map(|(i, l)| (header_len + 1 + i, l))
        .filter(|(_, l)| !l.iter().all(u8::is_ascii_whitespace));
    for el in &elements[..vi] {
        skip_lines(&mut lines, el)?;
    }
    let el = &elements[vi];
    // At least two bytes (a digit and a separator) per value: caps what a lying count can
    // make us reserve.
    let cap = (el.count as usize).min(data.len() / (2 * el.props.len().max(1)) + 1);
    let mut cols: Vec<(Option<ColumnData>, &Prop)> = el
        .props
        .iter()
        .map(|p| match p.kind {
            Kind::Scalar(t) => (Some(t.column(cap)), p),
            Kind::List { .. } => (None, p),
        })
        .collect();
    for found in 0..el.count {
        let Some((line, raw)) = lines.next() else {
            return Err(ReadErrorKind::TooFewRecords {
                element: el.name.clone(),
                expected: el.count,
                found,
            });
        };
        let text = std::str::from_utf8(raw).map_err(|_| ReadErrorKind::NotText { line })?;
        let toks: Vec<&str> = text.split_ascii_whitespace().collect();
        let mut k = 0;
        let short = |expected| ReadErrorKind::WrongValueCount {
            line,
            expected,
            found: toks.len(),
        };
        let props = cols.len();
        for (i, (col, p)) in cols.iter_mut().enumerate() {
            // The values the line needs, as far as known: those read, and at least one for
            // this and each later property.
            let need = |k: usize| k.saturating_add(props - i);
            let bad = |tok: &str, t: ScalarType| ReadErrorKind::BadValue {
                line,
                field: p.name.clone(),
                value: tok.to_string(),
                ty: t.name(),
            };
            match (p.kind, col) {
                (Kind::Scalar(t), Some(c)) => {
                    let tok = *toks.get(k).ok_or_else(|| short(need(k)))?;
                    push(c, t.parse(tok).ok_or_else(|| bad(tok, t))?);
                    k += 1;
                }
                (Kind::List { count, .. }, _) => {
                    let tok = *toks.get(k).ok_or_else(|| short(need(k)))?;
                    // A count is a whole number (PLY allows float count types), and one
                    // beyond the line's tokens cannot be right: refused before `as usize`
                    // (inf would wrap the sum).
                    let n = count
                        .parse(tok)
                        .filter(|v| *v >= 0.0 && v.fract() == 0.0)
                        .ok_or_else(|| bad(tok, count))?;
                    if n > toks.len() as f64 {
                        // Saturating: a count of 1e20 is whole and finite, and `as usize`
                        // saturates it.
                        return Err(short(need(k.saturating_add(n as usize))));
                    }
                    k += 1 + n as usize;
                    if k > toks.len() {
                        return Err(short(need(k) - 1));
                    }
                }
                (Kind::Scalar(_), None) => {}
            }
        }
        if k != toks.len() {
            return Err(short(k));
        }
    }
    // The elements after the vertices, then nothing: a header whose counts fall short of the
    // data is an error, not a silently shortened cloud.
    for later in &elements[vi + 1..] {
        skip_lines(&mut lines, later)?;
    }
    if let Some((line, _)) = lines.next() {
        return Err(ReadErrorKind::ExtraData {
            at: format!("line {line}"),
            declared: declared(elements),
        });
    }
    Ok(cols
        .into_iter()
        .filter_map(|(c, p)| {
            c.map(|data| Column {
                name: p.name.clone(),
                data,
            })
        })
        .collect())
}

/// Writes `cloud` as binary little-endian PLY into `out`.
pub(crate) fn write(out: &mut impl Write, cloud: &PointCloud) -> std::io::Result<()> {
    let origin = cloud.origin();
    let double = origin != glam::DVec3::ZERO;
    let mut h = String::from("ply\nformat binary_little_endian 1.0\ncomment written by d2reg\n");
    h += &format!("element vertex {}\n", cloud.len());
    let ct = if double { "double" } else { "float" };
    for c in ["x", "y", "z"] {
        h += &format!("property {ct} {c}\n");
    }
    if cloud.normals().is_some() {
        h += "property float nx\nproperty float ny\nproperty float nz\n";
    }
    if cloud.curvatures().is_some() {
        for c in CURVATURE_NAMES {
            h += &format!("property float {c}\n");
        }
    }
    for a in cloud.attributes() {
        h += &format!("property float {}\n", a.name);
    }
    h += "end_header\n";
    out.write_all(h.as_bytes())?;
    let mut buf = Vec::with_capacity(1 << 16);
    for i in 0..cloud.len() {
        if double {
            for c in cloud.world(i).to_array() {
                buf.extend_from_slice(&c.to_le_bytes());
            }
        } else {
            for c in cloud.positions()[i].to_array() {
                buf.extend_from_slice(&c.to_le_bytes());
            }
        }
        if let Some(n) = cloud.normals() {
            for c in n[i].to_array() {
                buf.extend_from_slice(&c.to_le_bytes());
            }
        }
        if let Some(k) = cloud.curvatures() {
            let k = &k[i];
            for c in [
                k.k1, k.k2, k.e1[0], k.e1[1], k.e1[2], k.e2[0], k.e2[1], k.e2[2],
            ] {
                buf.extend_from_slice(&c.to_le_bytes());
            }
        }
        for a in cloud.attributes() {
            buf.extend_from_slice(&a.values[i].to_le_bytes());
        }
        if buf.len() >= 1 << 16 {
            out.write_all(&buf)?;
            buf.clear();
        }
    }
    out.write_all(&buf)
}
