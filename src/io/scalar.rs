//! Scalar types shared by PLY and PCD, and the strided column decoder that is the inner loop of
//! every binary reader.

use glam::Vec3;

use super::table::ColumnData;

/// A scalar property type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl ScalarType {
    /// Bytes per value.
    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::I64 | ScalarType::U64 | ScalarType::F64 => 8,
        }
    }

    /// A PLY type name (both the classic and the sized spellings).
    pub fn from_ply(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => ScalarType::I8,
            "uchar" | "uint8" => ScalarType::U8,
            "short" | "int16" => ScalarType::I16,
            "ushort" | "uint16" => ScalarType::U16,
            "int" | "int32" => ScalarType::I32,
            "uint" | "uint32" => ScalarType::U32,
            "float" | "float32" => ScalarType::F32,
            "double" | "float64" => ScalarType::F64,
            _ => return None,
        })
    }

    /// A PCD `TYPE` letter with its `SIZE`.
    pub fn from_pcd(ty: &str, size: usize) -> Option<Self> {
        Some(match (ty, size) {
            ("I", 1) => ScalarType::I8,
            ("U", 1) => ScalarType::U8,
            ("I", 2) => ScalarType::I16,
            ("U", 2) => ScalarType::U16,
            ("I", 4) => ScalarType::I32,
            ("U", 4) => ScalarType::U32,
            ("I", 8) => ScalarType::I64,
            ("U", 8) => ScalarType::U64,
            ("F", 4) => ScalarType::F32,
            ("F", 8) => ScalarType::F64,
            _ => return None,
        })
    }

    /// Name used in error messages.
    pub fn name(self) -> &'static str {
        match self {
            ScalarType::I8 => "int8",
            ScalarType::U8 => "uint8",
            ScalarType::I16 => "int16",
            ScalarType::U16 => "uint16",
            ScalarType::I32 => "int32",
            ScalarType::U32 => "uint32",
            ScalarType::I64 => "int64",
            ScalarType::U64 => "uint64",
            ScalarType::F32 => "float32",
            ScalarType::F64 => "float64",
        }
    }

    /// Whether values of this type are kept in f32 (exactly representable there).
    fn narrow(self) -> bool {
        matches!(
            self,
            ScalarType::I8 | ScalarType::U8 | ScalarType::I16 | ScalarType::U16 | ScalarType::F32
        )
    }

    /// Decodes one value from the front of `b` (`b.len() >= size()`), for list counts.
    pub fn read_u64(self, b: &[u8], big: bool) -> Option<u64> {
        let v = decode_one(self, b, big);
        (v >= 0.0 && v.fract() == 0.0).then_some(v as u64)
    }

    /// Parses an ASCII token as this type. Integers must be integers in range; float32
    /// tokens are parsed as f32 (correct rounding, not rounded twice through f64).
    pub fn parse(self, tok: &str) -> Option<f64> {
        fn int<T: std::str::FromStr + Into<f64>>(t: &str) -> Option<f64> {
            t.parse::<T>().ok().map(Into::into)
        }
        match self {
            ScalarType::I8 => int::<i8>(tok),
            ScalarType::U8 => int::<u8>(tok),
            ScalarType::I16 => int::<i16>(tok),
            ScalarType::U16 => int::<u16>(tok),
            ScalarType::I32 => int::<i32>(tok),
            ScalarType::U32 => int::<u32>(tok),
            ScalarType::I64 => tok.parse::<i64>().ok().map(|v| v as f64),
            ScalarType::U64 => tok.parse::<u64>().ok().map(|v| v as f64),
            ScalarType::F32 => tok.parse::<f32>().ok().map(f64::from),
            ScalarType::F64 => tok.parse::<f64>().ok(),
        }
    }

    /// An empty column of the right width.
    pub fn column(self, capacity: usize) -> ColumnData {
        if self.narrow() {
            ColumnData::F32(Vec::with_capacity(capacity))
        } else {
            ColumnData::F64(Vec::with_capacity(capacity))
        }
    }
}

/// Pushes a parsed value (already in range for its type) onto a column.
pub(crate) fn push(col: &mut ColumnData, v: f64) {
    match col {
        ColumnData::F32(c) => c.push(v as f32),
        ColumnData::F64(c) => c.push(v),
    }
}

macro_rules! read_as {
    ($t:ty, $b:expr, $big:expr) => {{
        let mut a = [0u8; std::mem::size_of::<$t>()];
        a.copy_from_slice(&$b[..std::mem::size_of::<$t>()]);
        if $big {
            <$t>::from_be_bytes(a)
        } else {
            <$t>::from_le_bytes(a)
        }
    }};
}

