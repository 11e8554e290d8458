//! Every way a dataset can be wrong, each named with the file and the place.

use std::path::PathBuf;

use lodestar_calibration::CalibrationError;

/// Why a dataset (or one of its frames) could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file the dataset needs is not there.
    #[error("{path} does not exist")]
    Missing {
        /// The path.
        path: PathBuf,
    },
    /// A file exists but could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The system's error.
        source: std::io::Error,
    },
    /// `dataset.json` is not the documented object.
    #[error("{path}: {reason}")]
    Manifest {
        /// The path of `dataset.json`.
        path: PathBuf,
        /// What is wrong, with the field.
        reason: String,
    },
    /// A CSV file's first line is not one of the accepted headers.
    #[error("{path}: header `{found}`, expected {expected}")]
    Header {
        /// The file.
        path: PathBuf,
        /// The header found.
        found: String,
        /// The accepted headers.
        expected: String,
    },
    /// A CSV field is not a number (or the row has the wrong number of fields).
    #[error("{path} line {line}, column `{column}`: {reason}")]
    Field {
        /// The file.
        path: PathBuf,
        /// 1-based line (the header is line 1).
        line: usize,
        /// The column's name.
        column: String,
        /// What is wrong.
        reason: String,
    },
    /// A CSV field is NaN or infinite.
    #[error("{path} line {line}, column `{column}`: {value} is not a finite number")]
    NotFinite {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The column's name.
        column: String,
        /// The text found.
        value: String,
    },
    /// A row's time is not after the previous row's.
    #[error("{path} line {line}: t = {t} s does not increase (previous row t = {previous} s)")]
    NotMonotonic {
        /// The file.
        path: PathBuf,
        /// 1-based line of the offending row.
        line: usize,
        /// Its time, s.
        t: f64,
        /// The previous row's time, s.
        previous: f64,
    },
    /// Rows are further apart than a tick (or the file starts later than a
    /// tick after the flight's start).
    #[error("{path}: hole from t = {from} s to t = {to} s, longer than the tick {tick} s")]
    Gap {
        /// The file.
        path: PathBuf,
        /// Start of the hole, s.
        from: f64,
        /// End of the hole, s.
        to: f64,
        /// The tick, s.
        tick: f64,
    },
    /// A CSV file has a header and no rows.
    #[error("{path} has no rows")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// `camera.yaml` could not be read or used.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// A frame named in `frames.csv` is not there.
    #[error("frame {path} (frames.csv line {line}) does not exist")]
    FrameMissing {
        /// The frame's path.
        path: PathBuf,
        /// Its line in `frames.csv`.
        line: usize,
    },
    /// A frame could not be decoded as an 8-bit image.
    #[error("frame {path} (frames.csv line {line}) cannot be read: {reason}")]
    FrameUnreadable {
        /// The frame's path (or the video and the frame index).
        path: PathBuf,
        /// Its line in `frames.csv`.
        line: usize,
        /// What OpenCV said.
        reason: String,
    },
    /// A frame's size is not the calibrated size.
    #[error(
        "frame {path} (frames.csv line {line}) is {width}x{height} but {camera} is for {expected_width}x{expected_height}"
    )]
    FrameSize {
        /// The frame.
        path: PathBuf,
        /// Its line in `frames.csv`.
        line: usize,
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
        /// The calibration file.
        camera: PathBuf,
        /// Calibrated width.
        expected_width: u32,
        /// Calibrated height.
        expected_height: u32,
    },
    /// The video named in `dataset.json` could not be opened.
    #[error("video {path}: {reason}")]
    Video {
        /// The video.
        path: PathBuf,
        /// What OpenCV said.
        reason: String,
    },
    /// `truth.csv` in WGS 84 could not be brought into the world's frame.
    #[error("{path}: {reason}")]
    Geo {
        /// The truth file.
        path: PathBuf,
        /// The world or GDAL's reason.
        reason: String,
    },
    /// An OpenCV call failed.
    #[error("OpenCV: {0}")]
    OpenCv(String),
}

impl From<opencv::Error> for DatasetError {
    fn from(e: opencv::Error) -> Self {
        DatasetError::OpenCv(e.to_string())
    }
}

/// An `Io` error for `path`.
pub(crate) fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| {
        if source.kind() == std::io::ErrorKind::NotFound {
            DatasetError::Missing { path: path.into() }
        } else {
            DatasetError::Io {
                path: path.into(),
                source,
            }
        }
    }
}
