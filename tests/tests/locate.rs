//! `lodestar locate`, run for real on photos rendered from known poses: over
//! the default world (with a position prior and without), over the
//! Sentinel-2 world in `data/sentinel2-brandenburg/`, and every bad input
//! ending in a named error and exit status 1.
//!
//! Photos are rendered by `FrameRenderer` over the camera-side orthophoto
//! (another sun, season and sensor than the template the map was built
//! from), written as PNG, with a pinhole `camera.yaml` written by OpenCV.

use std::path::{Path, PathBuf};

use lodestar_calibration::CameraCalibration;
use lodestar_geometry::{CameraPose, PinholeCamera};
use lodestar_montecarlo::Scenario;
use lodestar_render::FrameRenderer;
use lodestar_synthetic::{normal3, rng_for};
use lodestar_tests::flight::default_world;
use lodestar_tests::{lodestar, lodestar_ok};
use lodestar_world::geo::GeoFrame;
use lodestar_world::{read_geotiff, World};
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::Rng;
use serde_json::Value;

const CAMERA: PinholeCamera = PinholeCamera {
    fx: 554.0,
    fy: 554.0,
    cx: 320.0,
    cy: 240.0,
};
const SIZE: (usize, usize) = (640, 480);

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lodestar-locate-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes an 8-bit gray frame as PNG with OpenCV.
fn write_png(path: &Path, frame: &[u8], size: (usize, usize)) {
    let mat =
        opencv::core::Mat::new_rows_cols_with_data(size.1 as i32, size.0 as i32, frame).unwrap();
    assert!(
        opencv::imgcodecs::imwrite(path.to_str().unwrap(), &mat, &opencv::core::Vector::new())
            .unwrap()
    );
}

fn camera_yaml(dir: &Path) -> PathBuf {
    let path = dir.join("camera.yaml");
    CameraCalibration::pinhole(SIZE.0 as u32, SIZE.1 as u32, CAMERA)
        .write(&path)
        .unwrap();
    path
}

