//! Reading and writing point clouds: PLY, PCD, XYZ/CSV text, LAS/LAZ, and 4x4 matrix files.
//!
//! Every reader produces named columns (`table`), and one function turns those into a
//! [`PointCloud`]: `x y z` become positions (non-finite points dropped and counted), `nx ny nz`
//! or `normal_x normal_y normal_z` become normals, `k1 k2 e1x .. e2z` a curvature frame, and
//! every other scalar field a named [`crate::Attribute`].
//!
//! Bad input never panics and never allocates more than the file's size justifies: counts from
//! a header are checked against the bytes that follow before anything is reserved.

mod error;
#[cfg(feature = "las")]
mod lidar;
mod pcd;
mod ply;
mod scalar;
mod table;
mod text;

use std::fmt;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use glam::DVec3;

pub use error::{Location, ReadError, ReadErrorKind, WriteError, WriteErrorKind};
pub use pcd::PcdEncoding;
// Defined with the cloud, whose constructors enforce it (the cloud does not depend on `io`).
pub use crate::cloud::MAX_COORD;

use crate::cloud::PointCloud;
use table::{Column, CURVATURE_NAMES};

/// A file format, as detected by [`read`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Format {
    /// PLY, `format ascii`.
    PlyAscii,
    /// PLY, `format binary_little_endian`.
    PlyBinaryLe,
    /// PLY, `format binary_big_endian`.
    PlyBinaryBe,
    /// PCD, `DATA ascii`.
    PcdAscii,
    /// PCD, `DATA binary`.
    PcdBinary,
    /// PCD, `DATA binary_compressed` (LZF).
    PcdBinaryCompressed,
    /// Whitespace-separated text.
    Xyz,
    /// Comma-separated text.
    Csv,
    /// ASPRS LAS.
    Las,
    /// LASzip-compressed LAS.
    Laz,
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Format::PlyAscii => "PLY ascii",
            Format::PlyBinaryLe => "PLY binary_little_endian",
            Format::PlyBinaryBe => "PLY binary_big_endian",
            Format::PcdAscii => "PCD ascii",
            Format::PcdBinary => "PCD binary",
            Format::PcdBinaryCompressed => "PCD binary_compressed",
            Format::Xyz => "XYZ text",
            Format::Csv => "CSV text",
            Format::Las => "LAS",
            Format::Laz => "LAZ",
        })
    }
}

/// A point cloud read from a file, with what the file said about itself.
#[derive(Clone, Debug)]
pub struct Loaded {
    /// The points, normals, curvature frames and attributes.
    pub cloud: PointCloud,
    /// The detected format.
    pub format: Format,
    /// The per-point scalar fields in the file, in file order (`x`, `y`, `z`, ...).
    pub fields: Vec<String>,
    /// Points dropped because a coordinate was NaN or infinite.
    pub dropped: usize,
}

/// What a format parser hands back before the cloud is assembled.
pub(crate) struct Parsed {
    columns: Vec<Column>,
    /// Positions already packed by a binary float32 fast path; `columns` then has no x, y, z.
    xyz: Option<Vec<glam::Vec3>>,
    format: Format,
    fields: Vec<String>,
    viewpoint: Option<DVec3>,
}

/// The broad family, decided before parsing.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Family {
    Ply,
    Pcd,
    Las,
    Text { csv: bool },
}

