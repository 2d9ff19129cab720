//! `VisionError`: everything that can go wrong in the vision library (calibration
//! file, detector construction, image format, OpenCV calls), with the offending value.

use std::path::PathBuf;

/// Errors of the vision library.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    /// The camera calibration file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The camera calibration file is not valid TOML of the expected shape.
    #[error("{path}:{line}: {message}")]
    CalibParse {
        /// The file.
        path: PathBuf,
        /// 1-based line (0 when unknown).
        line: usize,
        /// The parser's message.
        message: String,
    },
    /// A calibration value is out of range.
    #[error("{path}:{line}: {key}: {message}")]
    CalibInvalid {
        /// The file (empty when validated from memory).
        path: PathBuf,
        /// 1-based line of the key (0 when unknown).
        line: usize,
        /// The key path, e.g. `mount.z`.
        key: String,
        /// What was expected and what was found.
        message: String,
    },
    /// A tag family name the library does not know.
    #[error("unknown tag family {0:?} (expected tag36h11, tag25h9 or tagStandard41h12)")]
    UnknownFamily(String),
    /// A tag id outside the family's code book.
    #[error("tag id {id} is not in {family} (it has {codes} codes)")]
    TagIdOutOfRange {
        /// The family.
        family: &'static str,
        /// The requested id.
        id: u32,
        /// How many codes the family has.
        codes: u32,
    },
    /// The C library returned a null pointer where an object was expected.
    #[error("apriltag: {0} returned null (out of memory?)")]
    NullFromC(&'static str),
    /// A parameter outside what the library supports.
    #[error("invalid setting: {0}")]
    InvalidSetting(String),
    /// Camera calibration could not be done with the given views.
    #[error("calibration: {0}")]
    Calibration(String),
    /// The image handed to the detector is not usable.
    #[error("bad image: {0}")]
    BadImage(String),
    /// An OpenCV call failed.
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
}
