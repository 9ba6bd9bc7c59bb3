//! The benchmark's ground-truth files: `gt.log` (pairs and their poses) and `gt.info` (each
//! pair's 6x6 information matrix), in the format of Choi, Zhou and Koltun's "Robust
//! Reconstruction of Indoor Scenes" (CVPR 2015) that 3DMatch uses.
//!
//! `gt.log`: per pair a header line `i j n` (fragment indices, then the fragment count of the
//! scene) and four lines of a 4x4 matrix `T` that maps fragment `j` into fragment `i`'s frame,
//! so `T` is `T_target_source` of registering source `j` to target `i`. `gt.info`: the same
//! header and six lines of six numbers.

use std::path::Path;

use nalgebra::Isometry3;

use super::EvalError;
use crate::se3;

/// One pair of a `gt.log`.
#[derive(Clone, Debug, PartialEq)]
pub struct GtPair {
    /// Target fragment index.
    pub i: usize,
    /// Source fragment index.
    pub j: usize,
    /// `T_target_source`.
    pub transform: Isometry3<f64>,
}

/// One information matrix of a `gt.info`.
#[derive(Clone, Debug, PartialEq)]
pub struct GtInfo {
    /// Target fragment index.
    pub i: usize,
    /// Source fragment index.
    pub j: usize,
    /// The 6x6 information matrix, translation first, then rotation.
    pub information: [[f64; 6]; 6],
}

fn read(path: &Path) -> Result<String, EvalError> {
    std::fs::read_to_string(path).map_err(|e| EvalError::Io {
        file: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Non-empty lines with their 1-based numbers.
fn lines(text: &str) -> Vec<(usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(k, l)| (k + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
        .collect()
}

fn parse_err(path: &Path, line: usize, problem: String) -> EvalError {
    EvalError::Parse {
        file: path.display().to_string(),
        line,
        problem,
    }
}

fn header(path: &Path, line: usize, text: &str) -> Result<(usize, usize), EvalError> {
    let f: Vec<&str> = text.split_whitespace().collect();
    if f.len() != 3 {
        return Err(parse_err(
            path,
            line,
            format!(
                "expected a pair header 'i j n' (3 integers), got {} fields: '{text}'",
                f.len()
            ),
        ));
    }
    let int = |k: usize, name: &str| -> Result<usize, EvalError> {
        f[k].parse::<usize>().map_err(|_| {
            parse_err(
                path,
                line,
                format!("field {name} = '{}' is not a fragment index", f[k]),
            )
        })
    };
    Ok((int(0, "i")?, int(1, "j")?))
}

fn row<const N: usize>(path: &Path, line: usize, text: &str) -> Result<[f64; N], EvalError> {
    let f: Vec<&str> = text.split_whitespace().collect();
    if f.len() != N {
        return Err(parse_err(
            path,
            line,
            format!(
                "expected a matrix row of {N} numbers, got {}: '{text}'",
                f.len()
            ),
        ));
    }
    let mut out = [0.0; N];
    for (k, (o, s)) in out.iter_mut().zip(&f).enumerate() {
        *o = s
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| {
                parse_err(
                    path,
                    line,
                    format!("column {} = '{s}' is not a finite number", k + 1),
                )
            })?;
    }
    Ok(out)
}

/// One entry of a ground-truth file: `(i, j, line of the header, rows)`.
type Entry<const N: usize> = (usize, usize, usize, Vec<[f64; N]>);

/// The entries of a ground-truth file: each a header `i j n` and `rows` rows of `N` numbers.
fn read_entries<const N: usize>(path: &Path, rows: usize) -> Result<Vec<Entry<N>>, EvalError> {
    let text = read(path)?;
    let ls = lines(&text);
    let mut out = Vec::new();
    for chunk in ls.chunks(rows + 1) {
        let (hl, h) = chunk[0];
        let (i, j) = header(path, hl, h)?;
        if chunk.len() < rows + 1 {
            return Err(parse_err(
                path,
                hl,
                format!(
                    "pair ({i}, {j}) has {} of its {rows} matrix rows",
                    chunk.len() - 1
                ),
            ));
        }
        let m = chunk[1..]
            .iter()
            .map(|&(l, t)| row::<N>(path, l, t))
            .collect::<Result<Vec<_>, _>>()?;
        out.push((i, j, hl, m));
    }
    if out.is_empty() {
        return Err(EvalError::Empty {
            file: path.display().to_string(),
        });
    }
    Ok(out)
}

/// Reads a `gt.log`.
///
/// # Errors
/// [`EvalError::Io`] if it cannot be read, [`EvalError::Parse`] naming the line for a
/// malformed header or row, a truncated entry or a matrix that is not rigid, and
/// [`EvalError::Empty`] for a file without pairs.
pub fn read_gt_log(path: impl AsRef<Path>) -> Result<Vec<GtPair>, EvalError> {
    let path = path.as_ref();
    read_entries::<4>(path, 4)?
        .into_iter()
        .map(|(i, j, hl, rows)| {
            let m = [rows[0], rows[1], rows[2], rows[3]];
            // The published poses come from reconstructions and are rigid only to about 1e-4
            // (determinant 0.9999 on some): accept them to 5e-3 and use the nearest rotation.
            let transform = se3::from_matrix(&m, 5e-3)
                .map_err(|e| parse_err(path, hl, format!("pair ({i}, {j}): {}", e.message())))?;
            Ok(GtPair { i, j, transform })
        })
        .collect()
}

/// Reads a `gt.info`.
///
/// # Errors
/// As [`read_gt_log`], for entries of a header and six rows of six numbers.
pub fn read_gt_info(path: impl AsRef<Path>) -> Result<Vec<GtInfo>, EvalError> {
    let path = path.as_ref();
    Ok(read_entries::<6>(path, 6)?
        .into_iter()
        .map(|(i, j, _, rows)| GtInfo {
            i,
            j,
            information: std::array::from_fn(|r| rows[r]),
        })
        .collect())
}