/// Detects the family by magic bytes first, then by extension.
fn detect(path: &Path, bytes: &[u8]) -> Result<Family, ReadErrorKind> {
    let starts = |m: &[u8]| bytes.starts_with(m);
    if starts(b"ply\n") || starts(b"ply\r\n") {
        return Ok(Family::Ply);
    }
    if starts(b"LASF") {
        return Ok(Family::Las);
    }
    if starts(b"# .PCD") || starts(b"VERSION") || starts(b"FIELDS") {
        return Ok(Family::Pcd);
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("ply") => Ok(Family::Ply),
        Some("pcd") => Ok(Family::Pcd),
        Some("las" | "laz") => Ok(Family::Las),
        Some("xyz" | "txt" | "pts" | "asc" | "xyzn") => Ok(Family::Text { csv: false }),
        Some("csv") => Ok(Family::Text { csv: true }),
        _ => {
            let head: String = bytes
                .iter()
                .take(8)
                .map(|&b| {
                    if b.is_ascii_graphic() {
                        (b as char).to_string()
                    } else {
                        format!("\\x{b:02x}")
                    }
                })
                .collect();
            Err(ReadErrorKind::UnknownFormat {
                reason: format!(
                    "first bytes `{head}` are not PLY, PCD or LAS, and the extension {} is not \
                     one of ply, pcd, las, laz, xyz, txt, pts, asc, csv",
                    ext.map_or("(none)".to_string(), |e| format!("`.{e}`"))
                ),
            })
        }
    }
}

/// Reads a point cloud, detecting the format from the first bytes, then the extension.
///
/// # Errors
/// A [`ReadError`] naming the file and, in its [`ReadErrorKind`], the line or record, field
/// and value at fault. An empty file and one whose points are all non-finite are errors.
///
/// # Example
/// ```no_run
/// let loaded = d2reg::io::read(std::path::Path::new("scan.ply"))?;
/// println!("{} points ({})", loaded.cloud.len(), loaded.format);
/// # Ok::<(), d2reg::io::ReadError>(())
/// ```
pub fn read(path: impl AsRef<Path>) -> Result<Loaded, ReadError> {
    let path = path.as_ref();
    let err = |kind| ReadError::new(path, kind);
    let bytes = read_checked(path).map_err(err)?;
    read_bytes(path, bytes).map_err(err)
}

/// How far into a PLY or PCD file its header must end ([`read_checked`]).
const HEADER_LIMIT: usize = 4 << 20;

