//! One photo located against the map: `lodestar locate`.
//!
//! The pipeline's features and ransac stages locate a frame with the
//! filter's prediction at hand: a full pose (attitude too) whose covariance
//! bounds where each landmark can appear. A single photo has less: at best
//! a position prior `(x, y, z, sigma)`, and a camera that looks roughly
//! down, its optical axis within [`LocateOptions::nadir_tolerance_deg`]
//! (15) of the vertical, heading unknown. Without a prior, the whole map is
//! searched. Both go coarse to fine in three steps:
//!
//! 1. **Coarse matches.** The photo's strongest features
//!    ([`LocateOptions::coarse_features`]) are matched by brute force
//!    (module `brute`: Hamming with POPCNT, L2 in AVX2 lanes) against the
//!    strongest landmarks of the ground the camera can see: with a prior, a
//!    square around it that holds every ground point a camera there can see
//!    (the corner rays tilted by the tolerance, from the prior's height plus
//!    3 sigma above the lowest landmark under it, grown by 3 sigma); without
//!    one, the whole map. ORB and SIFT descriptors are rotation invariant, so
//!    the unknown heading costs nothing here. A loose ratio test (0.9) keeps
//!    many false matches among the true ones.
//! 2. **A vote over heading and position.** A nadir camera at heading `psi`,
//!    `depth` metres above a landmark `X`, sees it at pixel `(u, v)` only
//!    from the ground position
//!    `X - depth (cos psi a + sin psi b, sin psi a - cos psi b)`, with
//!    `(a, b) = K⁻¹ (u, v)` in the axes of `CameraPose::looking_down`. Each
//!    match votes for that position at each of 72 headings on a grid of
//!    24 photo pixels' ground size: the true matches agree on one heading and
//!    position, the false ones scatter. A tilt within the tolerance moves
//!    every vote alike and is absorbed by the position. With a prior, only
//!    positions within 3 sigma (plus the tilt's reach) vote. The depth is the
//!    prior's height over each landmark, or `altitude_agl`, or
//!    [`LocateOptions::assumed_agl_m`] (1000 m).
//! 3. **Pose.** For the strongest peaks in turn: P3P-RANSAC (paper sec. 2)
//!    on the matches that voted for it (the peak's own nadir pose when RANSAC
//!    finds none that is nadir within the tolerance: P3P on a near-planar
//!    scene can prefer a mirrored pose); then two guided passes with that
//!    pose as the prediction ([`lodestar_mapdb::match_frame_guided`], all
//!    features, landmarks projected where the pose puts them and matched
//!    within a radius of tens of pixels, then a few), each followed by
//!    P3P-RANSAC and Levenberg-Marquardt refinement. The first peak whose
//!    pose has enough inliers ([`PoseOptions::min_inliers`], 10; more,
//!    [`LocateOptions::search_min_inliers`], without a prior) is nadir
//!    within the tolerance, and, with a prior, does not contradict it (a
//!    99.9% chi-square test on `(b - p)ᵀ (sigma² I + P_b)⁻¹ (b - p)`, the
//!    section 5 check with the prior in place of the prediction) is the
//!    answer.
//!
//! The covariance of the centre is the refinement's `σ² (JᵀJ)⁻¹` (sec. 2's
//! least squares), optimistic by the factor the README measures for fixes
//! (keypoint shifts correlated across a frame).
//!
//! The height above ground also sets the detection scale: a photo finer than
//! the template is detected at the template's resolution, as the features
//! stage does ([`lodestar_features::Detector::detect_scaled`]).
#![deny(missing_docs)]

mod brute;

use std::path::{Path, PathBuf};

use lodestar_calibration::{CalibrationError, CameraCalibration, Undistorter};
use lodestar_features::{Detector, FeatureError, Features};
use lodestar_geometry::{
    estimate_pose, CameraPose, PinholeCamera, PoseFix, PoseOptions, PosePrior,
};
use lodestar_mapdb::{match_frame_guided, Area, FrameMatchOptions, MapDatabase};
use nalgebra::{Matrix3, Matrix6, Vector2, Vector3, Vector6};
use opencv::prelude::*;

