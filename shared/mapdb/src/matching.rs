//! Matching a frame's features to the map near the predicted footprint.
//!
//! With a prior (the filter's prediction), [`match_frame_guided`] projects
//! every landmark of the footprint into the predicted image and compares a
//! frame feature only with the landmarks predicted within a radius that the
//! prior's covariance sets (three standard deviations of position and
//! attitude, seen in pixels): the prediction gate of the paper's section 5
//! applied already to the search. The distances are computed here (Hamming
//! on 64-bit words, L2 on floats); that is both narrower and far cheaper
//! than a brute-force pass over the footprint. Without a prior,
//! [`match_frame`] searches the whole map (or an area) by brute force.

use lodestar_features::{
    match_descriptors, DescriptorFamily, Detector, FeatureError, Features, MatchOptions,
};
use lodestar_geometry::{PinholeCamera, PosePrior};
use nalgebra::{Vector2, Vector3};
use opencv::prelude::*;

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

/// The search radius of guided matching for `prior`, px: three standard
/// deviations of where a landmark can appear (position over the shortest
/// range, plus attitude), plus `slack` for keypoint localisation.
pub fn guided_radius(
    camera: &PinholeCamera,
    prior: &PosePrior,
    highest_ground: f64,
    slack: f64,
) -> f64 {
    let range = (prior.pose.centre.z - highest_ground).max(1.0);
    let c = &prior.centre_covariance;
    let sigma_pos = c[(0, 0)].max(c[(1, 1)]).max(c[(2, 2)]).max(0.0).sqrt();
    let f = camera.fx.max(camera.fy);
    3.0 * f * (sigma_pos / range + prior.attitude_sigma) + slack
}

#[inline]
fn hamming(a: &[u8], b: &[u8]) -> u32 {
    let mut d = 0;
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        let x = u64::from_le_bytes(x.try_into().expect("8 bytes"));
        let y = u64::from_le_bytes(y.try_into().expect("8 bytes"));
        d += (x ^ y).count_ones();
    }
    for (x, y) in ra.iter().zip(rb) {
        d += (x ^ y).count_ones();
    }
    d
}

