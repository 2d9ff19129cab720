//! `VisionError`: everything that can go wrong in the vision library (calibration
//! file, detector construction, image format, OpenCV calls), with the offending value.

/// Errors of the vision library.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    /// The camera calibration file could not be read, or is not valid.
    #[error(transparent)]
    CalibFile(#[from] crate::settings::ConfigError),
    /// A camera model built from values (not a file) is not valid.
    #[error("camera calibration: {0}")]
    CalibInvalid(crate::settings::FieldError),
    /// The model could not be serialized.
    #[error("cannot serialize the camera calibration: {0}")]
    CalibWrite(String),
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