/// Why a photo could not be located.
#[derive(Debug, thiserror::Error)]
pub enum LocateError {
    /// The image file is missing or OpenCV cannot decode it.
    #[error("image {path}: {reason}")]
    Image {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The image does not have the calibrated size.
    #[error(
        "the image is {got_width}x{got_height} but the camera calibration is for {width}x{height}"
    )]
    SizeMismatch {
        /// Calibrated width.
        width: u32,
        /// Calibrated height.
        height: u32,
        /// The image's width.
        got_width: u32,
        /// The image's height.
        got_height: u32,
    },
    /// The prior or the altitude is not usable.
    #[error("invalid {what}: {reason}")]
    InvalidInput {
        /// `prior` or `altitude above ground`.
        what: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The map has no landmarks where the camera can look.
    #[error("the map has no landmarks in the footprint x {:.0}..{:.0}, y {:.0}..{:.0} m", .area.x0, .area.x1, .area.y0, .area.y1)]
    NoLandmarks {
        /// The footprint searched.
        area: Area,
    },
    /// Matching gave correspondences but no acceptable pose.
    #[error("no fix from {matches} matches of {features} features: {reason}")]
    NoFix {
        /// Features detected.
        features: usize,
        /// Correspondences found.
        matches: usize,
        /// Why each attempt failed.
        reason: String,
    },
    /// Feature extraction or matching failed.
    #[error(transparent)]
    Features(#[from] FeatureError),
    /// Undistortion failed.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// An OpenCV call failed.
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// What the user knows of the camera centre: local metres and a standard
/// deviation per axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PositionPrior {
    /// Camera centre, local world frame, m.
    pub position: Vector3<f64>,
    /// Standard deviation of each coordinate, m.
    pub sigma: f64,
}

/// Settings of [`Locator`].
#[derive(Clone, Copy, Debug)]
pub struct LocateOptions {
    /// Most features detected in the photo.
    pub max_features: usize,
    /// Largest angle of the optical axis from straight down, degrees.
    pub nadir_tolerance_deg: f64,
    /// Height above ground assumed for the detection scale and the search
    /// window when neither a prior nor `altitude_agl` gives it, m.
    pub assumed_agl_m: f64,
    /// Matching settings (ratio test and mutual check) of the guided passes.
    pub matching: FrameMatchOptions,
    /// Strongest features matched by brute force (the coarse pass); the
    /// guided passes use all of them.
    pub coarse_features: usize,
    /// Strongest landmarks (detector response) of the footprint that the
    /// coarse pass matches against with a prior.
    pub coarse_landmarks: usize,
    /// The same for the whole-map search.
    pub search_landmarks: usize,
    /// P3P-RANSAC and refinement.
    pub pose: PoseOptions,
    /// Confidence of the check of the fix's centre against the prior.
    pub prior_confidence: f64,
    /// Ratio test of the coarse pass's matches (looser than Lowe's 0.8: a
    /// vote only needs to be right more often than chance).
    pub vote_ratio: f32,
    /// Vote peaks tried, strongest first.
    pub peaks: usize,
    /// Fewest inliers of a fix found without a prior.
    pub search_min_inliers: usize,
}

impl Default for LocateOptions {
    fn default() -> Self {
        Self {
            // The pipeline's in-flight budget (scenario `max_features`).
            max_features: 1500,
            nadir_tolerance_deg: 15.0,
            assumed_agl_m: 1000.0,
            matching: FrameMatchOptions::default(),
            coarse_features: 500,
            coarse_landmarks: 8000,
            search_landmarks: 200_000,
            // A single photo has no filter to outvote a weak fix: 10 inliers
            // rather than the pipeline's 6.
            pose: PoseOptions {
                min_inliers: 10,
                ..PoseOptions::default()
            },
            prior_confidence: 0.999,
            vote_ratio: 0.9,
            peaks: 4,
            // A random pose explains about 6 of a few hundred matches within
            // 3 px; 15 is far beyond what wrong windows were seen to give.
            search_min_inliers: 15,
        }
    }
}

/// How the photo was located.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Near a position prior.
    Prior,
    /// By a search over the whole map.
    Search,
}

