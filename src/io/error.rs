//! Typed errors for reading and writing. Every variant names where the problem is (line,
//! element, field) and the offending value, so that a message points at the byte to look at.

use std::fmt;
use std::path::PathBuf;

use thiserror::Error;

/// Reading a point cloud or matrix file failed. Displays as `FILE: PROBLEM`.
#[derive(Debug, Error)]
#[error("{}: {kind}", path.display())]
pub struct ReadError {
    /// The file that was being read.
    pub path: PathBuf,
    /// What went wrong, and where in the file.
    pub kind: ReadErrorKind,
}

impl ReadError {
    /// An error for `path`.
    pub fn new(path: impl Into<PathBuf>, kind: ReadErrorKind) -> Self {
        Self {
            path: path.into(),
            kind,
        }
    }
}

/// Where in a file a problem was found.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Location {
    /// A (1-based) text line.
    Line(usize),
    /// Record `index` (0-based) of element `element` in binary data.
    Record {
        /// Element name (PLY element, `point` for PCD).
        element: String,
        /// 0-based record index.
        index: usize,
    },
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(l) => write!(f, "line {l}"),
            Location::Record { element, index } => write!(f, "element `{element}` record {index}"),
        }
    }
}

/// The problems a reader can report. Non-exhaustive: the `Las` variant exists only with the
/// `las` feature, and later readers may add problems, so a `match` needs a `_` arm.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ReadErrorKind {
    /// The operating system refused to open or read the file.
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// Neither the first bytes nor the extension identify a known format.
    #[error("unknown format: {reason}")]
    UnknownFormat {
        /// Why detection failed (the extension seen, the first bytes).
        reason: String,
    },
    /// The header ended (end of file) before its terminator (`end_header`, `DATA`).
    #[error("header is not terminated: no `{expected}` line before the end of the file")]
    UnterminatedHeader {
        /// The terminator that was expected.
        expected: &'static str,
    },
    /// A large file whose header does not end within its first `limit` bytes (checked
    /// before the file is read whole).
    #[error("header is not terminated: no `{expected}` line in the first {limit} bytes")]
    HeaderTooLong {
        /// The line that ends the header (`end_header`, `DATA`).
        expected: &'static str,
        /// Bytes searched.
        limit: usize,
    },
    /// Text where text was expected is not UTF-8.
    #[error("line {line}: not UTF-8 text")]
    NotText {
        /// 1-based line.
        line: usize,
    },
    /// A header line is malformed.
    #[error("line {line}: bad header line `{text}`: {problem}")]
    BadHeader {
        /// 1-based line.
        line: usize,
        /// The line as read.
        text: String,
        /// What is wrong with it.
        problem: String,
    },
    /// A property or field has an unknown or unsupported type.
    #[error("line {line}: field `{field}` has unknown type `{ty}`")]
    UnknownType {
        /// 1-based header line.
        line: usize,
        /// Field or property name.
        field: String,
        /// The type as written.
        ty: String,
    },
    /// An encoding (PLY `format`, PCD `DATA`) that this reader does not support.
    #[error("line {line}: unsupported data encoding `{value}`")]
    UnsupportedEncoding {
        /// 1-based header line.
        line: usize,
        /// The encoding as written.
        value: String,
    },
    /// Header counts that disagree with each other (PCD `SIZE` vs `FIELDS`, `WIDTH*HEIGHT` vs
    /// `POINTS`).
    #[error("line {line}: {what}: expected {expected}, found {found}")]
    CountMismatch {
        /// 1-based header line.
        line: usize,
        /// What was counted.
        what: String,
        /// The count the rest of the header implies.
        expected: u64,
        /// The count found.
        found: u64,
    },
    /// A field needed to make a point cloud is missing.
    #[error("no `{field}` field")]
    MissingField {
        /// The missing field.
        field: String,
    },
    /// The same field name appears twice.
    #[error("field `{field}` appears twice")]
    DuplicateField {
        /// The repeated name.
        field: String,
    },
    /// A PLY file has no `vertex` element.
    #[error("no `vertex` element (elements: {found})")]
    MissingElement {
        /// The elements that are there.
        found: String,
    },
    /// Binary data is shorter than the header's counts say (also catches counts that claim
    /// gigabytes: checked before anything is allocated).
    #[error(
        "element `{element}`: header claims {count} records needing {needed} bytes, \
         but only {available} bytes follow"
    )]
    Truncated {
        /// Element name.
        element: String,
        /// Record count from the header.
        count: u64,
        /// Bytes the records need (saturating).
        needed: u64,
        /// Bytes there are.
        available: u64,
    },
    /// Text data ends before the header's count of records.
    #[error("element `{element}`: header claims {expected} records, the data ends after {found}")]
    TooFewRecords {
        /// Element name.
        element: String,
        /// Record count from the header.
        expected: u64,
        /// Records found.
        found: u64,
    },
    /// A variable-size record (with a list property) runs past the end of the data.
    #[error("{at}: record runs past the end of the data")]
    RecordPastEnd {
        /// Where.
        at: Location,
    },
    /// A text line holds the wrong number of values.
    #[error("line {line}: expected {expected} values, found {found}")]
    WrongValueCount {
        /// 1-based line.
        line: usize,
        /// Values expected.
        expected: usize,
        /// Values found.
        found: usize,
    },
    /// A value does not parse as its field's type.
    #[error("line {line}: field `{field}`: `{value}` is not a valid {ty}")]
    BadValue {
        /// 1-based line.
        line: usize,
        /// Field name.
        field: String,
        /// The token as written.
        value: String,
        /// The type expected.
        ty: &'static str,
    },
    /// A value that must be finite (matrix entries) is NaN or infinite.
    #[error("line {line}: `{value}` is not finite")]
    NonFinite {
        /// 1-based line.
        line: usize,
        /// The token as written.
        value: String,
    },
    /// A matrix file without exactly four rows.
    #[error("expected 4 matrix rows, found {found}")]
    WrongRowCount {
        /// Rows found.
        found: usize,
    },
    /// LZF decompression of PCD `binary_compressed` data failed.
    #[error("binary_compressed data: {problem}")]
    Decompress {
        /// What failed.
        problem: String,
    },
    /// A LAS/LAZ structure claims more than the file can hold (checked before the `las` crate
    /// would allocate it).
    #[error("LAS/LAZ: {what} claims {claimed}, more than {bytes} file bytes can hold")]
    LasTooLarge {
        /// The structure (`LAZ chunk table`, `extended VLR`, `compressed points`).
        what: &'static str,
        /// What it claims (a count or a byte length).
        claimed: u64,
        /// The file's size in bytes.
        bytes: u64,
    },
    /// The LAS/LAZ decoder panicked on corrupt data (caught; the `laz` crate indexes slices
    /// with lengths read from the file).
    #[error("LAS/LAZ: corrupt data crashed the decoder: {message}")]
    LasDecoder {
        /// The decoder's panic message.
        message: String,
    },
    /// Data beyond what the header declares: its counts do not describe the file, and reading
    /// only what they declare would drop the rest without a word.
    #[error("{at}: more data than the header declares ({declared}); the header's counts do not match the data")]
    ExtraData {
        /// Where the undeclared data begins: `line N` (text) or `byte N of the data, M bytes`
        /// (binary).
        at: String,
        /// What the header declares (`element `vertex`: 100 records`, `100 points`).
        declared: String,
    },
    /// A LAS/LAZ header's scale factor that would put every point on one plane (zero) or
    /// nowhere (not finite).
    #[error("LAS/LAZ header: the {axis} scale factor is {scale}; it must be finite and non-zero")]
    LasBadScale {
        /// `x`, `y` or `z`.
        axis: char,
        /// The scale factor read.
        scale: f64,
    },
    /// The LAS/LAZ library rejected the file.
    #[cfg(feature = "las")]
    #[error("LAS/LAZ: {0}")]
    Las(#[from] las::Error),
    /// A format whose reader this build of d2reg leaves out.
    #[error("{format} files need d2reg built with the `{feature}` feature (on by default)")]
    FeatureDisabled {
        /// The format (`LAS/LAZ`).
        format: &'static str,
        /// The Cargo feature that adds its reader.
        feature: &'static str,
    },
    /// A finite coordinate so large that it cannot be a position (the f32 working coordinates
    /// would overflow or lose all precision).
    #[error("point {point}: coordinate {value:e} is beyond +-{limit:e}")]
    CoordinateOutOfRange {
        /// 0-based index of the point in the file.
        point: usize,
        /// The coordinate.
        value: f64,
        /// The largest magnitude accepted.
        limit: f64,
    },
    /// The file holds no points.
    #[error("the file holds no points")]
    Empty,
    /// Every point has a NaN or infinite coordinate.
    #[error("all {points} points have a non-finite coordinate")]
    AllInvalid {
        /// Points in the file.
        points: usize,
    },
}

/// Writing a point cloud failed. Displays as `FILE: PROBLEM`.
#[derive(Debug, Error)]
#[error("{}: {kind}", path.display())]
pub struct WriteError {
    /// The file that was being written.
    pub path: PathBuf,
    /// What went wrong.
    pub kind: WriteErrorKind,
}

/// The problems a writer can report.
#[derive(Debug, Error)]
pub enum WriteErrorKind {
    /// Creating, writing or renaming the file failed.
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// An attribute name cannot be written in the format's header (empty, whitespace,
    /// non-ASCII) or clashes with a name the writer uses.
    #[error("attribute name `{name}` cannot be written: {problem}")]
    BadName {
        /// The attribute name.
        name: String,
        /// Why not.
        problem: &'static str,
    },
}