/// The file's bytes, refusing first what would make reading it whole endless or wasted: a
/// device (`/dev/zero` never ends; pipes are allowed, for `<(gunzip -c scan.ply)`), and a PLY
/// or PCD file whose header does not end within its first [`HEADER_LIMIT`] bytes (a truncated
/// or mislabelled multi-gigabyte file would otherwise be read into memory before the header
/// check fails). The first bytes are read once: the rest follows onto them.
fn read_checked(path: &Path) -> Result<Vec<u8>, ReadErrorKind> {
    use std::io::Read;
    let meta = metadata_not_device(path, "a point cloud file")?;
    if !meta.is_file() || meta.len() <= HEADER_LIMIT as u64 {
        return Ok(std::fs::read(path)?);
    }
    let mut file = std::fs::File::open(path)?;
    let mut bytes = Vec::new();
    // The whole file will be read: reserve it now, as an error rather than an abort where the
    // system refuses the reservation (a size beyond the address space or a memory limit; under
    // Linux's overcommit a merely large one is granted and fails, if at all, when touched).
    bytes.try_reserve_exact(meta.len() as usize).map_err(|_| {
        std::io::Error::new(
            std::io::ErrorKind::OutOfMemory,
            format!("cannot hold the file's {} bytes in memory", meta.len()),
        )
    })?;
    (&mut file)
        .take(HEADER_LIMIT as u64)
        .read_to_end(&mut bytes)?;
    match detect(path, &bytes)? {
        Family::Ply => header_lines(&bytes, "end_header", |l| l == "end_header").map(|_| ()),
        Family::Pcd => header_lines(&bytes, "DATA", |l| l.starts_with("DATA")).map(|_| ()),
        _ => Ok(()),
    }
    .map_err(|e| match e {
        ReadErrorKind::UnterminatedHeader { expected } => ReadErrorKind::HeaderTooLong {
            expected,
            limit: HEADER_LIMIT,
        },
        e => e,
    })?;
    file.read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// Like [`read`], from bytes already in memory; `name` is used for format detection by
/// extension and in error messages.
pub fn read_from_bytes(name: impl AsRef<Path>, bytes: Vec<u8>) -> Result<Loaded, ReadError> {
    let name = name.as_ref();
    read_bytes(name, bytes).map_err(|kind| ReadError::new(name, kind))
}

fn read_bytes(path: &Path, bytes: Vec<u8>) -> Result<Loaded, ReadErrorKind> {
    let parsed = match detect(path, &bytes)? {
        Family::Ply => ply::read(&bytes)?,
        Family::Pcd => pcd::read(&bytes)?,
        Family::Text { csv } => text::read_points(&bytes, csv)?,
        #[cfg(feature = "las")]
        Family::Las => lidar::read(bytes)?,
        #[cfg(not(feature = "las"))]
        Family::Las => {
            return Err(ReadErrorKind::FeatureDisabled {
                format: "LAS/LAZ",
                feature: "las",
            });
        }
    };
    let (mut cloud, dropped) = table::assemble(parsed.columns, parsed.xyz)?;
    cloud.set_viewpoint(parsed.viewpoint);
    if dropped > 0 {
        log::info!(
            "{}: dropped {dropped} points with non-finite coordinates",
            path.display()
        );
    }
    Ok(Loaded {
        cloud,
        format: parsed.format,
        fields: parsed.fields,
        dropped,
    })
}

/// Reads a 4x4 matrix from text: four lines of four numbers (whitespace- or comma-separated;
/// blank lines and `#` comments ignored). Every entry must be finite. The matrix is returned
/// row-major (`m[row][col]`) and is not checked to be rigid: that is the caller's business.
///
/// # Errors
/// [`ReadErrorKind::WrongValueCount`], [`ReadErrorKind::BadValue`],
/// [`ReadErrorKind::NonFinite`] with the line, or [`ReadErrorKind::WrongRowCount`].
pub fn read_matrix4(path: impl AsRef<Path>) -> Result<[[f64; 4]; 4], ReadError> {
    let path = path.as_ref();
    let err = |kind| ReadError::new(path, kind);
    let bytes = read_small_text(path, SMALL_TEXT_LIMIT).map_err(err)?;
    text::read_matrix4(&bytes).map_err(err)
}

/// The most bytes [`read_small_text`] reads for a matrix or a pose list: far more than any such
/// file needs, far less than a point cloud passed there by mistake.
pub const SMALL_TEXT_LIMIT: u64 = 1 << 20;

/// The bytes of a small text file (a matrix, a pose list), refusing a device or socket
/// (`/dev/zero` never ends) and anything longer than `limit` bytes, before reading more than
/// `limit + 1` of them.
///
/// # Errors
/// [`ReadErrorKind::Io`]: the file cannot be read, is a device or socket, or is too long.
pub fn read_small_text(path: impl AsRef<Path>, limit: u64) -> Result<Vec<u8>, ReadErrorKind> {
    let path = path.as_ref();
    use std::io::Read;
    metadata_not_device(path, "a text file")?;
    let mut bytes = Vec::new();
    std::fs::File::open(path)?
        .take(limit + 1)
        .read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(ReadErrorKind::Io(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("longer than {limit} bytes: not a small text file (a point cloud?)"),
        )));
    }
    Ok(bytes)
}

/// `path`'s metadata, refusing a device or socket (`/dev/zero` never ends; pipes are allowed)
/// where `expected` (what the file should be, for the message) was asked for.
fn metadata_not_device(path: &Path, expected: &str) -> Result<std::fs::Metadata, ReadErrorKind> {
    let meta = std::fs::metadata(path)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = meta.file_type();
        if t.is_char_device() || t.is_block_device() || t.is_socket() {
            return Err(ReadErrorKind::Io(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("a device or socket, not {expected}"),
            )));
        }
    }
    #[cfg(not(unix))]
    let _ = expected;
    Ok(meta)
}

/// Header lines as `(1-based line number, text)`.
pub(crate) type HeaderLines<'a> = Vec<(usize, &'a str)>;

