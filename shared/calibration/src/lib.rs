//! The camera's calibration and the undistortion of its frames.
//!
//! A recorded flight names its camera in `camera.yaml`, OpenCV FileStorage
//! YAML as OpenCV's calibration tools write it: `image_width`,
//! `image_height`, `camera_matrix` (3x3) and `distortion_coefficients`
//! (1x5, plumb-bob: k1 k2 p1 p2 k3). It is read with OpenCV's own
//! FileStorage, so whatever OpenCV writes, this reads.
//!
//! Feature extraction wants a pinhole image, so a distorted frame is
//! remapped once per frame through maps made once
//! (`initUndistortRectifyMap`, `remap`), keeping the camera matrix: the
//! undistorted frame is the pinhole camera `K` of the file.
#![deny(missing_docs)]

use std::path::{Path, PathBuf};

use lodestar_geometry::PinholeCamera;
use opencv::core::{self as cv, Mat, Size, CV_16SC2, CV_8UC1};
use opencv::prelude::*;

/// Why a calibration could not be read, written or used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// No file at the path.
    #[error("camera calibration {path} does not exist")]
    Missing {
        /// The path.
        path: PathBuf,
    },
    /// OpenCV could not parse the file.
    #[error("camera calibration {path} is not OpenCV FileStorage YAML: {reason}")]
    Unreadable {
        /// The path.
        path: PathBuf,
        /// OpenCV's message.
        reason: String,
    },
    /// A field is absent, of the wrong shape, or not a finite number.
    #[error("camera calibration {path}: field `{field}` {reason}")]
    Field {
        /// The path.
        path: PathBuf,
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A frame does not have the calibrated size.
    #[error("frame is {got_width}x{got_height} but the calibration is for {width}x{height}")]
    SizeMismatch {
        /// Calibrated width.
        width: u32,
        /// Calibrated height.
        height: u32,
        /// The frame's width.
        got_width: u32,
        /// The frame's height.
        got_height: u32,
    },
    /// An OpenCV call failed.
    #[error("OpenCV: {0}")]
    OpenCv(String),
}

impl From<opencv::Error> for CalibrationError {
    fn from(e: opencv::Error) -> Self {
        CalibrationError::OpenCv(e.to_string())
    }
}

/// A calibrated camera: size, pinhole intrinsics and plumb-bob distortion.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraCalibration {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// The camera matrix's intrinsics.
    pub camera: PinholeCamera,
    /// Plumb-bob coefficients k1, k2, p1, p2, k3.
    pub distortion: [f64; 5],
}

impl CameraCalibration {
    /// A camera without distortion.
    pub fn pinhole(width: u32, height: u32, camera: PinholeCamera) -> Self {
        Self {
            width,
            height,
            camera,
            distortion: [0.0; 5],
        }
    }

    /// True when any distortion coefficient is non-zero.
    pub fn is_distorted(&self) -> bool {
        self.distortion.iter().any(|d| *d != 0.0)
    }

