//! The vision crate's errors. OpenCV's and AprilTag's own error types do not leave the crate.

/// What went wrong in the vision pipeline.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VisionError {
    /// A file could not be read or written.
    #[error("{path}: {detail}")]
    Io {
        /// The file.
        path: String,
        /// What happened.
        detail: String,
    },
    /// A file's content is not what it should be.
    #[error("{path}: {detail}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        detail: String,
    },
    /// An unknown tag family.
    #[error("unknown tag family '{name}'; known: {known}")]
    UnknownFamily {
        /// The name given.
        name: String,
        /// The names known.
        known: String,
    },
    /// OpenCV refused (its message, for the log).
    #[error("OpenCV: {0}")]
    OpenCv(String),
    /// The detector thread is gone.
    #[error("the tag detector stopped")]
    DetectorStopped,
    /// A camera source could not deliver.
    #[error("camera: {0}")]
    Camera(String),
    /// A calibration could not be computed.
    #[error("calibration: {0}")]
    Calibration(String),
}

impl From<opencv::Error> for VisionError {
    fn from(e: opencv::Error) -> Self {
        VisionError::OpenCv(e.message)
    }
}