/// A located photo.
#[derive(Clone, Debug)]
pub struct Location {
    /// The pose: `rotation` the paper's `A` (world to camera), `centre` its `b`.
    pub pose: CameraPose,
    /// Covariance of the centre, m².
    pub centre_covariance: Matrix3<f64>,
    /// Inliers of the final pose.
    pub inliers: usize,
    /// Correspondences the final pose was estimated from.
    pub matches: usize,
    /// Features detected in the photo.
    pub features: usize,
    /// RMS reprojection error over the inliers, px.
    pub rms_px: f64,
    /// Angle of the optical axis from straight down, rad.
    pub off_nadir: f64,
    /// Scale the photo was detected at (1 = full resolution).
    pub detection_scale: f64,
    /// Ground area whose landmarks the coarse pass matched.
    pub area: Area,
    /// Vote peaks of the coarse pass tried until this one (1 = the strongest).
    pub peaks_tried: usize,
    /// Prior or search.
    pub mode: Mode,
}

/// Reads an image file as 8-bit gray (PNG, JPEG, TIFF, ...; colour is
/// converted to gray by OpenCV): `(pixels, width, height)`.
pub fn read_gray(path: &Path) -> Result<(Vec<u8>, u32, u32), LocateError> {
    let fail = |reason: String| LocateError::Image {
        path: path.into(),
        reason,
    };
    if !path.is_file() {
        return Err(fail("no such file".into()));
    }
    let name = path
        .to_str()
        .ok_or_else(|| fail("path is not UTF-8".into()))?;
    let mat = opencv::imgcodecs::imread(name, opencv::imgcodecs::IMREAD_GRAYSCALE)
        .map_err(|e| fail(e.message))?;
    if mat.empty() || mat.rows() <= 0 || mat.cols() <= 0 {
        return Err(fail("OpenCV cannot decode it as an image".into()));
    }
    let mat = if mat.is_continuous() {
        mat
    } else {
        mat.try_clone()?
    };
    Ok((
        mat.data_bytes()?.to_vec(),
        mat.cols() as u32,
        mat.rows() as u32,
    ))
}

/// Locates photos of one camera against one map.
pub struct Locator<'m> {
    map: &'m MapDatabase,
    calibration: CameraCalibration,
    undistorter: Option<Undistorter>,
    detector: Detector,
    options: LocateOptions,
    heights: (f64, f64),
}

