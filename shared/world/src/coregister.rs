//! Co-registration of the camera-side orthophoto onto the template: two
//! images of one grid that are not aligned to the pixel (the Sentinel-2 pair
//! of `data/sentinel2-brandenburg/` is off by about (+0.65, -1.95) px) carry
//! that offset as a systematic error between the truth the camera side is
//! rendered from and the map. The shift is measured by phase correlation
//! (OpenCV `phaseCorrelate`, Hanning-windowed) over windows where neither
//! image has clouds or no-data, and the camera side is resampled by it
//! (bilinear), so that a ground feature sits at the same pixel in both.

use opencv::core::{Mat, Point2d, Size, CV_64F};
use opencv::prelude::*;

use crate::raster::Raster;

/// Side of the correlation windows, px.
pub const WINDOW: usize = 512;

/// Why a shift could not be measured.
#[derive(Debug, thiserror::Error)]
pub enum CoregisterError {
    /// The two rasters are not on one grid.
    #[error("the orthophotos are on different grids ({0}x{1} and {2}x{3})")]
    Grids(usize, usize, usize, usize),
    /// Too few windows free of clouds and no-data in both images.
    #[error("only {found} {WINDOW} x {WINDOW} px windows free of clouds and no-data in both orthophotos (need 2) to measure their shift")]
    TooFewWindows {
        /// Usable windows.
        found: usize,
    },
    /// OpenCV failed.
    #[error("phase correlation failed: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// One window's measurement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WindowShift {
    /// Window's top-left pixel (col, row).
    pub at: (usize, usize),
    /// Shift (dcol, drow), px.
    pub shift: (f64, f64),
    /// Phase correlation peak's response, 0 to 1.
    pub response: f64,
}

/// The measured shift: a ground feature at pixel `(c, r)` of the template
/// appears at `(c + shift.0, r + shift.1)` in the camera side.
#[derive(Clone, Debug, PartialEq)]
pub struct Shift {
    /// Median over the windows (dcol, drow), px.
    pub shift: (f64, f64),
    /// Every window used.
    pub windows: Vec<WindowShift>,
}

/// Values above this are clouds (or other outliers to the ground's
/// brightness): the median plus 8 robust standard deviations (MAD) of the
/// valid (> 0) values. The same cut the 8-bit stretch uses.
pub fn cloud_cutoff(r: &Raster<f32>) -> f64 {
    let mut valid: Vec<f32> = r
        .data
        .iter()
        .copied()
        .filter(|v| *v > 0.0 && v.is_finite())
        .collect();
    if valid.is_empty() {
        return f64::INFINITY;
    }
    valid.sort_by(f32::total_cmp);
    let median = valid[valid.len() / 2] as f64;
    let mut dev: Vec<f32> = valid
        .iter()
        .map(|v| (*v as f64 - median).abs() as f32)
        .collect();
    dev.sort_by(f32::total_cmp);
    median + 8.0 * 1.4826 * dev[dev.len() / 2] as f64
}

