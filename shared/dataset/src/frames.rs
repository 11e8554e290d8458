//! Reading a dataset's frames: image files (PNG, JPEG, TIFF, 8-bit gray or
//! colour, through OpenCV's `imread`) or the frames of one video (OpenCV's
//! `VideoCapture`), as 8-bit gray, undistorted when the camera has lens
//! distortion.

use std::path::PathBuf;

use lodestar_calibration::Undistorter;
use opencv::core::Mat;
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc, videoio};

use crate::{Dataset, DatasetError};

/// Where a frame's pixels are.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameRef {
    /// An image file.
    File(PathBuf),
    /// A frame (0-based) of the dataset's video.
    Video(u64),
}

/// Reads frames of one dataset into caller-owned 8-bit gray buffers.
pub struct FrameReader {
    frames: Vec<crate::FrameEntry>,
    width: u32,
    height: u32,
    camera: PathBuf,
    undistorter: Option<Undistorter>,
    video: Option<(PathBuf, videoio::VideoCapture, u64)>,
    image: Mat,
    gray: Mat,
}

impl FrameReader {
    pub(crate) fn new(d: &Dataset) -> Result<Self, DatasetError> {
        let undistorter = if d.calibration.is_distorted() {
            Some(d.calibration.undistorter()?)
        } else {
            None
        };
        let video = match &d.manifest.video {
            Some(path) => {
                let fail = |reason: String| DatasetError::Video {
                    path: path.clone(),
                    reason,
                };
                let name = path
                    .to_str()
                    .ok_or_else(|| fail("path is not UTF-8".into()))?;
                let capture = videoio::VideoCapture::from_file(name, videoio::CAP_ANY)
                    .map_err(|e| fail(e.message))?;
                if !capture.is_opened().map_err(|e| fail(e.message))? {
                    return Err(fail("OpenCV cannot open it".into()));
                }
                Some((path.clone(), capture, 0))
            }
            None => None,
        };
        Ok(Self {
            frames: d.frames.clone(),
            width: d.calibration.width,
            height: d.calibration.height,
            camera: d.manifest.camera.clone(),
            undistorter,
            video,
            image: Mat::default(),
            gray: Mat::default(),
        })
    }

    /// Whether frames are undistorted on the way.
    pub fn undistorts(&self) -> bool {
        self.undistorter.is_some()
    }

    /// Reads frame `index` (of [`Dataset::frames`]) into `out`
    /// (`width * height` bytes, row-major gray), undistorted.
    pub fn read(&mut self, index: usize, out: &mut [u8]) -> Result<(), DatasetError> {
        let entry = &self.frames[index];
        let line = entry.line;
        let path = match &entry.frame {
            FrameRef::File(path) => {
                if !path.exists() {
                    return Err(DatasetError::FrameMissing {
                        path: path.clone(),
                        line,
                    });
                }
                let unreadable = |reason: String| DatasetError::FrameUnreadable {
                    path: path.clone(),
                    line,
                    reason,
                };
                let name = path
                    .to_str()
                    .ok_or_else(|| unreadable("path is not UTF-8".into()))?;
                self.gray = imgcodecs::imread(name, imgcodecs::IMREAD_GRAYSCALE)
                    .map_err(|e| unreadable(e.message))?;
                if self.gray.empty() {
                    return Err(unreadable("not an image OpenCV can decode".into()));
                }
                path.clone()
            }
            FrameRef::Video(i) => {
                let (path, capture, next) =
                    self.video.as_mut().expect("video opened with the dataset");
                let named = path.join(format!("#{i}"));
                let unreadable = |reason: String| DatasetError::FrameUnreadable {
                    path: named.clone(),
                    line,
                    reason,
                };
                if *next != *i {
                    capture
                        .set(videoio::CAP_PROP_POS_FRAMES, *i as f64)
                        .map_err(|e| unreadable(e.message))?;
                }
                let ok = capture
                    .read(&mut self.image)
                    .map_err(|e| unreadable(e.message))?;
                *next = i + 1;
                if !ok || self.image.empty() {
                    return Err(unreadable("the video has no such frame".into()));
                }
                if self.image.channels() == 1 {
                    std::mem::swap(&mut self.gray, &mut self.image);
                } else {
                    imgproc::cvt_color_def(&self.image, &mut self.gray, imgproc::COLOR_BGR2GRAY)?;
                }
                named
            }
        };
        if self.gray.depth() != opencv::core::CV_8U {
            return Err(DatasetError::FrameUnreadable {
                path,
                line,
                reason: "not 8-bit".into(),
            });
        }
        let (w, h) = (self.gray.cols() as u32, self.gray.rows() as u32);
        if (w, h) != (self.width, self.height) {
            return Err(DatasetError::FrameSize {
                path,
                line,
                width: w,
                height: h,
                camera: self.camera.clone(),
                expected_width: self.width,
                expected_height: self.height,
            });
        }
        if !self.gray.is_continuous() {
            self.gray = self.gray.try_clone()?;
        }
        let pixels = self.gray.data_bytes()?;
        match &self.undistorter {
            Some(u) => u.undistort(pixels, w, h, out)?,
            None => out[..pixels.len()].copy_from_slice(pixels),
        }
        Ok(())
    }
}