    /// Reads `camera.yaml` with OpenCV's FileStorage.
    pub fn read(path: &Path) -> Result<Self, CalibrationError> {
        if !path.exists() {
            return Err(CalibrationError::Missing { path: path.into() });
        }
        let unreadable = |reason: String| CalibrationError::Unreadable {
            path: path.into(),
            reason,
        };
        let field = |field: &'static str, reason: &str| CalibrationError::Field {
            path: path.into(),
            field,
            reason: reason.into(),
        };
        let fs = cv::FileStorage::new(
            path.to_str()
                .ok_or_else(|| unreadable("path is not UTF-8".into()))?,
            cv::FileStorage_Mode::READ as i32,
            "",
        )
        .map_err(|e| unreadable(e.message))?;
        if !fs.is_opened().map_err(|e| unreadable(e.message))? {
            return Err(unreadable("OpenCV could not open it".into()));
        }
        let size = |name: &'static str| -> Result<u32, CalibrationError> {
            let node = fs.get(name).map_err(|e| unreadable(e.message))?;
            if node.is_none()? || !node.is_int()? {
                return Err(field(name, "is missing or not an integer"));
            }
            let v = node.to_i32()?;
            if !(1..=65_536).contains(&v) {
                return Err(field(name, &format!("is {v}, not in 1..=65536")));
            }
            Ok(v as u32)
        };
        let (width, height) = (size("image_width")?, size("image_height")?);
        let matrix =
            |name: &'static str, rows: i32, cols: i32| -> Result<Vec<f64>, CalibrationError> {
                let node = fs.get(name).map_err(|e| unreadable(e.message))?;
                if node.is_none()? {
                    return Err(field(name, "is missing"));
                }
                let m = node.mat().map_err(|e| {
                    field(name, &format!("is not an OpenCV matrix ({})", e.message))
                })?;
                if m.rows() * m.cols() != rows * cols || (m.rows() != rows && m.rows() != cols) {
                    return Err(field(
                        name,
                        &format!("is {}x{}, expected {rows}x{cols}", m.rows(), m.cols()),
                    ));
                }
                let mut f = Mat::default();
                m.convert_to(&mut f, cv::CV_64F, 1.0, 0.0)?;
                let f = f.reshape(1, 1)?;
                let values: Vec<f64> = (0..rows * cols)
                    .map(|i| f.at::<f64>(i).copied())
                    .collect::<Result<_, _>>()?;
                if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                    return Err(field(name, &format!("has a non-finite element at {i}")));
                }
                Ok(values)
            };
        let k = matrix("camera_matrix", 3, 3)?;
        let d = matrix("distortion_coefficients", 1, 5)?;
        let camera = PinholeCamera::new(k[0], k[4], k[2], k[5]);
        if !camera.is_valid()
            || k[1] != 0.0
            || k[3] != 0.0
            || k[6] != 0.0
            || k[7] != 0.0
            || k[8] != 1.0
        {
            return Err(field(
                "camera_matrix",
                "is not [fx 0 cx; 0 fy cy; 0 0 1] with positive focal lengths",
            ));
        }
        Ok(Self {
            width,
            height,
            camera,
            distortion: [d[0], d[1], d[2], d[3], d[4]],
        })
    }

    /// Writes `camera.yaml` with OpenCV's FileStorage (as OpenCV's
    /// calibration sample writes it).
    pub fn write(&self, path: &Path) -> Result<(), CalibrationError> {
        let name = path.to_str().ok_or_else(|| CalibrationError::Unreadable {
            path: path.into(),
            reason: "path is not UTF-8".into(),
        })?;
        let mut fs = cv::FileStorage::new(name, cv::FileStorage_Mode::WRITE as i32, "")?;
        fs.write_i32("image_width", self.width as i32)?;
        fs.write_i32("image_height", self.height as i32)?;
        fs.write_mat("camera_matrix", &self.camera_matrix()?)?;
        let d = Mat::from_slice(&self.distortion)?.try_clone()?;
        fs.write_mat("distortion_coefficients", &d)?;
        fs.release()?;
        Ok(())
    }

    /// `K` as a 3x3 `CV_64F` matrix.
    pub fn camera_matrix(&self) -> Result<Mat, CalibrationError> {
        let c = &self.camera;
        let rows = [[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]];
        Ok(Mat::from_slice_2d(&rows)?)
    }

    /// The maps that undistort this camera's frames, made once.
    pub fn undistorter(&self) -> Result<Undistorter, CalibrationError> {
        let k = self.camera_matrix()?;
        let d = Mat::from_slice(&self.distortion)?.try_clone()?;
        let (mut map1, mut map2) = (Mat::default(), Mat::default());
        opencv::calib3d::init_undistort_rectify_map(
            &k,
            &d,
            &Mat::default(),
            &k,
            Size::new(self.width as i32, self.height as i32),
            CV_16SC2,
            &mut map1,
            &mut map2,
        )?;
        Ok(Undistorter {
            width: self.width,
            height: self.height,
            map1,
            map2,
        })
    }
}