/// Measures the camera side's shift against the template over windows with
/// less than 0.5% cloud or no-data pixels in either image. OpenCV's
/// sub-pixel peak is a centroid over 5 x 5 around the peak, biased toward
/// whole pixels when the peak is sharp (up to 0.3 px on synthetic textures
/// without noise); on the Sentinel-2 pair it agrees with the data README's
/// independent figure to 0.03 px.
pub fn measure_shift(
    template: &Raster<f32>,
    camera: &Raster<f32>,
) -> Result<Shift, CoregisterError> {
    if template.width != camera.width || template.height != camera.height {
        return Err(CoregisterError::Grids(
            template.width,
            template.height,
            camera.width,
            camera.height,
        ));
    }
    let (w, h) = (template.width, template.height);
    let (ct, cc) = (cloud_cutoff(template), cloud_cutoff(camera));
    let bad = |r: &Raster<f32>, cut: f64, c0: usize, r0: usize| {
        let mut n = 0usize;
        for row in r0..r0 + WINDOW {
            for &v in &r.data[row * w + c0..row * w + c0 + WINDOW] {
                if v.is_nan() || v <= 0.0 || v as f64 > cut {
                    n += 1;
                }
            }
        }
        n as f64 / (WINDOW * WINDOW) as f64
    };
    let mut hann = Mat::default();
    opencv::imgproc::create_hanning_window(
        &mut hann,
        Size::new(WINDOW as i32, WINDOW as i32),
        CV_64F,
    )?;
    let patch = |r: &Raster<f32>, c0: usize, r0: usize| -> Result<Mat, opencv::Error> {
        let data: Vec<f64> = (r0..r0 + WINDOW)
            .flat_map(|row| {
                r.data[row * w + c0..row * w + c0 + WINDOW]
                    .iter()
                    .map(|&v| v as f64)
            })
            .collect();
        // Without its mean, the windowed patch has no common, unshifted
        // component (the Hanning window itself) to correlate.
        let mean = data.iter().sum::<f64>() / data.len() as f64;
        let data: Vec<f64> = data.iter().map(|v| v - mean).collect();
        Mat::new_rows_cols_with_data(WINDOW as i32, WINDOW as i32, &data)?.try_clone()
    };
    let mut windows = Vec::new();
    let step = WINDOW / 2;
    let mut r0 = 0;
    while r0 + WINDOW <= h {
        let mut c0 = 0;
        while c0 + WINDOW <= w {
            if bad(template, ct, c0, r0) < 0.005 && bad(camera, cc, c0, r0) < 0.005 {
                let (a, b) = (patch(template, c0, r0)?, patch(camera, c0, r0)?);
                let mut response = 0.0;
                let p: Point2d =
                    opencv::imgproc::phase_correlate(&a, &b, &hann, Some(&mut response))?;
                windows.push(WindowShift {
                    at: (c0, r0),
                    shift: (p.x, p.y),
                    response,
                });
            }
            c0 += step;
        }
        r0 += step;
    }
    if windows.len() < 2 {
        return Err(CoregisterError::TooFewWindows {
            found: windows.len(),
        });
    }
    let median = |f: &dyn Fn(&WindowShift) -> f64| {
        let mut v: Vec<f64> = windows.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    let shift = (median(&|s| s.shift.0), median(&|s| s.shift.1));
    Ok(Shift { shift, windows })
}

/// The camera side resampled onto the template's pixels: value at `(c, r)`
/// is the camera side's at `(c + shift.0, r + shift.1)`, bilinear. A pixel
/// whose neighbourhood touches no-data (0) or the edge is no-data.
pub fn apply_shift(camera: &Raster<f32>, shift: (f64, f64)) -> Raster<f32> {
    let (w, h) = (camera.width, camera.height);
    let mut data = vec![0f32; w * h];
    for r in 0..h {
        for c in 0..w {
            let (u, v) = (c as f64 + shift.0, r as f64 + shift.1);
            if u < 0.0 || v < 0.0 {
                continue;
            }
            let (cu, rv) = (u as usize, v as usize);
            if cu + 1 >= w || rv + 1 >= h {
                continue;
            }
            let (fx, fy) = (u - cu as f64, v - rv as f64);
            let i = rv * w + cu;
            let (a, b, d, e) = (
                camera.data[i],
                camera.data[i + 1],
                camera.data[i + w],
                camera.data[i + w + 1],
            );
            if !(a > 0.0 && b > 0.0 && d > 0.0 && e > 0.0) {
                continue;
            }
            let top = a as f64 + (b - a) as f64 * fx;
            let bottom = d as f64 + (e - d) as f64 * fx;
            data[r * w + c] = (top + (bottom - top) * fy) as f32;
        }
    }
    Raster {
        width: w,
        height: h,
        data,
        geo: camera.geo,
        crs_wkt: camera.crs_wkt.clone(),
    }
}
