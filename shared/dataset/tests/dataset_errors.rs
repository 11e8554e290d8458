//! Loading a dataset: a good one loads with its motion, truth and frame
//! schedule as documented; each kind of bad input gives its named error
//! with the file and the place.

use std::path::{Path, PathBuf};

use lodestar_calibration::CameraCalibration;
use lodestar_dataset::{Dataset, DatasetError};
use lodestar_geometry::PinholeCamera;
use opencv::core::{Mat, Scalar, Vector, CV_8UC1};
use opencv::imgcodecs;

const TICK: f64 = 0.1;

/// A small good dataset: 4 frames of 32x24 at 0, 0.1, 0.2, 0.3 s, motion
/// and truth every tick, a stand-in world and map (only their presence is
/// checked for local truth).
fn good(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lodestar-dataset-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    std::fs::create_dir_all(dir.join("world")).unwrap();
    std::fs::write(dir.join("world/world.json"), "{}").unwrap();
    std::fs::write(dir.join("map.ldmap"), "map").unwrap();
    CameraCalibration::pinhole(32, 24, PinholeCamera::new(30.0, 30.0, 16.0, 12.0))
        .write(&dir.join("camera.yaml"))
        .unwrap();
    std::fs::write(
        dir.join("dataset.json"),
        r#"{"version": 1, "world": "world", "map": "map.ldmap", "camera": "camera.yaml",
            "initial": {"position": [0, 0, 500], "velocity": [50, 0, 0],
                        "sigma": [20, 20, 20, 2, 2, 2]}}"#,
    )
    .unwrap();
    let mut frames = String::from("t,file\n");
    for k in 0..4 {
        let image =
            Mat::new_rows_cols_with_default(24, 32, CV_8UC1, Scalar::all(10.0 * k as f64)).unwrap();
        let name = format!("frames/{k}.png");
        imgcodecs::imwrite(dir.join(&name).to_str().unwrap(), &image, &Vector::new()).unwrap();
        frames += &format!("{},{name}\n", k as f64 * TICK);
    }
    std::fs::write(dir.join("frames.csv"), frames).unwrap();
    std::fs::write(
        dir.join("motion.csv"),
        "t,ax,ay,az\n0,1,0,0\n0.1,2,0,0\n0.15,4,0,0\n0.2,0,0,1\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("truth.csv"),
        "t,x,y,z\n0,0,0,500\n0.1,5,0,500\n0.2,10,0,501\n0.3,15,0,502\n",
    )
    .unwrap();
    dir
}

fn load_err(dir: &Path) -> DatasetError {
    Dataset::load(dir, TICK).expect_err("the dataset must be refused")
}

#[test]
fn a_good_dataset_loads_with_its_motion_truth_and_schedule() {
    let dir = good("ok");
    let d = Dataset::load(&dir, TICK).unwrap();
    assert_eq!(d.frames.len(), 4);
    assert!(d.manifest.world.is_absolute() && d.manifest.camera.ends_with("camera.yaml"));
    // The last row holds a tick: ticks at 0, 0.1, 0.2, 0.3.
    assert_eq!(d.ticks(TICK), 4);
    // One row over the whole tick: exactly it; two: the time-weighted mean.
    assert_eq!(d.motion.mean(0.0, 0.1), [1.0, 0.0, 0.0]);
    let m = d.motion.mean(0.1, 0.2);
    // Half the tick at 2, half at 4: 3, to rounding of the decimal times.
    assert!((m[0] - 3.0).abs() < 1e-9, "{m:?}");
    let truth = d.truth.as_ref().unwrap();
    assert_eq!(truth.at(0.1).unwrap()[..3], [5.0, 0.0, 500.0]);
    let mid = truth.at(0.25).unwrap();
    // Halfway between rows, velocity the slope between them (rounding only).
    assert!((mid[0] - 12.5).abs() < 1e-9 && (mid[2] - 501.5).abs() < 1e-9);
    assert!((mid[3] - 50.0).abs() < 1e-6 && (mid[5] - 10.0).abs() < 1e-6);
    assert!(truth.at(0.4).is_none(), "no truth after the last row");
    let s = d.schedule(TICK, 4);
    assert_eq!(s.by_tick.len(), 4);
    assert_eq!((s.skipped, s.off_tick, s.frame_every), (0, 0, 1));
    let mut reader = d.reader().unwrap();
    let mut buf = vec![0u8; d.pixels()];
    reader.read(2, &mut buf).unwrap();
    assert!(buf.iter().all(|&p| p == 20), "frame 2 is gray 20");
}

