//! Renderer geometry: a world point is rendered at the pixel it projects to,
//! and points hidden behind terrain are not visible.

use lodestar_geometry::{CameraPose, PinholeCamera};
use lodestar_render::FrameRenderer;
use lodestar_world::{GeoTransform, Raster, World, WorldManifest};
use nalgebra::{Rotation3, Vector2, Vector3};

/// A world from functions of local `(x, y)` over `[-half, half]²` at `pixel` m.
fn world(
    half: f64,
    pixel: f64,
    height: impl Fn(f64, f64) -> f64,
    camera: impl Fn(f64, f64) -> u8,
) -> World {
    let n = (2.0 * half / pixel) as usize;
    let geo = GeoTransform {
        origin_e: -half,
        origin_n: half,
        pixel,
    };
    let centre = |c: usize, r: usize| {
        (
            -half + (c as f64 + 0.5) * pixel,
            half - (r as f64 + 0.5) * pixel,
        )
    };
    let mut dem = Vec::with_capacity(n * n);
    let mut cam = Vec::with_capacity(n * n);
    for r in 0..n {
        for c in 0..n {
            let (x, y) = centre(c, r);
            dem.push(height(x, y) as f32);
            cam.push(camera(x, y));
        }
    }
    let raster = |data| Raster {
        width: n,
        height: n,
        data,
        geo,
        crs_wkt: "LOCAL_CS[\"test\"]".into(),
    };
    World {
        manifest: WorldManifest {
            version: 1,
            crs: String::new(),
            local_origin: [0.0, 0.0],
            dem: String::new(),
            template: String::new(),
            camera: String::new(),
            seed: None,
            description: "test".into(),
        },
        dem: Raster {
            width: n,
            height: n,
            data: dem,
            geo,
            crs_wkt: "LOCAL_CS[\"test\"]".into(),
        },
        template: raster(cam.clone()),
        camera: raster(cam),
    }
}

fn camera() -> PinholeCamera {
    PinholeCamera::new(554.0, 554.0, 320.0, 240.0)
}

#[test]
fn a_world_point_is_rendered_where_it_projects() {
    // Rolling terrain with a bright 6 m square centred on each of several points.
    let relief = |x: f64, y: f64| 150.0 + 60.0 * (x / 170.0).sin() * (y / 230.0).cos();
    let spots = [
        (-180.0, 120.0),
        (37.0, -41.0),
        (211.0, 95.0),
        (-90.0, -160.0),
        (150.0, -130.0),
    ];
    let w = world(1000.0, 2.0, relief, |x, y| {
        if spots
            .iter()
            .any(|&(sx, sy)| (x - sx).abs() < 3.0 && (y - sy).abs() < 3.0)
        {
            250
        } else {
            20
        }
    });
    let r = FrameRenderer::new(&w, camera(), 640, 480);
    let nadir = CameraPose::looking_down(Vector3::new(10.0, -5.0, 1000.0), 0.4);
    let pose = CameraPose::new(
        Rotation3::new(Vector3::new(0.05, -0.08, 0.0)).into_inner() * nadir.rotation,
        nadir.centre,
    );
    let mut frame = vec![0u8; 640 * 480];
    let stats = r.render(&pose, &mut frame).unwrap();
    // The frame's footprint (about 1.2 x 0.9 km) lies inside the 2 km world.
    assert_eq!(stats.misses, 0);
    for (sx, sy) in spots {
        let p = Vector3::new(sx, sy, relief(sx, sy));
        let c = camera().project(&pose, &p).unwrap();
        // Brightness centroid above the background, in a window around c.
        let (mut m, mut mx, mut my) = (0.0, 0.0, 0.0);
        for row in (c.y as i64 - 8).max(0)..(c.y as i64 + 9).min(480) {
            for col in (c.x as i64 - 8).max(0)..(c.x as i64 + 9).min(640) {
                let v = frame[row as usize * 640 + col as usize] as f64 - 20.0;
                if v > 0.0 {
                    m += v;
                    mx += v * col as f64;
                    my += v * row as f64;
                }
            }
        }
        assert!(m > 0.0, "spot at ({sx}, {sy}) not rendered");
        let centroid = Vector2::new(mx / m, my / m);
        let err = (centroid - c).norm();
        // Half a pixel: the spot is drawn on its own pixel, not a neighbour.
        // Measured at most 0.015 px on these five spots.
        assert!(
            err < 0.5,
            "spot ({sx}, {sy}) projects to {c:?} but renders at {centroid:?}: {err:.2} px"
        );
        // The ray through that pixel meets the terrain at the point itself.
        // The renderer's surface is the bilinear one through the f32 posts,
        // the point is on the analytic relief: bilinear bound
        // p²/8 (|h_xx| + |h_yy|) = 4/8 (60/170² + 60/230²) = 1.6 mm (measured
        // 1.3 mm); 5 cm leaves 30x and is still 2.5% of a post.
        let hit = r.cast(&pose, &c).0.unwrap();
        assert!((hit - p).norm() < 0.05, "cast hit {hit:?}, point {p:?}");
    }
}