impl<'m> Locator<'m> {
    /// A locator for photos of `calibration` over `map`, with the map's in-flight detector.
    pub fn new(
        map: &'m MapDatabase,
        calibration: CameraCalibration,
        options: LocateOptions,
    ) -> Result<Self, LocateError> {
        let undistorter = if calibration.is_distorted() {
            Some(calibration.undistorter()?)
        } else {
            None
        };
        let detector = Detector::new(map.detector.in_flight(), options.max_features)?;
        let heights = match &map.georef {
            Some(g) => g.heights,
            None => map
                .landmarks
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), l| {
                    (lo.min(l.position.z), hi.max(l.position.z))
                }),
        };
        Ok(Self {
            map,
            calibration,
            undistorter,
            detector,
            options,
            heights,
        })
    }

    /// The camera's pinhole intrinsics (of the undistorted photo).
    pub fn camera(&self) -> &PinholeCamera {
        &self.calibration.camera
    }

    /// Locates one 8-bit gray photo (`width * height` bytes, row-major).
    pub fn locate(
        &mut self,
        image: &[u8],
        width: u32,
        height: u32,
        prior: Option<&PositionPrior>,
        altitude_agl: Option<f64>,
    ) -> Result<Location, LocateError> {
        let c = &self.calibration;
        if (width, height) != (c.width, c.height) {
            return Err(LocateError::SizeMismatch {
                width: c.width,
                height: c.height,
                got_width: width,
                got_height: height,
            });
        }
        if let Some(p) = prior {
            if !(p.position.iter().all(|v| v.is_finite()) && p.sigma.is_finite() && p.sigma > 0.0) {
                return Err(LocateError::InvalidInput {
                    what: "prior",
                    reason: format!(
                        "position ({}, {}, {}) and sigma {} must be finite, sigma positive",
                        p.position.x, p.position.y, p.position.z, p.sigma
                    ),
                });
            }
        }
        if let Some(h) = altitude_agl {
            if !(h.is_finite() && h > 0.0) {
                return Err(LocateError::InvalidInput {
                    what: "altitude above ground",
                    reason: format!("{h} m is not a positive height"),
                });
            }
        }
        let undistorted;
        let image = match &self.undistorter {
            Some(u) => {
                let mut out = vec![0u8; image.len()];
                u.undistort(image, width, height, &mut out)?;
                undistorted = out;
                &undistorted[..]
            }
            None => image,
        };
        let size = (width as usize, height as usize);
        match prior {
            Some(p) => self.near_prior(image, size, p, altitude_agl),
            None => self.search(image, size, altitude_agl),
        }
    }

    /// The widest angle of a corner ray from the optical axis, plus the nadir tolerance.
    fn cone_angle(&self, size: (usize, usize)) -> f64 {
        let camera = &self.calibration.camera;
        let (w, h) = (size.0 as f64, size.1 as f64);
        let corner = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
            .iter()
            .map(|&(u, v)| {
                let d = camera.back_project(&Vector2::new(u, v));
                d.xy().norm().atan2(d.z)
            })
            .fold(0.0, f64::max);
        (corner + self.options.nadir_tolerance_deg.to_radians()).min(80f64.to_radians())
    }

    /// Median height of the landmarks within `radius` of `(x, y)`, and their lowest.
    fn ground_near(&self, x: f64, y: f64, radius: f64) -> Option<(f64, f64)> {
        let area = Area {
            x0: x - radius,
            y0: y - radius,
            x1: x + radius,
            y1: y + radius,
        };
        let mut z: Vec<f64> = self
            .map
            .candidates(&area)
            .iter()
            .map(|&i| self.map.landmarks[i].position.z)
            .collect();
        if z.is_empty() {
            return None;
        }
        z.sort_by(f64::total_cmp);
        Some((z[z.len() / 2], z[0]))
    }

    /// Detection scale for a photo `agl` metres above ground: the template's ground resolution.
    fn scale_for(&self, agl: f64) -> f64 {
        let camera = &self.calibration.camera;
        match &self.map.georef {
            Some(g) => ((agl / camera.fx.min(camera.fy)) / g.template_gsd).clamp(0.4, 1.0),
            None => 1.0,
        }
    }

    fn detect(
        &mut self,
        image: &[u8],
        size: (usize, usize),
        scale: f64,
    ) -> Result<Features, LocateError> {
        Ok(self.detector.detect_scaled(image, size.0, size.1, scale)?)
    }

    fn near_prior(
        &mut self,
        image: &[u8],
        size: (usize, usize),
        prior: &PositionPrior,
        altitude_agl: Option<f64>,
    ) -> Result<Location, LocateError> {
        let (p, s) = (prior.position, prior.sigma);
        let cone = self.cone_angle(size).tan();
        // Ground under the prior: the landmarks near it, else the world's heights.
        let (ground, _) = self
            .ground_near(p.x, p.y, 500.0 + 3.0 * s)
            .unwrap_or(((self.heights.0 + self.heights.1) / 2.0, self.heights.0));
        let agl = altitude_agl.unwrap_or(p.z - ground);
        if agl <= 0.0 {
            return Err(LocateError::InvalidInput {
                what: "prior",
                reason: format!(
                    "height {:.1} m is not above the terrain under it ({ground:.1} m)",
                    p.z
                ),
            });
        }
        // First guess of the reach, then from the lowest landmark inside it.
        let top = p.z.max(ground + agl) + 3.0 * s;
        let reach = (top - ground) * cone + 3.0 * s;
        let lowest = self
            .ground_near(p.x, p.y, reach)
            .map_or(self.heights.0, |(_, lo)| lo);
        let reach = (top - lowest).max(1.0) * cone + 3.0 * s;
        let area = Area {
            x0: p.x - reach,
            y0: p.y - reach,
            x1: p.x + reach,
            y1: p.y + reach,
        };
        let scale = self.scale_for(agl);
        let features = self.detect(image, size, scale)?;
        let limit = (
            p.xy(),
            3.0 * s
                + (p.z + 3.0 * s - lowest) * self.options.nadir_tolerance_deg.to_radians().tan(),
        );
        let mut location = self.in_area(
            &features,
            size,
            &area,
            CameraHeight::Absolute(p.z),
            agl,
            Some(limit),
            self.options.pose.min_inliers,
            Some(prior),
        )?;
        location.detection_scale = scale;
        location.area = area;
        location.mode = Mode::Prior;
        Ok(location)
    }

    /// The coarse pass: brute-force matching against the landmarks of
    /// `area`, a vote over heading and camera position, P3P-RANSAC on the
    /// matches of each of the strongest votes in turn, and the nadir check:
    /// the first fix and the number of correspondences it came from.
    ///
    /// The vote: a nadir camera at heading `psi`, `depth` metres above a
    /// landmark, sees it at pixel `(u, v)` only from the ground position
    /// `X - depth (cos psi a + sin psi b, sin psi a - cos psi b)` with
    /// `(a, b) = K⁻¹ (u, v)` (`CameraPose::looking_down`'s axes). Each match
    /// votes for that position at every heading (72 steps of 5 degrees, on a
    /// grid of `VOTE_BIN_PX` pixels' ground size); true matches agree on one
    /// heading and position, false ones scatter. Tilt within the tolerance
    /// shifts every vote alike and is absorbed by the position.
    #[allow(clippy::too_many_arguments)]
    fn in_area(
        &self,
        features: &Features,
        size: (usize, usize),
        area: &Area,
        camera_height: CameraHeight,
        agl: f64,
        limit: Option<(Vector2<f64>, f64)>,
        min_inliers: usize,
        prior: Option<&PositionPrior>,
    ) -> Result<Location, LocateError> {
        let mut candidates = self.map.candidates(area);
        if candidates.len() < 3 {
            return Err(LocateError::NoLandmarks { area: *area });
        }
        let cap = match prior {
            Some(_) => self.options.coarse_landmarks,
            None => self.options.search_landmarks,
        };
        if candidates.len() > cap {
            let response = |i: usize| self.map.landmarks[i].response;
            candidates.select_nth_unstable_by(cap, |&a, &b| response(b).total_cmp(&response(a)));
            candidates.truncate(cap);
        }
        let rows = brute::strongest(features, self.options.coarse_features);
        let nearest: Vec<brute::Nearest> = brute::nearest(self.map, features, &rows, &candidates)?
            .into_iter()
            .filter(|n| n.ratio() < self.options.vote_ratio)
            .collect();
        let camera = &self.calibration.camera;
        let bin = VOTE_BIN_PX * agl / camera.fx.min(camera.fy);
        const HEADINGS: usize = 72;
        let trig: Vec<(f64, f64)> = (0..HEADINGS)
            .map(|k| (k as f64 * std::f64::consts::TAU / HEADINGS as f64).sin_cos())
            .map(|(s, c)| (c, s))
            .collect();
        // Per match: (a, b), depth and landmark ground position.
        let rays: Vec<(f64, f64, f64, f64, f64)> = nearest
            .iter()
            .map(|n| {
                let px = features.points[n.feature];
                let l = self.map.landmarks[n.landmark].position;
                let depth = match camera_height {
                    CameraHeight::Absolute(z) => z - l.z,
                    CameraHeight::AboveLandmarks => agl,
                };
                (
                    (px.x - camera.cx) / camera.fx,
                    (px.y - camera.cy) / camera.fy,
                    depth,
                    l.x,
                    l.y,
                )
            })
            .collect();
        let implied = |j: usize, k: usize| -> Option<(f64, f64)> {
            let (a, b, t, x, y) = rays[j];
            if t <= 0.0 {
                return None;
            }
            let p = nadir_position((a, b), t, (x, y), trig[k % HEADINGS]);
            match limit {
                Some((centre, r)) if (p.0 - centre.x).hypot(p.1 - centre.y) > r => None,
                _ => Some(p),
            }
        };
        let mut votes: std::collections::HashMap<(usize, i64, i64), f32> =
            std::collections::HashMap::new();
        for (j, n) in nearest.iter().enumerate() {
            let w = (1.0 - n.ratio()).max(0.1);
            for k in 0..HEADINGS {
                if let Some((x, y)) = implied(j, k) {
                    let key = (k, (x / bin).floor() as i64, (y / bin).floor() as i64);
                    *votes.entry(key).or_default() += w;
                }
            }
        }
        let mut ranked: Vec<((usize, i64, i64), f32)> = votes.into_iter().collect();
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
        let mut peaks: Vec<(usize, i64, i64)> = Vec::new();
        for (key, _) in &ranked {
            if peaks.len() >= self.options.peaks {
                break;
            }
            let near = peaks.iter().any(|p| {
                let dk = (p.0 as i64 - key.0 as i64).rem_euclid(HEADINGS as i64);
                dk.min(HEADINGS as i64 - dk) <= 3
                    && (p.1 - key.1).abs() <= 4
                    && (p.2 - key.2).abs() <= 4
            });
            if !near {
                peaks.push(*key);
            }
        }
        let mut failures = Vec::new();
        for (tried, &(k, bx, by)) in peaks.iter().enumerate() {
            let centre = ((bx as f64 + 0.5) * bin, (by as f64 + 0.5) * bin);
            // The matches that voted near the peak, at its heading or a neighbour's.
            let chosen: Vec<usize> = (0..nearest.len())
                .filter(|&j| {
                    [k + HEADINGS - 1, k, k + 1].iter().any(|&kk| {
                        implied(j, kk).is_some_and(|(x, y)| {
                            (x - centre.0).abs() <= 1.5 * bin && (y - centre.1).abs() <= 1.5 * bin
                        })
                    })
                })
                .collect();
            let (pixels, points): (Vec<_>, Vec<_>) = chosen
                .iter()
                .map(|&j| {
                    (
                        features.points[nearest[j].feature],
                        self.map.landmarks[nearest[j].landmark].position,
                    )
                })
                .unzip();
            let mut options = PoseOptions {
                min_inliers: self.options.pose.min_inliers.max(min_inliers),
                ..self.options.pose
            };
            // The matches of a peak are mostly inliers or mostly not: a
            // peak that needs more samples than this is a wrong one.
            options.ransac.max_iterations = options.ransac.max_iterations.min(2000);
            let what = format!(
                "heading {} deg at ({:.0}, {:.0})",
                k * 360 / HEADINGS,
                centre.0,
                centre.1
            );
            let limit = self.options.nadir_tolerance_deg.to_radians();
            let mut ransac_note = String::new();
            let seed = match estimate_pose(camera, &pixels, &points, &options, None) {
                Ok(fix) if off_nadir(&fix.pose) <= limit => Some(fix),
                Ok(fix) => {
                    ransac_note = format!(
                        "P3P-RANSAC on its {} matches looks {:.1} degrees off nadir, ",
                        pixels.len(),
                        off_nadir(&fix.pose).to_degrees()
                    );
                    None
                }
                Err(e) => {
                    ransac_note = format!("{} matches ({e}), ", pixels.len());
                    None
                }
            };
            // Without an acceptable RANSAC pose, the peak's own nadir pose
            // seeds the guided passes (P3P on a near-planar scene can prefer
            // a mirrored pose that the peak's matches fit as well).
            let seed = seed.unwrap_or_else(|| {
                let z = match camera_height {
                    CameraHeight::Absolute(z) => z,
                    CameraHeight::AboveLandmarks => {
                        let mut zs: Vec<f64> = points.iter().map(|p| p.z).collect();
                        zs.sort_by(f64::total_cmp);
                        zs.get(zs.len() / 2).copied().unwrap_or(self.heights.0) + agl
                    }
                };
                let psi = k as f64 * std::f64::consts::TAU / HEADINGS as f64;
                let (a, c) = (1f64.to_radians().powi(2), bin * bin);
                PoseFix {
                    pose: CameraPose::looking_down(Vector3::new(centre.0, centre.1, z), psi),
                    inliers: Vec::new(),
                    iterations: 0,
                    degenerate_samples: 0,
                    models_scored: 0,
                    gated_count: 0,
                    rms_px: 0.0,
                    covariance: Some(Matrix6::from_diagonal(&Vector6::new(a, a, a, c, c, c))),
                    prior_mahalanobis_sq: None,
                }
            });
            let mut location = match self.guided(features, size, seed, pixels.len()) {
                Ok(l) => l,
                Err(e) => {
                    failures.push(format!("{what}: {ransac_note}{e}"));
                    continue;
                }
            };
            if location.inliers < options.min_inliers {
                failures.push(format!(
                    "{what}: {ransac_note}guided matching {} inliers, {} required",
                    location.inliers, options.min_inliers
                ));
                continue;
            }
            if let Some(prior) = prior {
                let (m2, threshold) =
                    self.prior_distance(&location.pose.centre, &location.centre_covariance, prior);
                if m2 > threshold {
                    failures.push(format!(
                        "{what}: {ransac_note}the pose found is {:.0} m from the prior (Mahalanobis² {m2:.1} over the {threshold:.1} gate)",
                        (location.pose.centre - prior.position).norm()
                    ));
                    continue;
                }
            }
            location.peaks_tried = tried + 1;
            return Ok(location);
        }
        Err(LocateError::NoFix {
            features: features.len(),
            matches: nearest.len(),
            reason: if failures.is_empty() {
                "no match voted for a position".into()
            } else {
                failures.join("; ")
            },
        })
    }

    /// Section 5's check of a fix's centre, against the user's prior.
    fn prior_distance(
        &self,
        centre: &Vector3<f64>,
        cov: &Matrix3<f64>,
        prior: &PositionPrior,
    ) -> (f64, f64) {
        let d = centre - prior.position;
        let s = Matrix3::identity() * prior.sigma * prior.sigma + cov;
        let m2 = s
            .try_inverse()
            .map_or(f64::INFINITY, |inv| (d.transpose() * inv * d)[(0, 0)]);
        (
            m2,
            lodestar_stats::chi2_quantile(self.options.prior_confidence, 3.0),
        )
    }

    /// Guided passes with `fix` as the prediction (see the crate doc); keeps
    /// `fix` when they do not do better.
    fn guided(
        &self,
        features: &Features,
        size: (usize, usize),
        fix: PoseFix,
        matches: usize,
    ) -> Result<Location, LocateError> {
        let camera = &self.calibration.camera;
        let mut best = (fix, matches);
        // Two passes: the first from the coarse pose with a wide search
        // radius, the second from the first's pose with a narrow one.
        for (centre_m, attitude_deg) in [((10.0, 25.0), (0.5, 1.5)), ((3.0, 10.0), (0.25, 0.5))] {
            let fix = &best.0;
            let centre_var = fix.covariance.map_or(0.0, |c| {
                c.fixed_view::<3, 3>(3, 3).symmetric_eigenvalues().max()
            });
            let attitude_var = fix
                .attitude_covariance_world()
                .map_or(0.0, |c| c.symmetric_eigenvalues().max());
            // Twice the fix's own sigmas, within bounds that keep the search
            // radius between about 30 and 110 px at the nominal altitude.
            let centre_sigma = (2.0 * centre_var.max(0.0).sqrt()).clamp(centre_m.0, centre_m.1);
            let attitude_sigma = (2.0 * attitude_var.max(0.0).sqrt()).clamp(
                f64::to_radians(attitude_deg.0),
                f64::to_radians(attitude_deg.1),
            );
            let prediction = PosePrior {
                pose: fix.pose,
                centre_covariance: Matrix3::identity() * (centre_sigma * centre_sigma),
                landmark_covariance: Matrix3::identity() * 4.0,
                attitude_sigma,
                pixel_sigma: 1.5,
            };
            let Ok(correspondences) = match_frame_guided(
                self.map,
                features,
                camera,
                size,
                &prediction,
                self.heights,
                &self.options.matching,
            ) else {
                continue;
            };
            let (pixels, points): (Vec<_>, Vec<_>) = correspondences
                .iter()
                .map(|c| (c.pixel, c.landmark))
                .unzip();
            // Predicted matches are mostly inliers; a pass that needs more
            // samples than this would not beat the fix it started from.
            let mut options = self.options.pose;
            options.ransac.max_iterations = options.ransac.max_iterations.min(1000);
            let r = estimate_pose(camera, &pixels, &points, &options, None);
            if let Ok(again) = r {
                if again.inliers.len() > best.0.inliers.len()
                    && off_nadir(&again.pose) <= self.options.nadir_tolerance_deg.to_radians()
                {
                    best = (again, correspondences.len());
                }
            }
        }
        let (fix, matches) = best;
        let centre_covariance = fix
            .covariance
            .map(|c| c.fixed_view::<3, 3>(3, 3).into_owned())
            .ok_or_else(|| LocateError::NoFix {
                features: features.len(),
                matches,
                reason: "the refinement left the centre's covariance undetermined".into(),
            })?;
        Ok(Location {
            off_nadir: off_nadir(&fix.pose),
            pose: fix.pose,
            centre_covariance,
            inliers: fix.inliers.len(),
            matches,
            features: features.len(),
            rms_px: fix.rms_px,
            detection_scale: 1.0,
            area: Area {
                x0: 0.0,
                y0: 0.0,
                x1: 0.0,
                y1: 0.0,
            },
            peaks_tried: 0,
            mode: Mode::Prior,
        })
    }

    /// The whole-map search (see the crate doc).
    fn search(
        &mut self,
        image: &[u8],
        size: (usize, usize),
        altitude_agl: Option<f64>,
    ) -> Result<Location, LocateError> {
        let agl = altitude_agl.unwrap_or(self.options.assumed_agl_m);
        let scale = self.scale_for(agl);
        let features = self.detect(image, size, scale)?;
        let map = self.map;
        if map.landmarks.len() < 2 || features.is_empty() {
            return Err(LocateError::NoFix {
                features: features.len(),
                matches: 0,
                reason: format!("{} landmarks in the map", map.landmarks.len()),
            });
        }
        let (x0, y0) = map.grid_origin;
        let area = Area {
            x0,
            y0,
            x1: x0 + map.grid_size.0 as f64 * map.cell_size,
            y1: y0 + map.grid_size.1 as f64 * map.cell_size,
        };
        let mut location = self.in_area(
            &features,
            size,
            &area,
            CameraHeight::AboveLandmarks,
            agl,
            None,
            self.options.search_min_inliers,
            None,
        )?;
        location.detection_scale = scale;
        location.area = area;
        location.mode = Mode::Search;
        Ok(location)
    }
}