impl CameraCalibration {
    /// The maps that do the opposite of [`Self::undistorter`]: they turn a
    /// pinhole frame of `K` into the frame this camera would have taken,
    /// distortion and all (for tests and synthetic data). Each distorted
    /// pixel is undistorted with OpenCV's `undistortPointsIter` to where it
    /// samples the pinhole frame; outside that frame it is black.
    pub fn distorter(&self) -> Result<Undistorter, CalibrationError> {
        let (w, h) = (self.width as i32, self.height as i32);
        let mut pixels = cv::Vector::<cv::Point2f>::with_capacity((w * h) as usize);
        for v in 0..h {
            for u in 0..w {
                pixels.push(cv::Point2f::new(u as f32, v as f32));
            }
        }
        let k = self.camera_matrix()?;
        let d = Mat::from_slice(&self.distortion)?.try_clone()?;
        let mut ideal = cv::Vector::<cv::Point2f>::new();
        // Iterated to convergence: the default 5 iterations are off by
        // pixels at the corners of a strongly distorted lens.
        let criteria = cv::TermCriteria::new(
            cv::TermCriteria_Type::COUNT as i32 + cv::TermCriteria_Type::EPS as i32,
            100,
            1e-9,
        )?;
        opencv::calib3d::undistort_points_iter(
            &pixels,
            &mut ideal,
            &k,
            &d,
            &Mat::default(),
            &k,
            criteria,
        )?;
        let (mut map1, mut map2) = (
            Mat::new_rows_cols_with_default(h, w, cv::CV_32FC1, cv::Scalar::all(0.0))?,
            Mat::new_rows_cols_with_default(h, w, cv::CV_32FC1, cv::Scalar::all(0.0))?,
        );
        for (i, p) in ideal.iter().enumerate() {
            let (v, u) = (i as i32 / w, i as i32 % w);
            *map1.at_2d_mut::<f32>(v, u)? = p.x;
            *map2.at_2d_mut::<f32>(v, u)? = p.y;
        }
        Ok(Undistorter {
            width: self.width,
            height: self.height,
            map1,
            map2,
        })
    }
}

/// Undistorts 8-bit gray frames of one camera: the maps of
/// `initUndistortRectifyMap`, applied per frame with `remap` (bilinear).
pub struct Undistorter {
    width: u32,
    height: u32,
    map1: Mat,
    map2: Mat,
}

impl Undistorter {
    /// Undistorts `src` (row-major gray, `width * height` bytes) into `dst`.
    pub fn undistort(
        &self,
        src: &[u8],
        width: u32,
        height: u32,
        dst: &mut [u8],
    ) -> Result<(), CalibrationError> {
        if width != self.width || height != self.height {
            return Err(CalibrationError::SizeMismatch {
                width: self.width,
                height: self.height,
                got_width: width,
                got_height: height,
            });
        }
        let n = width as usize * height as usize;
        assert!(src.len() >= n && dst.len() >= n, "frame buffers too small");
        let (w, h) = (width as i32, height as i32);
        // SAFETY: both Mats borrow buffers of at least w*h bytes that outlive them.
        let input = unsafe {
            Mat::new_rows_cols_with_data_unsafe_def(h, w, CV_8UC1, src.as_ptr() as *mut _)
        }?;
        let mut output = unsafe {
            Mat::new_rows_cols_with_data_unsafe_def(h, w, CV_8UC1, dst.as_mut_ptr() as *mut _)
        }?;
        opencv::imgproc::remap(
            &input,
            &mut output,
            &self.map1,
            &self.map2,
            opencv::imgproc::INTER_LINEAR,
            cv::BORDER_CONSTANT,
            cv::Scalar::all(0.0),
        )?;
        Ok(())
    }
}