/// Flat ground at 0 with a 300 m wall at 100 < x < 130.
fn wall(x: f64, _y: f64) -> f64 {
    if (100.0..130.0).contains(&x) {
        300.0
    } else {
        0.0
    }
}

/// Camera 500 m up over x = -150, looking obliquely at (75, 0, 0) across the wall.
fn wall_view() -> CameraPose {
    let centre = Vector3::new(-150.0, 0.0, 500.0);
    let z_c = (Vector3::new(75.0, 0.0, 0.0) - centre).normalize();
    let x_c = Vector3::y().cross(&z_c).normalize();
    let y_c = z_c.cross(&x_c);
    CameraPose::new(
        nalgebra::Matrix3::from_rows(&[x_c.transpose(), y_c.transpose(), z_c.transpose()]),
        centre,
    )
}

#[test]
fn points_behind_a_ridge_are_hidden() {
    // Texture 200 on the wall, 50 on the ground.
    let w = world(600.0, 2.0, wall, |x, _| {
        if (100.0..130.0).contains(&x) {
            200
        } else {
            50
        }
    });
    let r = FrameRenderer::new(&w, camera(), 640, 480);
    let pose = wall_view();
    let hidden = Vector3::new(200.0, 0.0, 0.0);
    let seen = Vector3::new(20.0, 0.0, 0.0);
    // The hidden point is inside the frame, so occlusion is what hides it.
    assert!(camera()
        .project(&pose, &hidden)
        .is_some_and(|c| c.x > 0.0 && c.x < 639.0 && c.y > 0.0 && c.y < 479.0));
    assert!(
        !r.is_visible(&pose, &hidden, 1.0),
        "the point behind the wall must be occluded"
    );
    assert!(r.is_visible(&pose, &seen, 1.0));
    let mut frame = vec![0u8; 640 * 480];
    r.render(&pose, &mut frame).unwrap();
    let c = camera().project(&pose, &hidden).unwrap();
    // The ray meets the wall's face, where the orthophoto blends wall (200)
    // into ground (50): anything but the ground's 50 behind it (measured 121;
    // 100 is a third of the way from 50 to 200).
    let v = frame[c.y.round() as usize * 640 + c.x.round() as usize];
    assert!(
        v > 100,
        "the wall is drawn where the hidden point would be, got {v}"
    );
    let c = camera().project(&pose, &seen).unwrap();
    assert_eq!(frame[c.y.round() as usize * 640 + c.x.round() as usize], 50);
}

#[test]
fn a_wrong_buffer_size_is_an_error() {
    let w = world(100.0, 2.0, |_, _| 0.0, |_, _| 0);
    let r = FrameRenderer::new(&w, camera(), 64, 48);
    let pose = CameraPose::looking_down(Vector3::new(0.0, 0.0, 50.0), 0.0);
    assert!(r.render(&pose, &mut vec![0u8; 64 * 47]).is_err());
    assert!(r.render(&pose, &mut vec![0u8; 64 * 48]).is_ok());
}

/// How a frame of the packet renderer compares with the scalar reference's.
/// Both march exactly to the same crossings (f32 lanes against f64), so
/// they may differ by rounding only: at most one gray level, except where a
/// ray grazes an edge and one of them rounds to the other side (at most 1 in
/// 10^4 pixels, and the hit counts within 10). Measured: every pixel within
/// one gray level and equal hit counts on all five views below.
fn compare(r: &FrameRenderer<'_>, pose: &CameraPose) -> (lodestar_render::RenderStats, f64, usize) {
    let (w, h) = r.size();
    let (mut fast, mut slow) = (vec![0u8; w * h], vec![0u8; w * h]);
    let stats = r.render(pose, &mut fast).unwrap();
    let reference = r.render_reference(pose, &mut slow).unwrap();
    let within = fast
        .iter()
        .zip(&slow)
        .filter(|(a, b)| a.abs_diff(**b) <= 1)
        .count();
    let hit_difference = stats.hits.abs_diff(reference.hits);
    (stats, within as f64 / (w * h) as f64, hit_difference)
}

