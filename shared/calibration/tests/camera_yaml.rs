//! `camera.yaml` as OpenCV writes it, its bad forms, and undistortion
//! against OpenCV's own point model.

use std::path::PathBuf;

use lodestar_calibration::{CalibrationError, CameraCalibration};
use lodestar_geometry::PinholeCamera;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lodestar-calibration-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// What OpenCV's `calibration` sample writes (trimmed of its extra fields).
const OPENCV_SAMPLE: &str = "%YAML:1.0
---
calibration_time: \"Tue 15 Dec 2026\"
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 554.5, 0., 321.25, 0., 553.75, 239.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.2, 0.05, 0.001, -0.0005, 0. ]
";

#[test]
fn reads_what_opencv_calibration_writes() {
    let path = scratch("sample.yaml");
    std::fs::write(&path, OPENCV_SAMPLE).unwrap();
    let c = CameraCalibration::read(&path).unwrap();
    assert_eq!((c.width, c.height), (640, 480));
    assert_eq!(c.camera, PinholeCamera::new(554.5, 553.75, 321.25, 239.5));
    assert_eq!(c.distortion, [-0.2, 0.05, 0.001, -0.0005, 0.0]);
    assert!(c.is_distorted());
}

#[test]
fn write_then_read_is_exact() {
    let path = scratch("roundtrip.yaml");
    let c = CameraCalibration {
        width: 800,
        height: 600,
        camera: PinholeCamera::new(700.123456789, 701.5, 400.25, 299.75),
        distortion: [-0.21, 0.031, 1e-4, -2e-4, 0.002],
    };
    c.write(&path).unwrap();
    assert_eq!(CameraCalibration::read(&path).unwrap(), c);
}

#[test]
fn bad_files_are_named() {
    let missing = scratch("nope.yaml");
    assert!(matches!(
        CameraCalibration::read(&missing),
        Err(CalibrationError::Missing { .. })
    ));
    let cases: [(&str, String, &str); 5] = [
        ("garbage.yaml", "this: [is not, {yaml".into(), "FileStorage"),
        (
            "nowidth.yaml",
            OPENCV_SAMPLE.replace("image_width: 640\n", ""),
            "image_width",
        ),
        (
            "shortd.yaml",
            OPENCV_SAMPLE
                .replace("cols: 5", "cols: 4")
                .replace("0.05, 0.001, -0.0005, 0.", "0.05, 0.001, -0.0005"),
            "distortion_coefficients",
        ),
        (
            "badk.yaml",
            OPENCV_SAMPLE.replace("554.5, 0., 321.25", "-554.5, 0., 321.25"),
            "camera_matrix",
        ),
        (
            "nank.yaml",
            OPENCV_SAMPLE.replace("553.75", ".NaN"),
            "camera_matrix",
        ),
    ];
    for (name, text, what) in cases {
        let path = scratch(name);
        std::fs::write(&path, text).unwrap();
        let err = CameraCalibration::read(&path).expect_err(name).to_string();
        assert!(
            err.contains(what) && err.contains(name),
            "{name}: error {err:?} does not name {what} and the file"
        );
    }
}

#[test]
fn undistortion_moves_pixels_where_opencv_says() {
    // A frame with one bright dot where a pinhole point lands once distorted;
    // after undistortion the dot is back at the pinhole position.
    let c = CameraCalibration {
        width: 320,
        height: 240,
        camera: PinholeCamera::new(280.0, 280.0, 160.0, 120.0),
        distortion: [-0.2, 0.03, 0.0, 0.0, 0.0],
    };
    let (u, v) = (40.0f64, 30.0f64); // near a corner, where k1 moves it most
    let (x, y) = ((u - 160.0) / 280.0, (v - 120.0) / 280.0);
    let r2 = x * x + y * y;
    let f = 1.0 + c.distortion[0] * r2 + c.distortion[1] * r2 * r2;
    let (ud, vd) = (160.0 + 280.0 * x * f, 120.0 + 280.0 * y * f);
    let mut frame = vec![0u8; 320 * 240];
    for dy in -2i32..=2 {
        for dx in -2i32..=2 {
            let (px, py) = (ud.round() as i32 + dx, vd.round() as i32 + dy);
            frame[(py * 320 + px) as usize] = 255;
        }
    }
    let mut out = vec![0u8; 320 * 240];
    c.undistorter()
        .unwrap()
        .undistort(&frame, 320, 240, &mut out)
        .unwrap();
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for (i, p) in out.iter().enumerate() {
        let w = *p as f64;
        sx += w * (i % 320) as f64;
        sy += w * (i / 320) as f64;
        sw += w;
    }
    let (cx, cy) = (sx / sw, sy / sw);
    // The dot was placed to the nearest pixel (0.5 px) and is 5 px wide; its
    // centroid after the remap lies within a pixel of the pinhole point,
    // while the distortion moved it by several pixels.
    assert!((ud - u).hypot(vd - v) > 5.0, "distortion too small to test");
    assert!(
        (cx - u).hypot(cy - v) < 1.0,
        "undistorted dot at ({cx:.2}, {cy:.2}), expected ({u}, {v})"
    );
    let err = c
        .undistorter()
        .unwrap()
        .undistort(&frame, 160, 120, &mut out)
        .unwrap_err();
    assert!(matches!(err, CalibrationError::SizeMismatch { .. }));
}