#[test]
fn frames_between_ticks_go_to_the_nearest_with_the_offset_counted() {
    let dir = good("offsets");
    std::fs::write(
        dir.join("frames.csv"),
        "t,file\n0.004,frames/0.png\n0.13,frames/1.png\n0.17,frames/2.png\n0.3,frames/3.png\n",
    )
    .unwrap();
    let s = Dataset::load(&dir, TICK).unwrap().schedule(TICK, 4);
    // 0.13 -> tick 1 (30 ms off), 0.17 -> tick 2 (30 ms off), 0.004 -> tick 0.
    assert_eq!(s.by_tick.keys().copied().collect::<Vec<_>>(), [0, 1, 2, 3]);
    assert_eq!(s.off_tick, 3);
    assert!((s.max_offset_s - 0.03).abs() < 1e-9, "{}", s.max_offset_s);
}

#[test]
fn a_missing_or_unreadable_frame_is_named_when_read() {
    let dir = good("missing");
    std::fs::remove_file(dir.join("frames/1.png")).unwrap();
    std::fs::write(dir.join("frames/2.png"), "not a png").unwrap();
    // The dataset still loads: a missing frame is a dropped frame in flight.
    let d = Dataset::load(&dir, TICK).unwrap();
    let mut reader = d.reader().unwrap();
    let mut buf = vec![0u8; d.pixels()];
    match reader.read(1, &mut buf) {
        Err(DatasetError::FrameMissing { path, line }) => {
            assert!(
                path.ends_with("frames/1.png") && line == 3,
                "{path:?} {line}"
            )
        }
        other => panic!("expected FrameMissing, got {other:?}"),
    }
    match reader.read(2, &mut buf) {
        Err(e @ DatasetError::FrameUnreadable { .. }) => {
            assert!(e.to_string().contains("frames/2.png"), "{e}")
        }
        other => panic!("expected FrameUnreadable, got {other:?}"),
    }
    reader.read(3, &mut buf).expect("the next frame reads");
}

#[test]
fn frame_times_that_do_not_increase_name_the_line() {
    let dir = good("monotonic");
    std::fs::write(
        dir.join("frames.csv"),
        "t,file\n0,frames/0.png\n0.2,frames/1.png\n0.1,frames/2.png\n",
    )
    .unwrap();
    match load_err(&dir) {
        DatasetError::NotMonotonic { path, line, .. } => {
            assert!(path.ends_with("frames.csv") && line == 4, "{path:?} {line}")
        }
        e => panic!("expected NotMonotonic, got {e}"),
    }
}

#[test]
fn a_camera_yaml_opencv_cannot_read_is_refused() {
    let dir = good("yaml");
    std::fs::write(dir.join("camera.yaml"), "image_width: [unclosed\n").unwrap();
    assert!(
        matches!(load_err(&dir), DatasetError::Calibration(_)),
        "broken camera.yaml"
    );
}

#[test]
fn frames_of_another_size_than_the_calibration_are_refused() {
    let dir = good("size");
    CameraCalibration::pinhole(64, 48, PinholeCamera::new(60.0, 60.0, 32.0, 24.0))
        .write(&dir.join("camera.yaml"))
        .unwrap();
    match load_err(&dir) {
        e @ DatasetError::FrameSize { .. } => {
            let text = e.to_string();
            assert!(text.contains("32x24") && text.contains("64x48"), "{text}");
        }
        e => panic!("expected FrameSize, got {e}"),
    }
}