#[test]
fn the_packet_renderer_matches_the_scalar_reference() {
    // Rolling relief under a texture that changes by up to 15 gray levels a
    // metre, so a hit misplaced by a few centimetres already shows.
    let relief = |x: f64, y: f64| 150.0 + 60.0 * (x / 170.0).sin() * (y / 230.0).cos();
    let texture = |x: f64, y: f64| (128.0 + 100.0 * (x / 7.0).sin() * (y / 5.0).cos()) as u8;
    let w = world(1000.0, 2.0, relief, texture);
    let r = FrameRenderer::new(&w, camera(), 640, 480).with_threads(2);
    let tilt = |pose: CameraPose, roll: f64, pitch: f64| {
        CameraPose::new(
            Rotation3::new(Vector3::new(roll, pitch, 0.0)).into_inner() * pose.rotation,
            pose.centre,
        )
    };
    let nadir = tilt(
        CameraPose::looking_down(Vector3::new(10.0, -5.0, 1000.0), 0.4),
        0.05,
        -0.08,
    );
    // 35 degrees off nadir, low: long rays over the hills.
    let oblique = tilt(
        CameraPose::looking_down(Vector3::new(-200.0, 100.0, 450.0), 2.0),
        0.6,
        0.1,
    );
    // Over the edge of the world: part of the frame sees nothing.
    let edge = CameraPose::looking_down(Vector3::new(880.0, 0.0, 700.0), 0.0);
    for (name, pose) in [("nadir", nadir), ("oblique", oblique), ("edge", edge)] {
        let (stats, within, hit_difference) = compare(&r, &pose);
        assert!(
            within >= 0.9999,
            "{name}: {:.4}% of pixels within one gray level",
            100.0 * within
        );
        assert!(
            hit_difference <= 10,
            "{name}: hits differ by {hit_difference}"
        );
        match name {
            "nadir" | "oblique" => assert_eq!(stats.scalar, 0, "{name}: packets take every ray"),
            // Measured on the edge view: 103,680 scalar rays, 97,795 misses
            // (a third of the frame is off the world).
            _ => assert!(
                stats.scalar > 0 && stats.scalar < 640 * 480 && stats.misses > 1000,
                "edge: tiles off the world go to the scalar march ({stats:?})"
            ),
        }
    }
    // Occlusion: the oblique view across the 300 m wall.
    let w = world(600.0, 2.0, wall, texture);
    let r = FrameRenderer::new(&w, camera(), 640, 480);
    let pose = wall_view();
    let (stats, within, hit_difference) = compare(&r, &pose);
    assert!(
        within >= 0.9999,
        "wall: {:.4}% within one gray level",
        100.0 * within
    );
    assert!(
        hit_difference <= 10,
        "wall: hits differ by {hit_difference}"
    );
    // Measured 94,504 scalar rays (31%).
    assert!(
        stats.scalar < 640 * 480 / 2,
        "wall: most rays in packets ({stats:?})"
    );
}

#[test]
fn odd_frame_sizes_and_thread_counts_render_like_the_reference() {
    // 101 x 37: a partial packet at the end of every row, a partial tile at
    // the bottom, and three threads over 16, 16 and 5 rows.
    let relief = |x: f64, y: f64| 40.0 * (x / 90.0).sin() + 25.0 * (y / 60.0).cos();
    let texture = |x: f64, y: f64| (128.0 + 100.0 * (x / 7.0).sin() * (y / 5.0).cos()) as u8;
    let w = world(400.0, 2.0, relief, texture);
    let camera = PinholeCamera::new(90.0, 90.0, 50.0, 18.0);
    let r = FrameRenderer::new(&w, camera, 101, 37).with_threads(3);
    let pose = CameraPose::looking_down(Vector3::new(5.0, 8.0, 300.0), 1.1);
    let (stats, within, hit_difference) = compare(&r, &pose);
    // From 300 m at f = 90 px the footprint is about 340 x 120 m, inside the
    // 800 m world: every ray hits.
    assert_eq!(stats.hits, 101 * 37);
    assert_eq!(stats.scalar, 0, "packets take every ray");
    assert!(within >= 0.9999 && hit_difference == 0, "{within}");
    // The same frame on one thread.
    let one = FrameRenderer::new(&w, camera, 101, 37);
    let (mut a, mut b) = (vec![0u8; 101 * 37], vec![0u8; 101 * 37]);
    r.render(&pose, &mut a).unwrap();
    one.render(&pose, &mut b).unwrap();
    assert_eq!(a, b, "a frame does not depend on the thread count");
}
