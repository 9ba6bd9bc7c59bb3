//! Plain text: XYZ/CSV point lists and 4x4 matrix files.

use super::error::ReadErrorKind;
use super::scalar::push;
use super::table::{Column, ColumnData};
use super::{Format, Parsed};

/// Yields `(1-based line number, text)` for lines that are neither blank nor `#` comments.
fn content_lines(bytes: &[u8]) -> impl Iterator<Item = Result<(usize, &str), ReadErrorKind>> {
    bytes
        .split(|&b| b == b'\n')
        .enumerate()
        .filter_map(|(i, raw)| {
            let line = i + 1;
            match std::str::from_utf8(raw) {
                Err(_) => Some(Err(ReadErrorKind::NotText { line })),
                Ok(t) => {
                    let t = t.trim();
                    (!t.is_empty() && !t.starts_with('#')).then_some(Ok((line, t)))
                }
            }
        })
}

fn tokens(line: &str, comma: bool) -> Vec<&str> {
    if comma {
        line.split(',').map(str::trim).collect()
    } else {
        line.split_ascii_whitespace().collect()
    }
}

/// Reads whitespace- or comma-separated points. The first content line is a header of field
/// names if any of its tokens is not a number; without one the columns are `x y z` and then
/// `field3`, `field4`, ... Values are parsed as f64.
pub(crate) fn read_points(bytes: &[u8], csv_hint: bool) -> Result<Parsed, ReadErrorKind> {
    let mut lines = content_lines(bytes);
    let (fline, first) = match lines.next() {
        None => return Err(ReadErrorKind::Empty),
        Some(r) => r?,
    };
    let comma = csv_hint || first.contains(',');
    let format = if comma { Format::Csv } else { Format::Xyz };
    let head = tokens(first, comma);
    let is_header = head.iter().any(|t| t.parse::<f64>().is_err());
    let names: Vec<String> = if is_header {
        head.iter().map(|t| t.to_ascii_lowercase()).collect()
    } else {
        (0..head.len())
            .map(|i| match i {
                0 => "x".to_string(),
                1 => "y".to_string(),
                2 => "z".to_string(),
                _ => format!("field{i}"),
            })
            .collect()
    };
    let first_data = (!is_header).then_some(Ok((fline, first)));
    let ncol = names.len();
    let cap = bytes.len() / (2 * ncol.max(1)) + 1;
    let mut cols: Vec<ColumnData> = (0..ncol)
        .map(|_| ColumnData::F64(Vec::with_capacity(cap)))
        .collect();
    for l in first_data.into_iter().chain(lines) {
        let (line, text) = l?;
        let toks = tokens(text, comma);
        if toks.len() != ncol {
            return Err(ReadErrorKind::WrongValueCount {
                line,
                expected: ncol,
                found: toks.len(),
            });
        }
        for ((tok, col), name) in toks.iter().zip(&mut cols).zip(&names) {
            let v = tok.parse::<f64>().map_err(|_| ReadErrorKind::BadValue {
                line,
                field: name.clone(),
                value: tok.to_string(),
                ty: "number",
            })?;
            push(col, v);
        }
    }
    let columns = names
        .iter()
        .zip(cols)
        .map(|(name, data)| Column {
            name: name.clone(),
            data,
        })
        .collect();
    Ok(Parsed {
        columns,
        xyz: None,
        format,
        fields: names,
        viewpoint: None,
    })
}

/// Parses a 4x4 matrix: four content lines of four whitespace-separated finite numbers.
pub(crate) fn read_matrix4(bytes: &[u8]) -> Result<[[f64; 4]; 4], ReadErrorKind> {
    let mut m = [[0.0; 4]; 4];
    let mut rows = 0;
    for l in content_lines(bytes) {
        let (line, text) = l?;
        if rows == 4 {
            return Err(ReadErrorKind::WrongRowCount {
                found: content_lines(bytes).count(),
            });
        }
        let toks: Vec<&str> = text
            .split(|c: char| c.is_ascii_whitespace() || c == ',')
            .filter(|t| !t.is_empty())
            .collect();
        if toks.len() != 4 {
            return Err(ReadErrorKind::WrongValueCount {
                line,
                expected: 4,
                found: toks.len(),
            });
        }
        for (j, tok) in toks.iter().enumerate() {
            let v = tok.parse::<f64>().map_err(|_| ReadErrorKind::BadValue {
                line,
                field: format!("row {} column {}", rows + 1, j + 1),
                value: tok.to_string(),
                ty: "number",
            })?;
            if !v.is_finite() {
                return Err(ReadErrorKind::NonFinite {
                    line,
                    value: tok.to_string(),
                });
            }
            m[rows][j] = v;
        }
        rows += 1;
    }
    if rows != 4 {
        return Err(ReadErrorKind::WrongRowCount { found: rows });
    }
    Ok(m)
}
