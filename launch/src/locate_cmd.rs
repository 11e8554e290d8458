//! `lodestar locate`: the real-data contract of docs/design.md.
//!
//! `lodestar locate --map M --camera camera.yaml IMAGE [--prior x,y,z,sigma_m]
//! [--altitude-agl H]` prints one JSON object `{"R", "b", "lat", "lon", "alt",
//! "covariance", "inliers", "matches", "time_us"}` (`R` the paper's `A`,
//! row-major; `b` and `covariance` local metres; WGS 84 through the map's
//! CRS) and exits 1 with a message when it cannot locate the image. Extra
//! fields: `mode`, `features`, `rms_px`, `off_nadir_deg`, `detection_scale`,
//! `peaks_tried`, `area`. The work is `lodestar_locate`'s.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use lodestar_calibration::CameraCalibration;
use lodestar_locate::{read_gray, LocateOptions, Locator, Mode, PositionPrior};
use lodestar_mapdb::{world_fingerprint, MapDatabase};
use lodestar_world::geo::GeoFrame;
use lodestar_world::World;
use nalgebra::Vector3;
use serde_json::json;

/// Flags of `lodestar locate`.
#[derive(Args)]
pub struct LocateArgs {
    /// The map file (`lodestar map build`).
    #[arg(long)]
    map: PathBuf,
    /// The camera's calibration, OpenCV FileStorage YAML.
    #[arg(long)]
    camera: PathBuf,
    /// The photo: PNG, JPEG or TIFF, 8-bit gray or colour.
    image: PathBuf,
    /// Camera centre `x,y,z,sigma` in local metres, sigma per axis.
    #[arg(long)]
    prior: Option<String>,
    /// Height of the camera above the ground, m (sets the detection scale
    /// and the vote grid; without a prior, 1000 m is assumed otherwise).
    #[arg(long)]
    altitude_agl: Option<f64>,
    /// The map's world folder: checked against the map, and the source of
    /// the CRS for a map file of format version 1.
    #[arg(long)]
    world: Option<PathBuf>,
    /// Largest angle of the optical axis from straight down, degrees.
    #[arg(long, default_value_t = LocateOptions::default().nadir_tolerance_deg)]
    nadir_tolerance: f64,
    /// Most features detected in the photo.
    #[arg(long, default_value_t = LocateOptions::default().max_features)]
    max_features: usize,
}

/// Parses `x,y,z,sigma`.
fn parse_prior(text: &str) -> Result<PositionPrior> {
    let values: Vec<f64> = text
        .split(',')
        .map(|f| f.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--prior '{text}': expected four numbers x,y,z,sigma"))?;
    let [x, y, z, sigma] = values[..] else {
        bail!(
            "--prior '{text}': expected four numbers x,y,z,sigma, got {}",
            values.len()
        );
    };
    if !values.iter().all(|v| v.is_finite()) || sigma <= 0.0 {
        bail!("--prior '{text}': all values must be finite and sigma positive");
    }
    Ok(PositionPrior {
        position: Vector3::new(x, y, z),
        sigma,
    })
}

/// Runs the command.
pub fn run(args: &LocateArgs) -> Result<()> {
    let prior = args.prior.as_deref().map(parse_prior).transpose()?;
    if let Some(h) = args.altitude_agl {
        if !(h.is_finite() && h > 0.0) {
            bail!("--altitude-agl {h}: must be a positive height in metres");
        }
    }
    if !(args.nadir_tolerance > 0.0 && args.nadir_tolerance < 80.0) {
        bail!(
            "--nadir-tolerance {}: must be between 0 and 80 degrees",
            args.nadir_tolerance
        );
    }
    let mut map = MapDatabase::load(&args.map, None)?;
    if let Some(dir) = &args.world {
        let world =
            World::load(dir).with_context(|| format!("loading the world in {}", dir.display()))?;
        if world_fingerprint(&world) != map.world_fingerprint {
            bail!(
                "map {} was not built from the world in {}",
                args.map.display(),
                dir.display()
            );
        }
        map.georef = Some(lodestar_mapdb::MapGeoref::of(&world));
    }
    let Some(georef) = map.georef.clone() else {
        bail!(
            "map {} is of format version 1 and does not say where its world lies on the Earth: \
             rebuild it with `lodestar map build` or pass --world DIR",
            args.map.display()
        );
    };
    let geo = GeoFrame::new(&georef.crs, georef.local_origin)
        .with_context(|| format!("the CRS of map {}", args.map.display()))?;
    let calibration = CameraCalibration::read(&args.camera)?;
    let (pixels, width, height) = read_gray(&args.image)?;

    let options = LocateOptions {
        nadir_tolerance_deg: args.nadir_tolerance,
        max_features: args.max_features,
        ..Default::default()
    };
    let start = Instant::now();
    let mut locator = Locator::new(&map, calibration, options)?;
    let location = locator
        .locate(&pixels, width, height, prior.as_ref(), args.altitude_agl)
        .with_context(|| {
            format!(
                "cannot locate {} (camera {}, map {})",
                args.image.display(),
                args.camera.display(),
                args.map.display()
            )
        })?;
    let time_us = start.elapsed().as_secs_f64() * 1e6;

    let a = location.pose.rotation;
    let b = location.pose.centre;
    let c = location.centre_covariance;
    let rows = |m: &nalgebra::Matrix3<f64>| -> Vec<[f64; 3]> {
        (0..3).map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)]]).collect()
    };
    let (lat, lon, alt) = geo.to_wgs84(b.x, b.y, b.z)?;
    let area = location.area;
    let out = json!({
        "R": rows(&a),
        "b": [b.x, b.y, b.z],
        "lat": lat,
        "lon": lon,
        "alt": alt,
        "covariance": rows(&c),
        "inliers": location.inliers,
        "matches": location.matches,
        "time_us": time_us.round() as u64,
        "mode": match location.mode { Mode::Prior => "prior", Mode::Search => "search" },
        "features": location.features,
        "rms_px": location.rms_px,
        "off_nadir_deg": location.off_nadir.to_degrees(),
        "detection_scale": location.detection_scale,
        "peaks_tried": location.peaks_tried,
        "area": [area.x0, area.y0, area.x1, area.y1],
    });
    println!("{out}");
    Ok(())
}