#[test]
fn holes_in_motion_or_truth_name_the_time() {
    let dir = good("holes");
    std::fs::write(
        dir.join("motion.csv"),
        "t,ax,ay,az\n0,1,0,0\n0.1,1,0,0\n0.35,1,0,0\n",
    )
    .unwrap();
    match load_err(&dir) {
        DatasetError::Gap { path, from, to, .. } => {
            assert!(
                path.ends_with("motion.csv") && from == 0.1 && to == 0.35,
                "{from} {to}"
            )
        }
        e => panic!("expected Gap in motion, got {e}"),
    }
    let dir = good("truth-hole");
    std::fs::write(dir.join("truth.csv"), "t,x,y,z\n0,0,0,0\n0.3,1,1,1\n").unwrap();
    match load_err(&dir) {
        DatasetError::Gap { path, from, to, .. } => {
            assert!(
                path.ends_with("truth.csv") && from == 0.0 && to == 0.3,
                "{from} {to}"
            )
        }
        e => panic!("expected Gap in truth, got {e}"),
    }
}

#[test]
fn nan_fields_name_line_and_column() {
    let dir = good("nan");
    std::fs::write(dir.join("motion.csv"), "t,ax,ay,az\n0,1,0,0\n0.1,1,NaN,0\n").unwrap();
    match load_err(&dir) {
        DatasetError::NotFinite {
            path, line, column, ..
        } => {
            assert!(path.ends_with("motion.csv") && line == 3 && column == "ay")
        }
        e => panic!("expected NotFinite, got {e}"),
    }
    let dir = good("nan-truth");
    std::fs::write(dir.join("truth.csv"), "t,x,y,z\n0,0,0,0\n0.1,nan,0,0\n").unwrap();
    match load_err(&dir) {
        DatasetError::NotFinite { line, column, .. } => assert!(line == 3 && column == "x"),
        e => panic!("expected NotFinite, got {e}"),
    }
}