/// The JSON of a successful `lodestar locate`.
fn locate(map: &Path, camera: &Path, image: &Path, extra: &[&str]) -> Value {
    let mut args = vec![
        "locate",
        "--map",
        map.to_str().unwrap(),
        "--camera",
        camera.to_str().unwrap(),
        image.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let out = lodestar_ok(&args);
    serde_json::from_slice(&out.stdout).expect("locate prints one JSON object")
}

fn matrix(v: &Value) -> Matrix3<f64> {
    let m = v.as_array().expect("3 rows");
    Matrix3::from_fn(|r, c| m[r][c].as_f64().expect("number"))
}

fn vector(v: &Value) -> Vector3<f64> {
    let a = v.as_array().expect("3 numbers");
    Vector3::new(
        a[0].as_f64().unwrap(),
        a[1].as_f64().unwrap(),
        a[2].as_f64().unwrap(),
    )
}

/// Errors of one located photo against its truth.
struct Checked {
    centre_m: f64,
    angle_deg: f64,
    /// Centre error over the reported sigma, per axis, squared and summed.
    nees: f64,
    /// Largest standard deviation of the reported covariance, m.
    sigma_max_m: f64,
    inliers: u64,
}

/// Checks what every answer must be, whatever the accuracy: `R` a rotation,
/// the covariance symmetric positive definite, lat/lon/alt the centre
/// through the world's GeoFrame; returns the errors against `truth`.
fn check(answer: &Value, truth: &CameraPose, geo: &GeoFrame) -> Checked {
    let a = matrix(&answer["R"]);
    let b = vector(&answer["b"]);
    // A rotation to rounding: orthogonal with determinant 1.
    assert!((a * a.transpose() - Matrix3::identity()).amax() < 1e-9);
    assert!((a.determinant() - 1.0).abs() < 1e-9);
    let c = matrix(&answer["covariance"]);
    // Symmetric to rounding and positive definite: a covariance a filter can take.
    assert!((c - c.transpose()).amax() <= 1e-9 * c.amax());
    assert!(c.symmetric_eigenvalues().min() > 0.0, "{c}");
    let (lat, lon, alt) = geo.to_wgs84(b.x, b.y, b.z).unwrap();
    // The same PROJ transformation of the same numbers: equal to 1e-12 degree (0.1 µm).
    assert!((answer["lat"].as_f64().unwrap() - lat).abs() < 1e-12);
    assert!((answer["lon"].as_f64().unwrap() - lon).abs() < 1e-12);
    assert!((answer["alt"].as_f64().unwrap() - alt).abs() < 1e-9);
    // And back to local metres: the reported WGS 84 position is the centre (1 mm).
    let (x, y, _) = geo
        .from_wgs84(
            answer["lat"].as_f64().unwrap(),
            answer["lon"].as_f64().unwrap(),
            0.0,
        )
        .unwrap();
    assert!((x - b.x).abs() < 1e-3 && (y - b.y).abs() < 1e-3);
    assert!(answer["inliers"].as_u64().unwrap() <= answer["matches"].as_u64().unwrap());
    assert!(answer["time_us"].as_u64().unwrap() > 0);
    let fix = CameraPose::new(a, b);
    let e = b - truth.centre;
    Checked {
        centre_m: fix.centre_distance_to(truth),
        angle_deg: fix.rotation_angle_to(truth).to_degrees(),
        nees: (0..3).map(|i| e[i] * e[i] / c[(i, i)]).sum(),
        sigma_max_m: c.symmetric_eigenvalues().max().sqrt(),
        inliers: answer["inliers"].as_u64().unwrap(),
    }
}

/// Nadir poses 1000 m above the ground of the map's observation areas,
/// heading anywhere, tilted by up to a few degrees.
fn default_poses(world: &World, n: usize, name: &str) -> Vec<CameraPose> {
    let mut rng = rng_for(name);
    let areas = Scenario::default().areas;
    (0..n)
        .map(|k| {
            let a = &areas[k % areas.len()];
            let x = rng.random_range(a.x.0..a.x.1);
            let y = rng.random_range(a.y.0..a.y.1);
            let ground = world.height(x, y).unwrap();
            let nadir = CameraPose::looking_down(
                Vector3::new(x, y, ground + 1000.0),
                rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
            );
            let tilt = Rotation3::new(normal3(&mut rng) * 2f64.to_radians()).into_inner();
            CameraPose::new(tilt * nadir.rotation, nadir.centre)
        })
        .collect()
}

/// What a located photo of the default world must satisfy.
///
/// - Error within 4 of the reported sigmas (largest axis) plus 3 m: the
///   least-squares covariance is optimistic (1.4-1.6x in sigma on
///   average in flight, the README's "The noise model", and more in a
///   frame's worst axis: keypoint shifts are correlated across a frame),
///   and 3 m is the
///   template's 2 m pixel with the landmarks' height interpolation.
/// - With at least 50 inliers (well-textured ground), centre within 15 m
///   and attitude within 1 degree, as `shared/mapdb/tests/frame_to_pose.rs`
///   derives for the same world, detector and altitude: camera-side
///   keypoints against the template's differ by about 1.3 px RMS,
///   correlated across a frame, which over a 1000 m range gives errors of 2
///   to 2.5 times the 3-5 m least-squares sigma; 15 m is 3 times the
///   largest sigma, 1 degree is 15 m over the range.
fn assert_default_accuracy(k: usize, c: &Checked) {
    assert!(
        c.centre_m <= 4.0 * c.sigma_max_m + 3.0,
        "frame {k}: error {:.1} m beyond 4 reported sigmas ({:.1} m)",
        c.centre_m,
        c.sigma_max_m
    );
    if c.inliers >= 50 {
        assert!(
            c.centre_m < 15.0 && c.angle_deg < 1.0,
            "frame {k}: {:.1} m, {:.2} deg with {} inliers",
            c.centre_m,
            c.angle_deg,
            c.inliers
        );
    }
}

/// Photos of the default world located with a position prior 30 m off
/// per axis (sigma 50 m), heading unknown, tilt up to a few degrees: at
/// least 11 of 12 located (11 measured: the twelfth, over weak texture, is
/// refused), each within [`assert_default_accuracy`], median error under
/// 10 m (7.7 m measured).
#[test]
fn default_world_photos_with_a_prior() {
    let (world_dir, map) = default_world();
    let world = World::load(&world_dir).unwrap();
    let geo = world.geo_frame().unwrap();
    let dir = scratch("prior");
    let camera = camera_yaml(&dir);
    let renderer = FrameRenderer::new(&world, CAMERA, SIZE.0, SIZE.1);
    let mut rng = rng_for("locate_prior_offsets");
    let mut frame = vec![0u8; SIZE.0 * SIZE.1];
    let poses = default_poses(&world, 12, "locate_prior");
    let (mut errors, mut nees, mut times) = (Vec::new(), 0.0, Vec::new());
    for (k, truth) in poses.iter().enumerate() {
        renderer.render(truth, &mut frame).unwrap();
        let image = dir.join(format!("frame{k}.png"));
        write_png(&image, &frame, SIZE);
        let p = truth.centre + normal3(&mut rng) * 30.0;
        let prior = format!("{},{},{},50", p.x, p.y, p.z);
        let out = lodestar(&[
            "locate",
            "--map",
            map.to_str().unwrap(),
            "--camera",
            camera.to_str().unwrap(),
            image.to_str().unwrap(),
            "--prior",
            &prior,
        ]);
        if !out.status.success() {
            println!("frame {k}: {}", String::from_utf8_lossy(&out.stderr));
            continue;
        }
        let answer: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(answer["mode"], "prior");
        let c = check(&answer, truth, &geo);
        println!(
            "frame {k}: error {:.1} m (sigma {:.1} m), {:.2} deg, {} inliers of {} matches, {} us",
            c.centre_m,
            c.sigma_max_m,
            c.angle_deg,
            answer["inliers"],
            answer["matches"],
            answer["time_us"]
        );
        assert_default_accuracy(k, &c);
        errors.push(c.centre_m);
        nees += c.nees;
        times.push(answer["time_us"].as_u64().unwrap());
    }
    errors.sort_by(f64::total_cmp);
    times.sort();
    let median = errors[errors.len() / 2];
    println!(
        "with a prior: {} of {} located, median error {median:.1} m, worst {:.1} m; mean NEES/3 {:.1}; median time {} us",
        errors.len(),
        poses.len(),
        errors.last().unwrap(),
        nees / (3.0 * errors.len() as f64),
        times[times.len() / 2]
    );
    assert!(
        errors.len() >= 11,
        "{} of {} located",
        errors.len(),
        poses.len()
    );
    assert!(median < 10.0, "median error {median:.1} m");
}

/// Photos of the default world located without a prior, by the whole-map
/// search, with `--altitude-agl` and without it (the 1000 m assumed): at
/// least 3 of 4 located (4 measured; 7 of 8 over a longer run), each within
/// [`assert_default_accuracy`] (the final pose comes from the same guided
/// passes as with a prior).
#[test]
fn default_world_photos_without_a_prior() {
    let (world_dir, map) = default_world();
    let world = World::load(&world_dir).unwrap();
    let geo = world.geo_frame().unwrap();
    let dir = scratch("search");
    let camera = camera_yaml(&dir);
    let renderer = FrameRenderer::new(&world, CAMERA, SIZE.0, SIZE.1);
    let mut frame = vec![0u8; SIZE.0 * SIZE.1];
    let mut located = 0;
    for (k, truth) in default_poses(&world, 4, "locate_search").iter().enumerate() {
        renderer.render(truth, &mut frame).unwrap();
        let image = dir.join(format!("frame{k}.png"));
        write_png(&image, &frame, SIZE);
        let mut args = vec![
            "locate",
            "--map",
            map.to_str().unwrap(),
            "--camera",
            camera.to_str().unwrap(),
            image.to_str().unwrap(),
        ];
        if k % 2 == 0 {
            args.extend_from_slice(&["--altitude-agl", "1000"]);
        }
        let out = lodestar(&args);
        if !out.status.success() {
            println!("frame {k}: {}", String::from_utf8_lossy(&out.stderr));
            continue;
        }
        let answer: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(answer["mode"], "search");
        let c = check(&answer, truth, &geo);
        println!(
            "frame {k}: error {:.1} m (sigma {:.1} m), {:.2} deg, {} inliers, {} peaks, {} us",
            c.centre_m,
            c.sigma_max_m,
            c.angle_deg,
            answer["inliers"],
            answer["peaks_tried"],
            answer["time_us"]
        );
        assert_default_accuracy(k, &c);
        located += 1;
    }
    assert!(located >= 3, "{located} of 4 located");
}

/// `frame` (pinhole `CAMERA`) as the lens of `calibration` would have seen
/// it: each distorted pixel takes the pinhole pixel OpenCV's
/// `undistortPoints` maps it to (bilinear).
fn distort(frame: &[u8], calibration: &CameraCalibration) -> Vec<u8> {
    use opencv::core::{Mat, Point2f, Vector};
    let (w, h) = SIZE;
    let pixels: Vector<Point2f> = (0..h)
        .flat_map(|v| (0..w).map(move |u| Point2f::new(u as f32, v as f32)))
        .collect();
    let mut pinhole: Vector<Point2f> = Vector::new();
    let k = calibration.camera_matrix().unwrap();
    let d = Mat::from_slice(&calibration.distortion).unwrap();
    opencv::calib3d::undistort_points(&pixels, &mut pinhole, &k, &d, &Mat::default(), &k).unwrap();
    let xs: Vec<f32> = pinhole.iter().map(|p| p.x).collect();
    let ys: Vec<f32> = pinhole.iter().map(|p| p.y).collect();
    let map_x = Mat::new_rows_cols_with_data(h as i32, w as i32, &xs).unwrap();
    let map_y = Mat::new_rows_cols_with_data(h as i32, w as i32, &ys).unwrap();
    let src = Mat::new_rows_cols_with_data(h as i32, w as i32, frame).unwrap();
    let mut out = Mat::default();
    opencv::imgproc::remap(
        &src,
        &mut out,
        &map_x,
        &map_y,
        opencv::imgproc::INTER_LINEAR,
        opencv::core::BORDER_CONSTANT,
        opencv::core::Scalar::all(0.0),
    )
    .unwrap();
    opencv::prelude::MatTraitConstManual::data_bytes(&out)
        .unwrap()
        .to_vec()
}

/// A photo through a lens with barrel distortion (k1 = -0.2, k2 = 0.05:
/// 40 px at the corners), located with that `camera.yaml`: undistorted
/// first, it is located within the tolerances of a pinhole photo (15 m,
/// 1 degree: the frame is a well-textured one, over 100 inliers as a
/// pinhole photo) and with at least 80% of the pinhole photo's inliers
/// (measured: 3.9 m, 0.12 degree, 124 inliers against the pinhole photo's
/// 6.5 m, 136). The same photo taken for a pinhole one is refused or
/// located more than 15 m off (measured: 34.4 m, the inner image's inliers
/// pulling the pose), so the test sees the undistortion.
#[test]
fn distorted_photo_is_undistorted_first() {
    let (world_dir, map) = default_world();
    let world = World::load(&world_dir).unwrap();
    let geo = world.geo_frame().unwrap();
    let dir = scratch("distorted");
    let renderer = FrameRenderer::new(&world, CAMERA, SIZE.0, SIZE.1);
    let mut frame = vec![0u8; SIZE.0 * SIZE.1];
    // Photo 2 of the prior test: well textured.
    let truth = default_poses(&world, 12, "locate_prior")[2];
    renderer.render(&truth, &mut frame).unwrap();
    let lens = CameraCalibration {
        distortion: [-0.2, 0.05, 0.0, 0.0, 0.0],
        ..CameraCalibration::pinhole(SIZE.0 as u32, SIZE.1 as u32, CAMERA)
    };
    let (pinhole_png, distorted_png) = (dir.join("pinhole.png"), dir.join("distorted.png"));
    write_png(&pinhole_png, &frame, SIZE);
    write_png(&distorted_png, &distort(&frame, &lens), SIZE);
    let (pinhole_yaml, lens_yaml) = (camera_yaml(&dir), dir.join("lens.yaml"));
    lens.write(&lens_yaml).unwrap();
    let prior = format!(
        "{},{},{},50",
        truth.centre.x + 20.0,
        truth.centre.y - 20.0,
        truth.centre.z + 10.0
    );
    let reference = locate(&map, &pinhole_yaml, &pinhole_png, &["--prior", &prior]);
    let through_lens = locate(&map, &lens_yaml, &distorted_png, &["--prior", &prior]);
    let (r, l) = (
        check(&reference, &truth, &geo),
        check(&through_lens, &truth, &geo),
    );
    println!(
        "pinhole: {:.1} m, {:.2} deg, {} inliers; through the lens: {:.1} m, {:.2} deg, {} inliers",
        r.centre_m, r.angle_deg, r.inliers, l.centre_m, l.angle_deg, l.inliers
    );
    assert!(
        r.inliers > 100,
        "the reference photo is a well-textured one"
    );
    assert!(l.centre_m < 15.0 && l.angle_deg < 1.0);
    assert!(l.inliers as f64 >= 0.8 * r.inliers as f64);
    let naive = lodestar(&[
        "locate",
        "--map",
        map.to_str().unwrap(),
        "--camera",
        pinhole_yaml.to_str().unwrap(),
        distorted_png.to_str().unwrap(),
        "--prior",
        &prior,
    ]);
    if naive.status.success() {
        let answer: Value = serde_json::from_slice(&naive.stdout).unwrap();
        let n = check(&answer, &truth, &geo);
        println!(
            "the distorted photo taken for a pinhole one: {:.1} m, {:.2} deg, {} inliers, rms {} px",
            n.centre_m, n.angle_deg, n.inliers, answer["rms_px"]
        );
        assert!(
            n.centre_m > 15.0,
            "{:.1} m without undistortion",
            n.centre_m
        );
    }
}

/// The same well-textured photo as a colour JPEG (quality 95) and as a gray
/// TIFF: both read (OpenCV converts colour to gray) and located within the
/// tolerances of a well-textured photo (15 m, 1 degree, over 50 inliers;
/// measured 11.0 and 10.8 m, 136 and 145 inliers: JPEG's 8x8 blocks move
/// ORB corners by a fraction of a pixel).
#[test]
fn colour_jpeg_and_tiff_photos() {
    use opencv::core::{Mat, Vector};
    let (world_dir, map) = default_world();
    let world = World::load(&world_dir).unwrap();
    let geo = world.geo_frame().unwrap();
    let dir = scratch("formats");
    let camera = camera_yaml(&dir);
    let renderer = FrameRenderer::new(&world, CAMERA, SIZE.0, SIZE.1);
    let mut frame = vec![0u8; SIZE.0 * SIZE.1];
    let truth = default_poses(&world, 12, "locate_prior")[2];
    renderer.render(&truth, &mut frame).unwrap();
    let gray = Mat::new_rows_cols_with_data(SIZE.1 as i32, SIZE.0 as i32, &frame).unwrap();
    let mut colour = Mat::default();
    opencv::imgproc::cvt_color_def(&gray, &mut colour, opencv::imgproc::COLOR_GRAY2BGR).unwrap();
    let (jpeg, tiff) = (dir.join("photo.jpg"), dir.join("photo.tif"));
    let quality = Vector::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, 95]);
    assert!(opencv::imgcodecs::imwrite(jpeg.to_str().unwrap(), &colour, &quality).unwrap());
    assert!(opencv::imgcodecs::imwrite(tiff.to_str().unwrap(), &gray, &Vector::new()).unwrap());
    let prior = format!(
        "{},{},{},50",
        truth.centre.x - 25.0,
        truth.centre.y + 10.0,
        truth.centre.z - 15.0
    );
    for image in [&jpeg, &tiff] {
        let answer = locate(&map, &camera, image, &["--prior", &prior]);
        let c = check(&answer, &truth, &geo);
        println!(
            "{}: {:.1} m, {:.2} deg, {} inliers",
            image.display(),
            c.centre_m,
            c.angle_deg,
            c.inliers
        );
        assert!(c.centre_m < 15.0 && c.angle_deg < 1.0 && c.inliers > 50);
    }
}