/// Splits header lines off the front of `bytes` up to and including the first line for which
/// `is_last` holds. Returns `(1-based line number, line without CR/LF)` pairs and the offset
/// of the first data byte.
pub(crate) fn header_lines<'a>(
    bytes: &'a [u8],
    expected: &'static str,
    is_last: impl Fn(&str) -> bool,
) -> Result<(HeaderLines<'a>, usize), ReadErrorKind> {
    let mut lines = Vec::new();
    let mut pos = 0;
    while pos < bytes.len() {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |e| pos + e);
        let line = lines.len() + 1;
        let raw = &bytes[pos..end];
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        let text = std::str::from_utf8(raw).map_err(|_| ReadErrorKind::NotText { line })?;
        lines.push((line, text));
        pos = (end + 1).min(bytes.len());
        if is_last(text.trim()) {
            return Ok((lines, pos));
        }
    }
    Err(ReadErrorKind::UnterminatedHeader { expected })
}

/// Refuses binary data beyond `end`, the end of what the header declares, unless it is only
/// whitespace or NUL padding (some writers end the file with a newline).
pub(crate) fn no_extra_binary(
    data: &[u8],
    end: usize,
    declared: impl FnOnce() -> String,
) -> Result<(), ReadErrorKind> {
    let rest = data.get(end..).unwrap_or_default();
    if rest.iter().all(|b| b.is_ascii_whitespace() || *b == 0) {
        Ok(())
    } else {
        Err(ReadErrorKind::ExtraData {
            at: format!(
                "byte {end} of the data ({} bytes after the declared records)",
                rest.len()
            ),
            declared: declared(),
        })
    }
}

/// Checks that every attribute name can be written to a header and does not clash with the
/// names the writer uses for positions, normals and curvature frames.
fn check_names(path: &Path, cloud: &PointCloud, normal_names: [&str; 3]) -> Result<(), WriteError> {
    let mut used: Vec<&str> = vec!["x", "y", "z"];
    if cloud.normals().is_some() {
        used.extend(normal_names);
    }
    if cloud.curvatures().is_some() {
        used.extend(CURVATURE_NAMES);
    }
    for a in cloud.attributes() {
        let problem = if a.name.is_empty() {
            Some("it is empty")
        } else if !a.name.bytes().all(|b| b.is_ascii_graphic()) {
            Some("headers need printable ASCII without spaces")
        } else if a.name == "_" {
            Some("`_` marks padding in PCD")
        } else if used.contains(&a.name.as_str()) {
            Some("another field of the file has this name")
        } else {
            None
        };
        if let Some(problem) = problem {
            return Err(WriteError {
                path: path.to_path_buf(),
                kind: WriteErrorKind::BadName {
                    name: a.name.clone(),
                    problem,
                },
            });
        }
        used.push(&a.name);
    }
    Ok(())
}

/// Writes `bytes` to `path` the way the cloud writers do: into a new temporary file in the same
/// folder, renamed over the destination once complete. A failed write leaves no half-written
/// file; other hard links to a replaced file keep their contents; a symbolic link stays a link
/// (the file it names is replaced); an existing file keeps its permissions, and a read-only one
/// is refused.
pub fn write_file_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<(), WriteError> {
    let path = path.as_ref();
    write_atomic(path, |w| w.write_all(bytes))
}

/// Writes through a temporary file in the same folder, renamed over `path` only once complete
/// ([`replace_file`]): a failed write never leaves a half-written file, and readers never see
/// one.
fn write_atomic(
    path: &Path,
    body: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), WriteError> {
    replace_file(path, None, |_, file| {
        let mut w = BufWriter::new(file);
        body(&mut w)?;
        w.flush()?;
        sync_if_file(&w.into_inner().map_err(|e| e.into_error())?)
    })
    .map_err(|e| WriteError {
        path: path.to_path_buf(),
        kind: e.into(),
    })
}

/// Flushes `f` to the disk if it is a regular file (a pipe or a terminal has no disk to reach,
/// and refuses `fsync`).
pub(crate) fn sync_if_file(f: &File) -> std::io::Result<()> {
    if f.metadata()?.is_file() {
        f.sync_all()?;
    }
    Ok(())
}

