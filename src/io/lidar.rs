//! LAS and LAZ through the `las` crate. Coordinates come out as f64 world coordinates (scale
//! and offset applied), so georeferenced values keep their precision through the cloud's f64
//! origin.

use std::io::Cursor;

use super::error::ReadErrorKind;
use super::table::{Column, ColumnData};
use super::{Format, Parsed};

/// Points decoded per call: bounds memory when a LAZ header claims more points than the
/// compressed data holds (LAZ data cannot be checked against the file size up front).
const CHUNK: u64 = 1 << 18;

/// Reads a LAS or LAZ file held in memory.
pub(crate) fn read(bytes: Vec<u8>) -> Result<Parsed, ReadErrorKind> {
    let file_len = bytes.len() as u64;
    let mut reader = las::Reader::new(Cursor::new(bytes))?;
    let header = reader.header();
    let total = header.number_of_points();
    let pf = *header.point_format();
    let format = if pf.is_compressed {
        Format::Laz
    } else {
        Format::Las
    };
    let record = u64::from(pf.len());
    if !pf.is_compressed && total.saturating_mul(record) > file_len {
        return Err(ReadErrorKind::Truncated {
            element: "point".into(),
            count: total,
            needed: total.saturating_mul(record),
            available: file_len,
        });
    }
    let has_rgb = pf.has_color;
    // A capacity only: the vectors grow if a LAZ file holds more points per byte.
    let cap = total.min(file_len / record.max(1)) as usize;
    let mut xyz: [Vec<f64>; 3] = std::array::from_fn(|_| Vec::with_capacity(cap));
    let names: Vec<&str> = if has_rgb {
        vec![
            "intensity",
            "classification",
            "return_number",
            "number_of_returns",
            "red",
            "green",
            "blue",
        ]
    } else {
        vec![
            "intensity",
            "classification",
            "return_number",
            "number_of_returns",
        ]
    };
    let mut attrs: Vec<Vec<f32>> = names.iter().map(|_| Vec::with_capacity(cap)).collect();
    let mut pd = las::PointDataBuilder::new()
        .for_header(reader.header())
        .build();
    let mut done = 0u64;
    while done < total {
        let want = CHUNK.min(total - done);
        let got = reader.fill_points(want, &mut pd)?;
        if got == 0 {
            return Err(ReadErrorKind::TooFewRecords {
                element: "point".into(),
                expected: total,
                found: done,
            });
        }
        xyz[0].extend(pd.x());
        xyz[1].extend(pd.y());
        xyz[2].extend(pd.z());
        attrs[0].extend(pd.intensity().map(f32::from));
        attrs[1].extend(pd.classification().map(f32::from));
        attrs[2].extend(pd.return_number().map(f32::from));
        attrs[3].extend(pd.number_of_returns().map(f32::from));
        if let Some(rgb) = pd.rgb() {
            for (r, g, b) in rgb {
                attrs[4].push(f32::from(r));
                attrs[5].push(f32::from(g));
                attrs[6].push(f32::from(b));
            }
        }
        done += got;
    }
    let mut columns: Vec<Column> = ["x", "y", "z"]
        .into_iter()
        .zip(xyz)
        .map(|(n, v)| Column {
            name: n.into(),
            data: ColumnData::F64(v),
        })
        .collect();
    columns.extend(names.iter().zip(attrs).map(|(n, v)| Column {
        name: n.to_string(),
        data: ColumnData::F32(v),
    }));
    let fields = columns.iter().map(|c| c.name.clone()).collect();
    Ok(Parsed {
        columns,
        format,
        fields,
        viewpoint: None,
    })
}
