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

/// Largest decoded-to-compressed size ratio accepted for LAZ point data. LAZ reaches 5-15x on
/// real scans; a header that claims more is a lie that would otherwise make the decoder run
/// (and allocate) for as long as the claimed count.
const LAZ_MAX_RATIO: u64 = 1000;

fn u32_at(b: &[u8], at: usize) -> Option<u64> {
    b.get(at..at + 4)
        .map(|s| u64::from(u32::from_le_bytes([s[0], s[1], s[2], s[3]])))
}

fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    let s = b.get(at..at + 8)?;
    let mut a = [0u8; 8];
    a.copy_from_slice(s);
    Some(u64::from_le_bytes(a))
}

/// Checks the lengths that the `las` and `laz` crates allocate from without comparing them to
/// the file size: the LAZ chunk-table count and the extended-VLR record length. Offsets are
/// those of the LAS 1.x public header block.
fn precheck(b: &[u8]) -> Result<(), ReadErrorKind> {
    let len = b.len() as u64;
    let too_large = |what, claimed| ReadErrorKind::LasTooLarge {
        what,
        claimed,
        bytes: len,
    };
    // LAS 1.4: start of first EVLR (u64 at 235); its record length is a u64 at +20.
    if b.get(25).is_some_and(|&minor| minor >= 4) {
        if let Some(start) = u64_at(b, 235).filter(|&s| s > 0) {
            if let Some(rl) = usize::try_from(start).ok().and_then(|s| u64_at(b, s + 20)) {
                if rl > len {
                    return Err(too_large("extended VLR", rl));
                }
            }
        }
    }
    let compressed = b
        .get(104)
        .is_some_and(|&id| id & 0xC0 == 0xC0 || id & 0x80 == 0x80);
    if compressed {
        let Some(data) = u32_at(b, 96) else {
            return Ok(());
        };
        // As laz does: the chunk-table offset is the first i64 of the point data, or the last
        // 8 bytes of the file when the writer could not seek back.
        let mut table = usize::try_from(data)
            .ok()
            .and_then(|d| u64_at(b, d))
            .unwrap_or(0);
        if table as i64 <= data as i64 {
            table = len
                .checked_sub(8)
                .and_then(|e| u64_at(b, e as usize))
                .unwrap_or(0);
        }
        if table as i64 > data as i64 {
            if let Some(chunks) = usize::try_from(table).ok().and_then(|t| u32_at(b, t + 4)) {
                if chunks > len {
                    return Err(too_large("LAZ chunk table", chunks));
                }
            }
        }
    }
    Ok(())
}

/// Reads a LAS or LAZ file held in memory.
pub(crate) fn read(bytes: Vec<u8>) -> Result<Parsed, ReadErrorKind> {
    precheck(&bytes)?;
    // The laz crate panics on some corrupt inputs (slice indices read from the file, found by
    // tests/io_fuzz.rs); a bad file must give an error, not bring the caller down. Nothing
    // shared is mutated inside, so unwinding out of it leaves no broken state behind.
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || read_unguarded(bytes))) {
        Ok(r) => r,
        Err(payload) => {
            let message = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(ReadErrorKind::LasDecoder { message })
        }
    }
}

fn read_unguarded(bytes: Vec<u8>) -> Result<Parsed, ReadErrorKind> {
    let file_len = bytes.len() as u64;
    let mut reader = las::Reader::new(Cursor::new(bytes))?;
    let header = reader.header();
    let t = header.transforms();
    for (axis, scale) in [('x', t.x.scale), ('y', t.y.scale), ('z', t.z.scale)] {
        if !(scale.is_finite() && scale != 0.0) {
            return Err(ReadErrorKind::LasBadScale { axis, scale });
        }
    }
    let total = header.number_of_points();
    let pf = *header.point_format();
    let format = if pf.is_compressed {
        Format::Laz
    } else {
        Format::Las
    };
    let record = u64::from(pf.len());
    // The bytes after the header and its variable-length records (the offset as the header
    // and records written back would put it; the file's own field is not exposed).
    let data_offset = header
        .clone()
        .into_raw()
        .map_or(0, |r| u64::from(r.offset_to_point_data));
    let available = file_len.saturating_sub(data_offset);
    if !pf.is_compressed && total.saturating_mul(record) > available {
        return Err(ReadErrorKind::Truncated {
            element: "point".into(),
            count: total,
            needed: total.saturating_mul(record),
            available,
        });
    }
    if pf.is_compressed && total.saturating_mul(record) > file_len.saturating_mul(LAZ_MAX_RATIO) {
        return Err(ReadErrorKind::LasTooLarge {
            what: "compressed points",
            claimed: total,
            bytes: file_len,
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
        xyz: None,
        format,
        fields,
        viewpoint: None,
    })
}