/// Replaces the file `path` names with one that `body` writes: `body` gets a new temporary file
/// in the same folder (its path and an open handle) and fills it; the temporary file is then
/// renamed over the destination, or removed if anything failed.
///
/// - The destination is the file at the end of `path`'s symbolic links, so a link stays a link
///   (a dangling link's target is created).
/// - An existing destination's permission bits carry over (not its owner or group); a read-only
///   one is refused (`PermissionDenied`), as writing it in place would be, and a directory too.
/// - A destination that exists but is not a regular file (a pipe or a terminal, such as
///   `/dev/stdout`) cannot be replaced: `body` writes it in place, through `path`.
/// - The temporary name is new (`create_new`, with a per-process counter), so no other file,
///   link or concurrent write is ever opened through it. It ends in `.{ext}` when `ext` is given
///   (for writers that choose the encoding by extension).
pub(crate) fn replace_file(
    path: &Path,
    ext: Option<&str>,
    body: impl FnOnce(&Path, File) -> std::io::Result<()>,
) -> std::io::Result<()> {
    use std::io::{Error, ErrorKind};
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let existing = std::fs::metadata(path).ok();
    let dest = match &existing {
        Some(m) if m.is_dir() => {
            return Err(Error::new(ErrorKind::IsADirectory, "it is a directory"));
        }
        Some(m) if m.permissions().readonly() => {
            return Err(Error::new(
                ErrorKind::PermissionDenied,
                "the file exists and is read-only",
            ));
        }
        Some(m) if !m.is_file() => return body(path, File::create(path)?),
        Some(_) => std::fs::canonicalize(path)?,
        None => match std::fs::read_link(path) {
            // A dangling link: its target, relative to the link's folder.
            Ok(target) => match path.parent() {
                Some(dir) if target.is_relative() => dir.join(target),
                _ => target,
            },
            Err(_) => path.to_path_buf(),
        },
    };
    let name = dest
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let suffix = ext.map(|e| format!(".{e}")).unwrap_or_default();
    let (tmp, file) = loop {
        let k = NEXT.fetch_add(1, Ordering::Relaxed);
        let tmp = dest.with_file_name(format!(
            ".{name}.{}.{k}.d2reg-tmp{suffix}",
            std::process::id()
        ));
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
        {
            Ok(f) => break (tmp, f),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    };
    let result = (|| {
        body(&tmp, file)?;
        if let Some(m) = &existing {
            std::fs::set_permissions(&tmp, m.permissions())?;
        }
        std::fs::rename(&tmp, &dest)
    })();
    if result.is_err() {
        // Best effort: the temporary file is ours and incomplete.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `cloud` as binary little-endian PLY: `x y z` (double when the cloud has a non-zero
/// origin, so world coordinates keep their precision; float otherwise), `nx ny nz` if the cloud
/// has normals, `k1 k2 e1x e1y e1z e2x e2y e2z` if it has curvature frames, then every
/// attribute as float. The file is written atomically (temporary file, then rename).
///
/// # Errors
/// [`WriteErrorKind::BadName`] for an attribute name a header cannot hold, or
/// [`WriteErrorKind::Io`].
pub fn write_ply(path: impl AsRef<Path>, cloud: &PointCloud) -> Result<(), WriteError> {
    let path = path.as_ref();
    check_names(path, cloud, ["nx", "ny", "nz"])?;
    write_atomic(path, |w| ply::write(w, cloud))
}

/// Writes `cloud` as PCD v0.7 (`ascii` or little-endian `binary`): fields as for
/// [`write_ply`], with normals named `normal_x normal_y normal_z`, and `VIEWPOINT` from
/// [`PointCloud::viewpoint`] (identity rotation). Written atomically.
///
/// # Errors
/// As [`write_ply`].
pub fn write_pcd(
    path: impl AsRef<Path>,
    cloud: &PointCloud,
    encoding: PcdEncoding,
) -> Result<(), WriteError> {
    let path = path.as_ref();
    check_names(path, cloud, ["normal_x", "normal_y", "normal_z"])?;
    write_atomic(path, |w| pcd::write(w, cloud, encoding))
}