/// The Sentinel-2 world of `data/sentinel2-brandenburg/` (map from
/// 2016-06-08, photos from 2016-05-29), 5000 m up over the cloud-free west
/// half, with a prior 100 m off (sigma 150 m) and without a prior.
///
/// Measured 17.5 to 22.3 m and at most 0.08 degree, with and without a prior.
/// Tolerance 60 m: the camera-side image is shifted about 20 m against the
/// map side (the data README: 6.5 m east, 19.5 m north), and at 5000 m,
/// 9 m per pixel, the SIFT fixes of `shared/mapdb/tests/sentinel2.rs` have
/// a median error of 23 m with tilt-position coupling (0.25 degree is 22 m);
/// 60 m is that shift plus about 1.7 times the median. Attitude within
/// 0.5 degree: 44 m over 5000 m.
#[test]
fn sentinel2_photos() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/sentinel2-brandenburg");
    let template = read_geotiff::<f32>(&data.join("ref_20160608.tif")).unwrap();
    let camera_side = read_geotiff::<f32>(&data.join("tgt_20160529.tif")).unwrap();
    let world = World::from_orthophotos(
        &template,
        &camera_side,
        50.0,
        "Sentinel-2 Brandenburg, 2016-06-08 map, 2016-05-29 camera",
    )
    .unwrap();
    let dir = scratch("sentinel2");
    let world_dir = dir.join("world");
    world.save(&world_dir).unwrap();
    let map = dir.join("map.ldmap");
    let (x0, y0, x1, y1) = world.local_extent();
    lodestar_ok(&[
        "map",
        "build",
        "--world",
        world_dir.to_str().unwrap(),
        "--out",
        map.to_str().unwrap(),
        "--detector",
        "sift",
        "--density",
        "200",
        "--area",
        &format!("{x0},{y0},{x1},{y1}"),
    ]);
    let geo = world.geo_frame().unwrap();
    let camera = camera_yaml(&dir);
    let renderer = FrameRenderer::new(&world, CAMERA, SIZE.0, SIZE.1);
    let mut frame = vec![0u8; SIZE.0 * SIZE.1];
    let mut rng = rng_for("locate_sentinel2");
    // Along the pass of shared/mapdb/tests/sentinel2.rs, clear of the clouds.
    for (k, (x, y)) in [(5000.0, 6000.0), (8000.0, 12000.0), (11000.0, 17000.0)]
        .iter()
        .enumerate()
    {
        let truth = CameraPose::looking_down(
            Vector3::new(*x, *y, 5050.0),
            rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
        );
        renderer.render(&truth, &mut frame).unwrap();
        let image = dir.join(format!("frame{k}.png"));
        write_png(&image, &frame, SIZE);
        let p = truth.centre + normal3(&mut rng) * 100.0;
        let prior = format!("{},{},{},150", p.x, p.y, p.z);
        for extra in [
            vec!["--prior", prior.as_str()],
            vec!["--altitude-agl", "5000"],
        ] {
            let answer = locate(&map, &camera, &image, &extra);
            let c = check(&answer, &truth, &geo);
            println!(
                "sentinel-2 frame {k} {}: error {:.1} m, {:.2} deg, {} inliers of {} matches, {} us",
                answer["mode"],
                c.centre_m,
                c.angle_deg,
                answer["inliers"],
                answer["matches"],
                answer["time_us"]
            );
            assert!(
                c.centre_m < 60.0 && c.angle_deg < 0.5,
                "frame {k} {extra:?}: {:.1} m, {:.2} deg",
                c.centre_m,
                c.angle_deg
            );
        }
    }
}