/// Ground size of a vote bin of the coarse pass, in pixels of the photo.
const VOTE_BIN_PX: f64 = 24.0;

/// How high the camera is for the coarse pass's vote.
#[derive(Clone, Copy, Debug)]
enum CameraHeight {
    /// At this height, m (a prior's).
    Absolute(f64),
    /// At the height above ground over every landmark.
    AboveLandmarks,
}

/// Where a nadir camera must be to see a landmark at ground `(x, y)`,
/// `depth` metres below it, on the normalised ray `(a, b) = K⁻¹ (u, v)`, at
/// a heading with cosine and sine `(c, s)`: `CameraPose::looking_down`'s
/// axes turn the ray into the world direction `(c a + s b, s a - c b, -1)`.
#[inline]
fn nadir_position(
    ray: (f64, f64),
    depth: f64,
    landmark: (f64, f64),
    (c, s): (f64, f64),
) -> (f64, f64) {
    let (a, b) = ray;
    (
        landmark.0 - depth * (c * a + s * b),
        landmark.1 - depth * (s * a - c * b),
    )
}

/// Angle of the optical axis from straight down, rad.
pub fn off_nadir(pose: &CameraPose) -> f64 {
    // The optical axis in the world frame is Aᵀ e_z; down is -e_z.
    let axis = pose.rotation.transpose() * Vector3::z();
    (-axis.z).clamp(-1.0, 1.0).acos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vote_inverts_a_nadir_camera() {
        // A nadir camera at a heading sees a landmark at a pixel; the vote
        // for that pixel, landmark and heading is the camera's position.
        let camera = PinholeCamera::new(554.0, 550.0, 320.0, 240.0);
        for (heading, landmark) in [
            (0.0, Vector3::new(130.0, -40.0, 80.0)),
            (0.7, Vector3::new(-60.0, 210.0, 120.0)),
            (-2.4, Vector3::new(300.0, 250.0, 30.0)),
        ] {
            let pose = CameraPose::looking_down(Vector3::new(100.0, 50.0, 1100.0), heading);
            let c = camera.project(&pose, &landmark).unwrap();
            let ray = ((c.x - camera.cx) / camera.fx, (c.y - camera.cy) / camera.fy);
            let (x, y) = nadir_position(
                ray,
                pose.centre.z - landmark.z,
                (landmark.x, landmark.y),
                (heading.cos(), heading.sin()),
            );
            // Exact up to rounding.
            assert!(
                (x - 100.0).abs() < 1e-9 && (y - 50.0).abs() < 1e-9,
                "({x}, {y})"
            );
            assert!(off_nadir(&pose) < 1e-12);
        }
    }
}
