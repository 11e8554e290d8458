//! The prefetch thread hands over the frame asked for, whatever was queued
//! before it: in order, skipping ahead, going back, and with a frame that
//! cannot be read (its error, then the next frame as usual).

use lodestar_calibration::CameraCalibration;
use lodestar_dataset::{Dataset, DatasetError, Prefetcher};
use lodestar_geometry::PinholeCamera;
use opencv::core::{Mat, Scalar, Vector, CV_8UC1};
use opencv::imgcodecs;

#[test]
fn prefetched_frames_are_the_ones_asked_for() {
    let dir = std::env::temp_dir().join(format!("lodestar-prefetch-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    std::fs::create_dir_all(dir.join("world")).unwrap();
    std::fs::write(dir.join("world/world.json"), "{}").unwrap();
    std::fs::write(dir.join("map.ldmap"), "map").unwrap();
    CameraCalibration::pinhole(16, 8, PinholeCamera::new(20.0, 20.0, 8.0, 4.0))
        .write(&dir.join("camera.yaml"))
        .unwrap();
    std::fs::write(
        dir.join("dataset.json"),
        r#"{"version": 1, "world": "world", "map": "map.ldmap", "camera": "camera.yaml",
            "initial": {"position": [0, 0, 0], "velocity": [0, 0, 0], "sigma": [1, 1, 1, 1, 1, 1]}}"#,
    )
    .unwrap();
    let mut frames = String::from("t,file\n");
    let mut motion = String::from("t,ax,ay,az\n");
    for k in 0..8 {
        let image =
            Mat::new_rows_cols_with_default(8, 16, CV_8UC1, Scalar::all(k as f64 * 10.0)).unwrap();
        let name = format!("frames/{k}.png");
        if k != 5 {
            imgcodecs::imwrite(dir.join(&name).to_str().unwrap(), &image, &Vector::new()).unwrap();
        }
        frames += &format!("{},{name}\n", k as f64 * 0.1);
        motion += &format!("{},0,0,0\n", k as f64 * 0.1);
    }
    std::fs::write(dir.join("frames.csv"), frames).unwrap();
    std::fs::write(dir.join("motion.csv"), motion).unwrap();
    let d = Dataset::load(&dir, 0.1).unwrap();
    let mut p = Prefetcher::new(d.reader().unwrap(), (0..8).collect(), d.pixels(), 2);
    p.start();
    let mut buf = vec![0u8; d.pixels()];
    let mut take = |i: usize| p.take(i, &mut buf).map(|()| buf[0]);
    assert_eq!(take(0).unwrap(), 0);
    assert_eq!(take(1).unwrap(), 10);
    // Skipping ahead past queued frames, then back to one passed over.
    assert_eq!(take(4).unwrap(), 40);
    assert_eq!(take(2).unwrap(), 20);
    assert!(matches!(take(5), Err(DatasetError::FrameMissing { .. })));
    assert_eq!(take(6).unwrap(), 60);
    assert_eq!(take(7).unwrap(), 70);
}