#[test]
fn a_bad_manifest_or_header_is_named() {
    let dir = good("manifest");
    std::fs::write(dir.join("dataset.json"), r#"{"version": 2}"#).unwrap();
    assert!(matches!(load_err(&dir), DatasetError::Manifest { .. }));
    let dir = good("header");
    std::fs::write(dir.join("motion.csv"), "time,ax,ay,az\n0,1,0,0\n").unwrap();
    match load_err(&dir) {
        DatasetError::Header { found, .. } => assert_eq!(found, "time,ax,ay,az"),
        e => panic!("expected Header, got {e}"),
    }
}

#[test]
fn frames_of_a_video_are_read_by_index() {
    use opencv::core::{Size, CV_8UC3};
    use opencv::prelude::*;
    use opencv::videoio::VideoWriter;
    let dir = good("video");
    let path = dir.join("flight.avi");
    let fourcc = VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
    let mut writer = VideoWriter::new(
        path.to_str().unwrap(),
        fourcc,
        10.0,
        Size::new(32, 24),
        true,
    )
    .unwrap();
    assert!(writer.is_opened().unwrap(), "OpenCV's MJPEG writer");
    for k in 0..4 {
        let v = 40.0 * (k + 1) as f64;
        let frame = Mat::new_rows_cols_with_default(24, 32, CV_8UC3, Scalar::all(v)).unwrap();
        writer.write(&frame).unwrap();
    }
    writer.release().unwrap();
    std::fs::write(dir.join("frames.csv"), "t,index\n0,0\n0.1,1\n0.3,3\n").unwrap();
    let manifest = std::fs::read_to_string(dir.join("dataset.json")).unwrap();
    std::fs::write(
        dir.join("dataset.json"),
        manifest.replacen('{', r#"{"video": "flight.avi", "#, 1),
    )
    .unwrap();
    let d = Dataset::load(&dir, TICK).unwrap();
    let mut reader = d.reader().unwrap();
    let mut buf = vec![0u8; d.pixels()];
    // In order, then with a skip (frame 2 is not listed): the index decides.
    for (i, want) in [(0, 40.0), (1, 80.0), (2, 160.0)] {
        reader.read(i, &mut buf).unwrap();
        let mean = buf.iter().map(|&p| p as f64).sum::<f64>() / buf.len() as f64;
        // MJPEG is lossy: a uniform frame comes back within a few gray levels.
        assert!(
            (mean - want).abs() < 4.0,
            "frame {i}: mean {mean}, wrote {want}"
        );
    }
    // A `t,index` list without a video in dataset.json is refused.
    std::fs::write(dir.join("dataset.json"), manifest).unwrap();
    assert!(matches!(load_err(&dir), DatasetError::Manifest { .. }));
}

#[test]
fn truth_in_wgs84_is_brought_into_the_local_frame() {
    use lodestar_world::generate::{generate_world, WorldSpec};
    let dir = good("wgs84");
    let spec = WorldSpec {
        extent: (0.0, 0.0, 200.0, 200.0),
        pixel: 10.0,
        ..WorldSpec::default()
    };
    let world = generate_world(&spec, &|_, _| {}).unwrap();
    std::fs::remove_dir_all(dir.join("world")).unwrap();
    world.save(&dir.join("world")).unwrap();
    let geo = world.geo_frame().unwrap();
    let local = [
        [10.0, 20.0, 500.0],
        [15.0, 21.0, 501.0],
        [20.0, 22.0, 502.0],
    ];
    let mut text = String::from("t,lat,lon,alt\n");
    for (k, p) in local.iter().enumerate() {
        let (lat, lon, alt) = geo.to_wgs84(p[0], p[1], p[2]).unwrap();
        text += &format!("{},{lat},{lon},{alt}\n", k as f64 * TICK);
    }
    std::fs::write(dir.join("truth.csv"), text).unwrap();
    let d = Dataset::load(&dir, TICK).unwrap();
    let truth = d.truth.unwrap();
    for (k, p) in local.iter().enumerate() {
        let got = truth.at(k as f64 * TICK).unwrap();
        for i in 0..3 {
            // A millimetre: PROJ's UTM round trip is good to micrometres.
            assert!((got[i] - p[i]).abs() < 1e-3, "row {k}: {got:?} vs {p:?}");
        }
    }
}

#[test]
fn colour_jpeg_and_tiff_frames_are_read_as_gray() {
    use opencv::core::CV_8UC3;
    let dir = good("formats");
    // BGR (30, 60, 90): gray 0.114*30 + 0.587*60 + 0.299*90 = 65.5.
    let colour =
        Mat::new_rows_cols_with_default(24, 32, CV_8UC3, Scalar::new(30.0, 60.0, 90.0, 0.0))
            .unwrap();
    for name in ["frames/1.jpg", "frames/2.tif"] {
        imgcodecs::imwrite(dir.join(name).to_str().unwrap(), &colour, &Vector::new()).unwrap();
    }
    std::fs::write(
        dir.join("frames.csv"),
        "t,file\n0,frames/0.png\n0.1,frames/1.jpg\n0.2,frames/2.tif\n",
    )
    .unwrap();
    let d = Dataset::load(&dir, TICK).unwrap();
    let mut reader = d.reader().unwrap();
    let mut buf = vec![0u8; d.pixels()];
    for i in [1, 2] {
        reader.read(i, &mut buf).unwrap();
        let mean = buf.iter().map(|&p| p as f64).sum::<f64>() / buf.len() as f64;
        // JPEG is lossy and rounds its colour conversion: within 3 levels.
        assert!((mean - 65.5).abs() < 3.0, "frame {i}: mean gray {mean}");
    }
}