fn decode_one(ty: ScalarType, b: &[u8], big: bool) -> f64 {
    match ty {
        ScalarType::I8 => f64::from(b[0] as i8),
        ScalarType::U8 => f64::from(b[0]),
        ScalarType::I16 => f64::from(read_as!(i16, b, big)),
        ScalarType::U16 => f64::from(read_as!(u16, b, big)),
        ScalarType::I32 => f64::from(read_as!(i32, b, big)),
        ScalarType::U32 => f64::from(read_as!(u32, b, big)),
        ScalarType::I64 => read_as!(i64, b, big) as f64,
        ScalarType::U64 => read_as!(u64, b, big) as f64,
        ScalarType::F32 => f64::from(read_as!(f32, b, big)),
        ScalarType::F64 => read_as!(f64, b, big),
    }
}

/// Decodes the value at byte `offset` of each of `n` records of `stride` bytes in `data`.
///
/// The caller has checked `data.len() >= n * stride` and `offset + size <= stride`. The type
/// and byte order are matched once, outside the loop: each arm is a monomorphic loop over
/// fixed-size loads, which is what makes binary files read at memory speed.
pub(crate) fn decode_column(
    ty: ScalarType,
    big: bool,
    data: &[u8],
    stride: usize,
    offset: usize,
    n: usize,
) -> ColumnData {
    macro_rules! col {
        ($variant:ident, $t:ty, $conv:expr) => {{
            let w = std::mem::size_of::<$t>();
            let conv = $conv;
            let it = data
                .chunks_exact(stride)
                .take(n)
                .map(|r| &r[offset..offset + w]);
            let v = if big {
                it.map(|b| conv(read_as!($t, b, true))).collect()
            } else {
                it.map(|b| conv(read_as!($t, b, false))).collect()
            };
            ColumnData::$variant(v)
        }};
    }
    match ty {
        ScalarType::I8 => col!(F32, i8, f32::from),
        ScalarType::U8 => col!(F32, u8, f32::from),
        ScalarType::I16 => col!(F32, i16, f32::from),
        ScalarType::U16 => col!(F32, u16, f32::from),
        ScalarType::I32 => col!(F64, i32, f64::from),
        ScalarType::U32 => col!(F64, u32, f64::from),
        ScalarType::I64 => col!(F64, i64, |v: i64| v as f64),
        ScalarType::U64 => col!(F64, u64, |v: u64| v as f64),
        ScalarType::F32 => col!(F32, f32, |v: f32| v),
        ScalarType::F64 => col!(F64, f64, |v: f64| v),
    }
}

/// Decodes float32 `x y z` straight into packed positions: component `k` is at byte
/// `parts[k].2` of each `parts[k].1`-byte record of `parts[k].0`. One pass and one allocation
/// instead of three columns zipped afterwards (on a VM, page faults on fresh memory cost as
/// much as the decoding).
pub(crate) fn decode_xyz_f32(parts: [(&[u8], usize, usize); 3], big: bool, n: usize) -> Vec<Vec3> {
    let [(dx, sx, ox), (dy, sy, oy), (dz, sz, oz)] = parts;
    let rx = dx.chunks_exact(sx).take(n);
    let ry = dy.chunks_exact(sy);
    let rz = dz.chunks_exact(sz);
    let load = |r: &[u8], o: usize| -> f32 { read_as!(f32, r[o..o + 4], big) };
    rx.zip(ry)
        .zip(rz)
        .map(|((a, b), c)| Vec3::new(load(a, ox), load(b, oy), load(c, oz)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_decode_reads_both_byte_orders() {
        // Two records of (u8 pad, f32 value, i16 value): stride 7.
        let mut le = Vec::new();
        let mut be = Vec::new();
        for (f, s) in [(1.5f32, -3i16), (-2.25, 700)] {
            le.push(9);
            le.extend(f.to_le_bytes());
            le.extend(s.to_le_bytes());
            be.push(9);
            be.extend(f.to_be_bytes());
            be.extend(s.to_be_bytes());
        }
        for (data, big) in [(&le, false), (&be, true)] {
            match decode_column(ScalarType::F32, big, data, 7, 1, 2) {
                ColumnData::F32(v) => assert_eq!(v, vec![1.5, -2.25]),
                other => panic!("{other:?}"),
            }
            match decode_column(ScalarType::I16, big, data, 7, 5, 2) {
                ColumnData::F32(v) => assert_eq!(v, vec![-3.0, 700.0]),
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn ascii_parse_is_strict_about_integers() {
        assert_eq!(ScalarType::U8.parse("255"), Some(255.0));
        assert_eq!(ScalarType::U8.parse("256"), None);
        assert_eq!(ScalarType::I32.parse("1.5"), None);
        assert_eq!(ScalarType::F32.parse("nan").map(f64::is_nan), Some(true));
    }
}
