//! `lodestar world import --dem`: a height model in EPSG:4326 under
//! orthophotos in UTM 33N, through the real binary. A small no-data hole is
//! filled and said on stderr, `world.json` carries the CRS beside the local
//! origin, and bad models and bad flags exit 1 with a message naming them.

use std::path::{Path, PathBuf};

use gdal::raster::Buffer;
use gdal::spatial_ref::SpatialRef;
use gdal::DriverManager;
use lodestar_tests::lodestar;

const STEP: f64 = 1.0 / 3600.0;

fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lodestar-world-dem-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A single-band float GeoTIFF.
fn write(
    path: &Path,
    (w, h): (usize, usize),
    gt: [f64; 6],
    epsg: Option<u32>,
    data: Vec<f32>,
    nodata: Option<f64>,
) {
    let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = driver
        .create_with_band_type::<f32, _>(path, w, h, 1)
        .unwrap();
    ds.set_geo_transform(&gt).unwrap();
    if let Some(code) = epsg {
        ds.set_projection(&SpatialRef::from_epsg(code).unwrap().to_wkt().unwrap())
            .unwrap();
    }
    let mut band = ds.rasterband(1).unwrap();
    band.set_no_data_value(nodata).unwrap();
    band.write((0, 0), (w, h), &mut Buffer::new((w, h), data))
        .unwrap();
}

#[test]
fn imports_a_height_model_and_refuses_bad_ones() {
    let dir = scratch();
    // Orthophotos: 200 x 150 px at 10 m, UTM 33N, near 52.87 N 12.58 E.
    let ortho = dir.join("ortho.tif");
    let (w, h) = (200, 150);
    let texture = (0..w * h).map(|k| 300.0 + (k % 97) as f32 * 5.0).collect();
    write(
        &ortho,
        (w, h),
        [335_440.0, 10.0, 0.0, 5_862_000.0, 0.0, -10.0],
        Some(32633),
        texture,
        None,
    );
    // A 1" model, 300 x 200 posts (5.6 x 6.2 km) centred on them, a
    // sloping plane with one 2 x 2 hole in the middle of the area.
    let mut utm = SpatialRef::from_epsg(32633).unwrap();
    let mut wgs = SpatialRef::from_epsg(4326).unwrap();
    for s in [&mut utm, &mut wgs] {
        s.set_axis_mapping_strategy(gdal::spatial_ref::AxisMappingStrategy::TraditionalGisOrder);
    }
    let t = gdal::spatial_ref::CoordTransform::new(&utm, &wgs).unwrap();
    let (mut lon_c, mut lat_c) = ([336_440.0], [5_861_250.0]);
    t.transform_coords(&mut lon_c, &mut lat_c, &mut []).unwrap();
    let (dw, dh) = (300, 200);
    let (lon0, lat1) = (lon_c[0] - 150.5 * STEP, lat_c[0] + 100.5 * STEP);
    let height = |c: usize, r: usize| 40.0 + 0.1 * c as f32 - 0.05 * r as f32;
    let data = |hole: bool| -> Vec<f32> {
        (0..dw * dh)
            .map(|k| {
                let (c, r) = (k % dw, k / dw);
                if hole && (150..152).contains(&c) && (100..102).contains(&r) {
                    -9999.0
                } else {
                    height(c, r)
                }
            })
            .collect()
    };
    let gt = [lon0, STEP, 0.0, lat1, 0.0, -STEP];
    let dem = dir.join("dem.tif");
    write(&dem, (dw, dh), gt, Some(4326), data(true), Some(-9999.0));
    let out = dir.join("world");
    let run = lodestar(&[
        "world",
        "import",
        "--template",
        ortho.to_str().unwrap(),
        "--camera",
        ortho.to_str().unwrap(),
        "--dem",
        dem.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    println!("{stderr}");
    assert!(
        stderr.contains("filled a no-data hole of 4 posts"),
        "{stderr}"
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("world.json")).unwrap()).unwrap();
    assert_eq!(manifest["crs"], "EPSG:32633");
    assert_eq!(manifest["local_origin"][0], 335_440.0);
    assert_eq!(manifest["local_origin"][1], 5_860_500.0);
    // Bilinear interpolation reproduces a plane exactly, and so does the
    // hole's fill (linear along its row and column): every post must hold
    // the plane's height at its ground point.
    let ds = gdal::Dataset::open(out.join("dem.tif")).unwrap();
    let pgt = ds.geo_transform().unwrap();
    let band = ds.rasterband(1).unwrap();
    let (pw, ph) = band.size();
    let posts = band.read_band_as::<f32>().unwrap().into_shape_and_vec().1;
    let mut worst = 0f64;
    for j in (0..ph - 1).step_by(7) {
        for i in (0..pw - 1).step_by(7) {
            let (mut e, mut n) = (
                [pgt[0] + (i as f64 + 0.5) * pgt[1]],
                [pgt[3] + (j as f64 + 0.5) * pgt[5]],
            );
            t.transform_coords(&mut e, &mut n, &mut []).unwrap();
            // Continuous source column and row of pixel centres.
            let (c, r) = ((e[0] - lon0) / STEP - 0.5, (lat1 - n[0]) / STEP - 0.5);
            let plane = 40.0 + 0.1 * c - 0.05 * r;
            worst = worst.max((posts[j * pw + i] as f64 - plane).abs());
        }
    }
    // f32 heights of ~50 m: a few micrometres; 1 mm leaves room for PROJ.
    assert!(worst < 1e-3, "posts off the plane by {worst} m");

    // No CRS.
    let bare = dir.join("bare.tif");
    write(&bare, (dw, dh), gt, None, data(false), None);
    let run = lodestar(&[
        "world",
        "import",
        "--template",
        ortho.to_str().unwrap(),
        "--camera",
        ortho.to_str().unwrap(),
        "--dem",
        bare.to_str().unwrap(),
        "--out",
        dir.join("w2").to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("bare.tif has no coordinate reference system"),
        "{stderr}"
    );

    // Both terrains at once, and neither.
    let w3 = dir.join("w3");
    for extra in [
        &["--dem", dem.to_str().unwrap(), "--flat-height", "50"][..],
        &[][..],
    ] {
        let mut args = vec![
            "world",
            "import",
            "--template",
            ortho.to_str().unwrap(),
            "--camera",
            ortho.to_str().unwrap(),
            "--out",
            w3.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let run = lodestar(&args);
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(!run.status.success(), "{args:?} succeeded");
        assert!(
            stderr.contains("--dem") || stderr.contains("--flat-height"),
            "{stderr}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
