//! Matching a frame's features to the map near the predicted footprint.

use lodestar_features::{match_descriptors, FeatureError, Features, MatchOptions};
use lodestar_geometry::{PinholeCamera, PosePrior};
use nalgebra::{Vector2, Vector3};

use crate::database::{Area, MapDatabase};

/// One 2D-3D correspondence for the pose stage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Correspondence {
    /// Frame pixel.
    pub pixel: Vector2<f64>,
    /// Landmark position, local world frame.
    pub landmark: Vector3<f64>,
    /// Index of the landmark in the map.
    pub landmark_index: usize,
    /// Descriptor distance.
    pub distance: f32,
    /// Nearest / second nearest distance: the match's score (lower is better).
    pub ratio: f32,
}

/// Settings of frame-to-map matching.
#[derive(Clone, Copy, Debug, Default)]
pub struct FrameMatchOptions {
    /// Ratio test and mutual check.
    pub descriptors: MatchOptions,
}

/// The ground area a frame can see: the image corners' rays cut by the
/// lowest and highest terrain planes, grown by three standard deviations of
/// the predicted horizontal position and of the attitude over the range.
/// `None` without a prior (then the whole map is searched).
pub fn footprint(
    camera: &PinholeCamera,
    size: (usize, usize),
    prior: Option<&PosePrior>,
    heights: (f64, f64),
) -> Option<Area> {
    let prior = prior?;
    let pose = &prior.pose;
    let (w, h) = (size.0 as f64, size.1 as f64);
    let corners = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h), (w / 2.0, h / 2.0)];
    let (mut x0, mut y0, mut x1, mut y1) = (
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    );
    let mut longest: f64 = 0.0;
    for (u, v) in corners {
        let d = pose.rotation.transpose() * camera.back_project(&Vector2::new(u, v));
        if d.z >= -1e-6 {
            return None; // a corner sees the horizon: no bounded footprint
        }
        for z in [heights.0, heights.1] {
            let t = (z - pose.centre.z) / d.z;
            if t <= 0.0 {
                continue;
            }
            let p = pose.centre + d * t;
            longest = longest.max((p - pose.centre).norm());
            x0 = x0.min(p.x);
            y0 = y0.min(p.y);
            x1 = x1.max(p.x);
            y1 = y1.max(p.y);
        }
    }
    if !x0.is_finite() {
        return None;
    }
    let c = &prior.centre_covariance;
    let sigma_h = c[(0, 0)].max(c[(1, 1)]).max(0.0).sqrt();
    let sigma_z = c[(2, 2)].max(0.0).sqrt();
    let grow = 3.0 * (sigma_h + sigma_z + prior.attitude_sigma * longest);
    Some(Area {
        x0: x0 - grow,
        y0: y0 - grow,
        x1: x1 + grow,
        y1: y1 + grow,
    })
}

/// Matches `features` to the map's landmarks in `area` (all landmarks when `None`).
pub fn match_frame(
    map: &MapDatabase,
    features: &Features,
    area: Option<&Area>,
    options: &FrameMatchOptions,
) -> Result<Vec<Correspondence>, FeatureError> {
    let candidates: Vec<usize> = match area {
        Some(a) => map.candidates(a),
        None => (0..map.landmarks.len()).collect(),
    };
    if candidates.len() < 2 || features.is_empty() {
        return Ok(Vec::new());
    }
    let train = map.descriptor_mat(&candidates)?;
    let matches = match_descriptors(
        &features.descriptors,
        features.family,
        &train,
        map.family(),
        &options.descriptors,
    )?;
    Ok(matches
        .into_iter()
        .map(|m| {
            let index = candidates[m.train];
            Correspondence {
                pixel: features.points[m.query],
                landmark: map.landmarks[index].position,
                landmark_index: index,
                distance: m.distance,
                ratio: m.ratio,
            }
        })
        .collect())
}