#[inline]
fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// Matches `features` to the landmarks the prior predicts near each of them
/// (see the module doc): ratio test among those candidates and, with
/// `options.descriptors.mutual`, the landmark's own best feature must be the
/// same. `heights` is the terrain's lowest and highest height.
pub fn match_frame_guided(
    map: &MapDatabase,
    features: &Features,
    camera: &PinholeCamera,
    size: (usize, usize),
    prior: &PosePrior,
    heights: (f64, f64),
    options: &FrameMatchOptions,
) -> Result<Vec<Correspondence>, FeatureError> {
    if features.family != map.family() {
        return Err(FeatureError::FamilyMismatch {
            query: features.family,
            train: map.family(),
        });
    }
    let Some(area) = footprint(camera, size, Some(prior), heights) else {
        return match_frame(map, features, None, options);
    };
    let radius = guided_radius(camera, prior, heights.1, 8.0);
    let (w, h) = (size.0 as f64, size.1 as f64);
    // Landmarks of the footprint at their predicted pixels, bucketed in cells of `radius`.
    let cell = radius.max(8.0);
    let (gx, gy) = (
        ((w + 2.0 * radius) / cell).ceil() as usize + 1,
        ((h + 2.0 * radius) / cell).ceil() as usize + 1,
    );
    let cell_of = |p: &Vector2<f64>| {
        let cx = ((p.x + radius) / cell).floor() as isize;
        let cy = ((p.y + radius) / cell).floor() as isize;
        (cx, cy)
    };
    let mut predicted: Vec<(usize, Vector2<f64>)> = Vec::new();
    for i in map.candidates(&area) {
        if let Some(c) = camera.project(&prior.pose, &map.landmarks[i].position) {
            if c.x > -radius && c.y > -radius && c.x < w + radius && c.y < h + radius {
                predicted.push((i, c));
            }
        }
    }
    let mut starts = vec![0usize; gx * gy + 1];
    for (_, c) in &predicted {
        let (cx, cy) = cell_of(c);
        starts[cy as usize * gx + cx as usize + 1] += 1;
    }
    for k in 1..starts.len() {
        starts[k] += starts[k - 1];
    }
    let mut fill = starts.clone();
    let mut bucketed = vec![0usize; predicted.len()];
    for (k, (_, c)) in predicted.iter().enumerate() {
        let (cx, cy) = cell_of(c);
        let slot = &mut fill[cy as usize * gx + cx as usize];
        bucketed[*slot] = k;
        *slot += 1;
    }

    let family = map.family();
    let bytes = family.bytes();
    let frame_bytes = features.descriptors.data_bytes()?;
    let use_floats = family == DescriptorFamily::Sift;
    // SIFT descriptors as floats, converted only for the predicted landmarks
    // (row k belongs to predicted[k]), not for the whole map on every frame.
    let (predicted_floats, frame_floats): (Vec<f32>, &[f32]) = if use_floats {
        let floats = predicted
            .iter()
            .flat_map(|&(landmark, _)| {
                map.descriptors[landmark * bytes..(landmark + 1) * bytes].chunks_exact(4)
            })
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        (floats, features.descriptors.data_typed::<f32>()?)
    } else {
        (Vec::new(), &[])
    };
    let distance = |feature: usize, k: usize| -> f32 {
        if use_floats {
            l2(
                &frame_floats[feature * 128..(feature + 1) * 128],
                &predicted_floats[k * 128..(k + 1) * 128],
            )
        } else {
            let landmark = predicted[k].0;
            hamming(
                &frame_bytes[feature * bytes..(feature + 1) * bytes],
                &map.descriptors[landmark * bytes..(landmark + 1) * bytes],
            ) as f32
        }
    };

    let r2 = radius * radius;
    // Per feature: best and second best; per predicted landmark: best feature.
    let mut best_feature_of: Vec<(f32, usize)> = vec![(f32::INFINITY, usize::MAX); predicted.len()];
    let mut per_feature: Vec<(f32, f32, usize)> =
        vec![(f32::INFINITY, f32::INFINITY, usize::MAX); features.len()];
    for (fi, p) in features.points.iter().enumerate() {
        let (cx, cy) = cell_of(p);
        for yy in (cy - 1).max(0)..=(cy + 1).min(gy as isize - 1) {
            for xx in (cx - 1).max(0)..=(cx + 1).min(gx as isize - 1) {
                let c = yy as usize * gx + xx as usize;
                for &k in &bucketed[starts[c]..starts[c + 1]] {
                    if (predicted[k].1 - p).norm_squared() > r2 {
                        continue;
                    }
                    let d = distance(fi, k);
                    let entry = &mut per_feature[fi];
                    if d < entry.0 {
                        *entry = (d, entry.0, k);
                    } else if d < entry.1 {
                        entry.1 = d;
                    }
                    if d < best_feature_of[k].0 {
                        best_feature_of[k] = (d, fi);
                    }
                }
            }
        }
    }
    let ratio = options.descriptors.ratio;
    let mut out = Vec::new();
    for (fi, &(d1, d2, k)) in per_feature.iter().enumerate() {
        // d1 >= ratio * d2 fails the ratio test (an infinite d2, a lone candidate, passes).
        if k == usize::MAX || d1 >= ratio * d2 {
            continue;
        }
        if options.descriptors.mutual && best_feature_of[k].1 != fi {
            continue;
        }
        let index = predicted[k].0;
        out.push(Correspondence {
            pixel: features.points[fi],
            landmark: map.landmarks[index].position,
            landmark_index: index,
            distance: d1,
            ratio: if d2.is_finite() && d2 > 0.0 {
                d1 / d2
            } else {
                0.0
            },
        });
    }
    Ok(out)
}

/// Pixels and landmark positions of correspondences, as the pose estimator takes them.
pub fn pixels_and_points(
    correspondences: &[Correspondence],
) -> (Vec<Vector2<f64>>, Vec<Vector3<f64>>) {
    correspondences
        .iter()
        .map(|c| (c.pixel, c.landmark))
        .unzip()
}

/// A frame's correspondences and how many features it had.
#[derive(Clone, Debug)]
pub struct FrameMatches {
    /// Feature points detected in the frame.
    pub features: usize,
    /// Their matches to the map.
    pub correspondences: Vec<Correspondence>,
}

/// The features stage's work on one frame: detect the frame's features,
/// then match them to the map, guided by the prior when there is one
/// ([`match_frame_guided`]), over the whole map otherwise ([`match_frame`]).
#[allow(clippy::too_many_arguments)]
pub fn frame_correspondences(
    detector: &mut Detector,
    map: &MapDatabase,
    camera: &PinholeCamera,
    frame: &[u8],
    size: (usize, usize),
    prior: Option<&PosePrior>,
    heights: (f64, f64),
    options: &FrameMatchOptions,
) -> Result<FrameMatches, FeatureError> {
    let features = detector.detect(frame, size.0, size.1)?;
    let correspondences = match prior {
        Some(prior) => match_frame_guided(map, &features, camera, size, prior, heights, options)?,
        None => match_frame(map, &features, None, options)?,
    };
    Ok(FrameMatches {
        features: features.len(),
        correspondences,
    })
}
