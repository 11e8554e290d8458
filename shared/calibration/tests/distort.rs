//! The distorter is the undistorter's inverse: a pinhole frame pushed
//! through a k1 = -0.2 lens and undistorted again comes back, except where
//! the lens saw past the pinhole frame's edge.

use lodestar_calibration::CameraCalibration;
use lodestar_geometry::PinholeCamera;

#[test]
fn distorting_then_undistorting_gives_the_frame_back() {
    let (w, h) = (160u32, 120u32);
    let mut camera = CameraCalibration::pinhole(w, h, PinholeCamera::new(140.0, 140.0, 80.0, 60.0));
    camera.distortion = [-0.2, 0.05, 0.0, 0.0, 0.0];
    // A smooth texture: bilinear resampling twice keeps it to a gray level or two.
    let frame: Vec<u8> = (0..h)
        .flat_map(|v| {
            (0..w).map(move |u| {
                (128.0 + 60.0 * (u as f64 * 0.11).sin() * (v as f64 * 0.07).cos()) as u8
            })
        })
        .collect();
    let mut distorted = vec![0u8; frame.len()];
    camera
        .distorter()
        .unwrap()
        .undistort(&frame, w, h, &mut distorted)
        .unwrap();
    // Barrel distortion: the lens sees a wider field, so its corners fall
    // outside the pinhole frame (black), its centre on it.
    assert_eq!(distorted[0], 0, "corner past the pinhole frame");
    let centre = (h / 2 * w + w / 2) as usize;
    assert!((distorted[centre] as i32 - frame[centre] as i32).abs() <= 1);
    let mut back = vec![0u8; frame.len()];
    camera
        .undistorter()
        .unwrap()
        .undistort(&distorted, w, h, &mut back)
        .unwrap();
    let mut worst = 0;
    for v in 2..h - 2 {
        for u in 2..w - 2 {
            let i = (v * w + u) as usize;
            worst = worst.max((back[i] as i32 - frame[i] as i32).abs());
        }
    }
    // Two bilinear resamplings of a texture with a 57 px period: a few levels.
    assert!(worst <= 4, "largest difference {worst} gray levels");
}