/// The stderr of a `lodestar locate` that must fail with exit status 1.
fn fails(args: &[&str]) -> String {
    let mut all = vec!["locate"];
    all.extend_from_slice(args);
    let out = lodestar(&all);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(1), "{all:?}: {stderr}");
    assert!(out.stdout.is_empty(), "{all:?} printed a result");
    stderr
}

#[test]
fn bad_inputs_are_named_and_exit_1() {
    let (world_dir, map) = default_world();
    let world = World::load(&world_dir).unwrap();
    let dir = scratch("bad");
    let camera = camera_yaml(&dir);
    let renderer = FrameRenderer::new(&world, CAMERA, SIZE.0, SIZE.1);
    let mut frame = vec![0u8; SIZE.0 * SIZE.1];
    let truth = default_poses(&world, 1, "locate_bad")[0];
    renderer.render(&truth, &mut frame).unwrap();
    let image = dir.join("frame.png");
    write_png(&image, &frame, SIZE);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (map_s, camera_s, image_s) = (s(&map), s(&camera), s(&image));

    // A missing map.
    let missing = dir.join("nope.ldmap");
    let e = fails(&["--map", &s(&missing), "--camera", &camera_s, &image_s]);
    assert!(
        e.contains("nope.ldmap") && e.contains("No such file"),
        "{e}"
    );

    // A corrupt map: one bit flipped in the middle.
    let mut bytes = std::fs::read(&map).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    let corrupt = dir.join("corrupt.ldmap");
    std::fs::write(&corrupt, &bytes).unwrap();
    let e = fails(&["--map", &s(&corrupt), "--camera", &camera_s, &image_s]);
    assert!(e.contains("corrupt.ldmap is corrupt"), "{e}");

    // A missing image and a file that is not an image.
    let e = fails(&[
        "--map",
        &map_s,
        "--camera",
        &camera_s,
        &s(&dir.join("none.png")),
    ]);
    assert!(e.contains("none.png") && e.contains("no such file"), "{e}");
    let junk = dir.join("junk.png");
    std::fs::write(&junk, b"not a PNG at all").unwrap();
    let e = fails(&["--map", &map_s, "--camera", &camera_s, &s(&junk)]);
    assert!(e.contains("junk.png") && e.contains("cannot decode"), "{e}");

    // A camera.yaml OpenCV cannot read, one that is missing, one without a field.
    let garbage = dir.join("garbage.yaml");
    std::fs::write(&garbage, "%YAML:1.0\n---\n: [ unclosed\n").unwrap();
    let e = fails(&["--map", &map_s, "--camera", &s(&garbage), &image_s]);
    assert!(
        e.contains("garbage.yaml") && e.contains("not OpenCV FileStorage"),
        "{e}"
    );
    let e = fails(&[
        "--map",
        &map_s,
        "--camera",
        &s(&dir.join("no.yaml")),
        &image_s,
    ]);
    assert!(e.contains("no.yaml does not exist"), "{e}");

    // A camera.yaml for another image size.
    let other = dir.join("other.yaml");
    CameraCalibration::pinhole(800, 600, CAMERA)
        .write(&other)
        .unwrap();
    let e = fails(&["--map", &map_s, "--camera", &s(&other), &image_s]);
    assert!(
        e.contains("640x480") && e.contains("800x600") && e.contains("other.yaml"),
        "{e}"
    );

    // A malformed prior, and a prior over ground the map does not cover.
    let e = fails(&[
        "--map", &map_s, "--camera", &camera_s, &image_s, "--prior", "1,2,3",
    ]);
    assert!(e.contains("--prior") && e.contains("got 3"), "{e}");
    let e = fails(&[
        "--map",
        &map_s,
        "--camera",
        &camera_s,
        &image_s,
        "--prior",
        "100000,100000,1000,50",
    ]);
    assert!(e.contains("no landmarks in the footprint"), "{e}");

    // A map of format 1 does not carry its world's CRS: named, and located
    // with --world. (Format 1 is format 2 without the georef block, 44
    // bytes and the CRS text after the 64-byte header, with its own CRC.)
    let v2 = std::fs::read(&map).unwrap();
    let crs_len = u32::from_le_bytes(v2[64 + 40..64 + 44].try_into().unwrap()) as usize;
    let mut v1 = v2[..64].to_vec();
    v1[8..12].copy_from_slice(&1u32.to_le_bytes());
    v1.extend_from_slice(&v2[64 + 44 + crs_len..v2.len() - 4]);
    let crc = crc32fast::hash(&v1);
    v1.extend_from_slice(&crc.to_le_bytes());
    let old = dir.join("old.ldmap");
    std::fs::write(&old, &v1).unwrap();
    let prior = format!(
        "{},{},{},50",
        truth.centre.x, truth.centre.y, truth.centre.z
    );
    let e = fails(&[
        "--map",
        &s(&old),
        "--camera",
        &camera_s,
        &image_s,
        "--prior",
        &prior,
    ]);
    assert!(
        e.contains("old.ldmap is of format version 1") && e.contains("--world"),
        "{e}"
    );
    let with_world = locate(
        &old,
        &camera,
        &image,
        &["--prior", &prior, "--world", &s(&world_dir)],
    );
    let c = check(&with_world, &truth, &world.geo_frame().unwrap());
    assert!(
        c.centre_m < 4.0 * c.sigma_max_m + 3.0,
        "{:.1} m",
        c.centre_m
    );

    // A photo of ground the map does not have: a prior there, 3 km from the
    // truth, is refused rather than answered with a wrong place.
    let far = truth.centre + Vector3::new(0.0, 3000.0, 0.0);
    let e = fails(&[
        "--map",
        &map_s,
        "--camera",
        &camera_s,
        &image_s,
        "--prior",
        &format!("{},{},{},50", far.x, far.y, far.z),
    ]);
    assert!(e.contains("cannot locate") && e.contains("no fix"), "{e}");
}
