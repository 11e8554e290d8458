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
//!
//! The prior's window is wide when its heading is uncertain (the heading a
//! velocity estimate gives is off by a few degrees: 76-120 px on the
//! Sentinel-2 route, where each feature then met 1400-3300 landmarks).
//! Coarse to fine ([`FrameMatchOptions::coarse_features`]) matches the
//! strongest features in that window first, fits the image-plane shift,
//! turn and scale their matches agree on ([`crate::alignment`]), and then
//! searches for every feature within a few pixels of where that puts each
//! landmark.

use lodestar_features::{
    match_descriptors, DescriptorFamily, Detector, FeatureError, Features, MatchOptions,
};
use lodestar_geometry::{PinholeCamera, PosePrior};
use nalgebra::{Vector2, Vector3};
use opencv::prelude::*;

use crate::alignment::{align, Pair};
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

/// Settings of frame-to-map matching; the default matches in one pass
/// (coarse to fine is the scenario's choice, `coarse_to_fine`).
#[derive(Clone, Copy, Debug, Default)]
pub struct FrameMatchOptions {
    /// Ratio test and mutual check.
    pub descriptors: MatchOptions,
    /// Guided matching: the strongest features are matched first, this many
    /// at a time, until their matches align the prior (0: all features in
    /// the prior's window, one pass).
    pub coarse_features: usize,
    /// Guided matching: candidates predicted within this many pixels of a
    /// feature's best one are the same ground point in the ratio test, not
    /// its runner-up (0: every other candidate competes). The map keeps a
    /// corner once per pyramid octave, so without it the ratio test refuses
    /// a feature for matching one place twice (docs/accuracy.md).
    pub distinct_px: f64,
}

/// How many candidates each step of guided matching kept, for the match
/// funnel of docs/accuracy.md.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MatchFunnel {
    /// Map landmarks projected into the predicted image (grown by the radius).
    pub predicted_landmarks: usize,
    /// Features with at least one candidate within the final search radius.
    pub with_candidates: usize,
    /// Of those, the ones that passed the ratio test.
    pub ratio_passed: usize,
    /// Of those, the ones that passed the mutual check: the matches.
    pub mutual_passed: usize,
    /// The final search radius, px (the fine window when aligned).
    pub radius_px: f64,
    /// Coarse to fine aligned the prediction to the frame.
    pub aligned: bool,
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
///
/// Coarse to fine (`options.coarse_features` > 0): the strongest features
/// are matched first in the prior's window; the image-plane similarity those
/// matches agree on ([`crate::alignment`]) moves every predicted landmark to
/// where the frame shows it, and then all features are matched in a window
/// a few pixels wide around the moved predictions. When the coarse matches
/// agree on nothing, every feature is matched in the prior's window.
pub fn match_frame_guided(
    map: &MapDatabase,
    features: &Features,
    camera: &PinholeCamera,
    size: (usize, usize),
    prior: &PosePrior,
    heights: (f64, f64),
    options: &FrameMatchOptions,
) -> Result<Vec<Correspondence>, FeatureError> {
    match_frame_guided_counted(map, features, camera, size, prior, heights, options).map(|m| m.0)
}

/// [`match_frame_guided`], with what each of its steps kept. Without a
/// bounded footprint (a corner sees the horizon) the whole map is searched:
/// every feature has candidates, and the ratio test and the mutual check
/// are not told apart (both count the matches).
pub fn match_frame_guided_counted(
    map: &MapDatabase,
    features: &Features,
    camera: &PinholeCamera,
    size: (usize, usize),
    prior: &PosePrior,
    heights: (f64, f64),
    options: &FrameMatchOptions,
) -> Result<(Vec<Correspondence>, MatchFunnel), FeatureError> {
    let mut matcher = GuidedMatcher::default();
    let (found, funnel) =
        matcher.match_frame(map, features, camera, size, prior, heights, options)?;
    Ok((found.to_vec(), funnel))
}

/// Guided matching ([`match_frame_guided_counted`]) with its buffers kept
/// from frame to frame: once they have grown to a flight's frames, matching
/// allocates nothing. The features stage keeps one.
#[derive(Default)]
pub struct GuidedMatcher {
    /// Landmarks of the footprint.
    candidates: Vec<usize>,
    /// Landmarks projected into the predicted image, with their pixels.
    predicted: Vec<(usize, Vector2<f64>)>,
    /// The predicted pixels moved by the coarse alignment.
    moved: Vec<(usize, Vector2<f64>)>,
    descriptors: DescriptorBuffers,
    /// Feature indices: all of them, the strongest first, those not yet scanned.
    all: Vec<usize>,
    strongest: Vec<usize>,
    rest: Vec<usize>,
    wide: Buckets,
    fine: Buckets,
    scan: Scan,
    fine_scan: Scan,
    found: Vec<BestMatch>,
    pairs: Vec<Pair>,
    correspondences: Vec<Correspondence>,
}

impl GuidedMatcher {
    /// A matcher whose buffers hold, from the start, frames of `features`
    /// features of `size` pixels against at most `landmarks` predicted
    /// landmarks (the map's count bounds them), so those never make them
    /// grow. SIFT's float descriptors still grow on first use.
    pub fn with_capacity(features: usize, landmarks: usize, size: (usize, usize)) -> Self {
        let vec = Vec::with_capacity;
        Self {
            candidates: vec(landmarks),
            predicted: Vec::with_capacity(landmarks),
            moved: Vec::with_capacity(landmarks),
            descriptors: DescriptorBuffers {
                floats: Vec::new(),
                landmarks: vec(landmarks),
            },
            all: vec(features),
            strongest: vec(features),
            rest: vec(features),
            wide: Buckets::with_capacity(landmarks, size),
            fine: Buckets::with_capacity(landmarks, size),
            scan: Scan::with_capacity(features, landmarks),
            fine_scan: Scan::with_capacity(features, landmarks),
            found: Vec::with_capacity(features),
            pairs: Vec::with_capacity(features),
            correspondences: Vec::with_capacity(features),
        }
    }

    /// The frame's correspondences and its match funnel; the
    /// correspondences live in the matcher until the next frame.
    #[allow(clippy::too_many_arguments)]
    pub fn match_frame(
        &mut self,
        map: &MapDatabase,
        features: &Features,
        camera: &PinholeCamera,
        size: (usize, usize),
        prior: &PosePrior,
        heights: (f64, f64),
        options: &FrameMatchOptions,
    ) -> Result<(&[Correspondence], MatchFunnel), FeatureError> {
        if features.family != map.family() {
            return Err(FeatureError::FamilyMismatch {
                query: features.family,
                train: map.family(),
            });
        }
        let Some(area) = footprint(camera, size, Some(prior), heights) else {
            // The whole map, by brute force (a horizon in view: not a flight's steady state).
            self.correspondences = match_frame(map, features, None, options)?;
            let n = self.correspondences.len();
            let funnel = MatchFunnel {
                predicted_landmarks: map.landmarks.len(),
                with_candidates: features.len(),
                ratio_passed: n,
                mutual_passed: n,
                ..MatchFunnel::default()
            };
            return Ok((&self.correspondences, funnel));
        };
        let radius = guided_radius(camera, prior, heights.1, KEYPOINT_SLACK_PX);
        let (w, h) = (size.0 as f64, size.1 as f64);
        map.candidates_into(&area, &mut self.candidates);
        let predicted = &mut self.predicted;
        predicted.clear();
        for &i in &self.candidates {
            if let Some(c) = camera.project(&prior.pose, &map.landmarks[i].position) {
                if c.x > -radius && c.y > -radius && c.x < w + radius && c.y < h + radius {
                    predicted.push((i, c));
                }
            }
        }
        let predicted = &self.predicted;
        let descriptors = Descriptors::new(map, features, predicted, &mut self.descriptors)?;
        self.all.clear();
        self.all.extend(0..features.len());
        let all = &self.all;
        let wide = &mut self.wide;
        wide.build(predicted, size, radius, options.distinct_px);
        let scan = &mut self.scan;
        scan.reset(features.len(), predicted.len());
        let batch = options.coarse_features;
        let mut aligned = None;
        if batch > 0 && features.len() > batch {
            // The strongest features first, by detector response, a batch at a
            // time until enough have matched to align the prediction; ties in
            // index order (as a stable sort leaves them, without its buffer).
            let strongest = &mut self.strongest;
            strongest.clear();
            strongest.extend_from_slice(all);
            strongest.sort_unstable_by(|&a, &b| {
                features.responses[b]
                    .total_cmp(&features.responses[a])
                    .then(a.cmp(&b))
            });
            let centre = Vector2::new(camera.cx, camera.cy);
            for chunk in strongest.chunks(batch) {
                wide.scan(predicted, features, chunk, &descriptors, scan);
                scan.matches(options, &mut self.found);
                if self.found.len() < COARSE_PAIRS && scan.scanned < features.len() {
                    continue;
                }
                self.pairs.clear();
                self.pairs.extend(
                    self.found
                        .iter()
                        .map(|m| (predicted[m.k].1, features.points[m.feature])),
                );
                aligned = align(centre, &self.pairs, ALIGN_THRESHOLD_PX, ALIGN_MIN_INLIERS);
                if aligned.is_some() {
                    break;
                }
            }
        }
        let mut funnel = MatchFunnel {
            predicted_landmarks: predicted.len(),
            radius_px: radius,
            aligned: aligned.is_some(),
            ..MatchFunnel::default()
        };
        let (counts, matched_to) = match aligned {
            Some(a) => {
                let moved = &mut self.moved;
                moved.clear();
                moved.extend(predicted.iter().map(|&(i, c)| (i, a.similarity.apply(&c))));
                let fine_radius = (3.0 * a.rms_px).max(ALIGN_THRESHOLD_PX) + KEYPOINT_SLACK_PX;
                funnel.radius_px = fine_radius.min(radius);
                let fine = &mut self.fine;
                fine.build(moved, size, funnel.radius_px, options.distinct_px);
                let fine_scan = &mut self.fine_scan;
                fine_scan.reset(features.len(), moved.len());
                fine.scan(moved, features, all, &descriptors, fine_scan);
                (fine_scan.matches(options, &mut self.found), &self.moved)
            }
            None => {
                // Unaligned: every feature in the prior's window (those not yet scanned).
                self.rest.clear();
                self.rest
                    .extend(all.iter().copied().filter(|&f| !scan.seen[f]));
                wide.scan(predicted, features, &self.rest, &descriptors, scan);
                (scan.matches(options, &mut self.found), &self.predicted)
            }
        };
        (funnel.with_candidates, funnel.ratio_passed) = counts;
        funnel.mutual_passed = self.found.len();
        self.correspondences.clear();
        self.correspondences.extend(self.found.iter().map(|m| {
            let index = matched_to[m.k].0;
            Correspondence {
                pixel: features.points[m.feature],
                landmark: map.landmarks[index].position,
                landmark_index: index,
                distance: m.d1,
                ratio: if m.d2.is_finite() && m.d2 > 0.0 {
                    m.d1 / m.d2
                } else {
                    0.0
                },
            }
        }));
        Ok((&self.correspondences, funnel))
    }
}

/// Slack for keypoint localisation added to every search radius, px.
const KEYPOINT_SLACK_PX: f64 = 8.0;
/// A coarse match agrees with an alignment when it is this close, px.
const ALIGN_THRESHOLD_PX: f64 = 4.0;
/// Coarse matches that must agree before the fine window is trusted.
const ALIGN_MIN_INLIERS: usize = 12;
/// Features matched at a time in the prior's window to align it (the strongest first).
pub const COARSE_FEATURES: usize = 150;
/// Coarse matches wanted before an alignment is tried (twice the inliers it needs).
const COARSE_PAIRS: usize = 2 * ALIGN_MIN_INLIERS;

/// What [`Descriptors`] keeps between frames.
#[derive(Default)]
struct DescriptorBuffers {
    /// SIFT: floats of the predicted landmarks (row k for predicted[k]).
    floats: Vec<f32>,
    /// The map index of each predicted landmark.
    landmarks: Vec<usize>,
}

/// The descriptors of the frame and of the predicted landmarks, and their distance.
struct Descriptors<'a> {
    map: &'a MapDatabase,
    bytes: usize,
    frame_bytes: &'a [u8],
    /// SIFT: floats of the frame, and of the predicted landmarks (row k for predicted[k]).
    floats: Option<(&'a [f32], &'a [f32])>,
    /// The map index of each predicted landmark.
    landmarks: &'a [usize],
}

impl<'a> Descriptors<'a> {
    fn new(
        map: &'a MapDatabase,
        features: &'a Features,
        predicted: &[(usize, Vector2<f64>)],
        buffers: &'a mut DescriptorBuffers,
    ) -> Result<Self, FeatureError> {
        let bytes = map.family().bytes();
        buffers.landmarks.clear();
        buffers.landmarks.extend(predicted.iter().map(|&(i, _)| i));
        // SIFT descriptors as floats, converted only for the predicted
        // landmarks, not for the whole map on every frame.
        let sift = map.family() == DescriptorFamily::Sift;
        if sift {
            buffers.floats.clear();
            buffers.floats.extend(
                predicted
                    .iter()
                    .flat_map(|&(landmark, _)| {
                        map.descriptors[landmark * bytes..(landmark + 1) * bytes].chunks_exact(4)
                    })
                    .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))),
            );
        }
        let buffers: &'a DescriptorBuffers = buffers;
        let floats = if sift {
            Some((
                features.descriptors.data_typed::<f32>()?,
                buffers.floats.as_slice(),
            ))
        } else {
            None
        };
        Ok(Self {
            map,
            bytes,
            frame_bytes: features.descriptors.data_bytes()?,
            floats,
            landmarks: &buffers.landmarks,
        })
    }

    /// Distance between frame feature `feature` and predicted landmark `k`.
    #[inline]
    fn distance(&self, feature: usize, k: usize) -> f32 {
        match &self.floats {
            Some((frame, landmarks)) => l2(
                &frame[feature * 128..(feature + 1) * 128],
                &landmarks[k * 128..(k + 1) * 128],
            ),
            None => {
                let (b, landmark) = (self.bytes, self.landmarks[k]);
                hamming(
                    &self.frame_bytes[feature * b..(feature + 1) * b],
                    &self.map.descriptors[landmark * b..(landmark + 1) * b],
                ) as f32
            }
        }
    }
}

/// Predicted landmark pixels bucketed in square cells of the search radius:
/// a feature's candidates are in its own cell and the eight around it. The
/// points themselves are passed to each call ([`Buckets::build`]'s).
#[derive(Default)]
struct Buckets {
    radius: f64,
    /// [`FrameMatchOptions::distinct_px`], squared.
    distinct_sq: f64,
    cell: f64,
    columns: usize,
    rows: usize,
    /// Where each cell's members start in `members` (one more than cells).
    starts: Vec<usize>,
    /// Indices into the points, cell by cell.
    members: Vec<usize>,
    /// Each point's cell, and the next free place of each cell, while building.
    cells: Vec<Option<usize>>,
    fill: Vec<usize>,
}

/// A feature's best landmark `k`, its distance `d1` and the second best `d2`.
struct BestMatch {
    feature: usize,
    k: usize,
    d1: f32,
    d2: f32,
}

impl Buckets {
    /// Room for `points` points in an image of `size`, at the smallest
    /// cell ([`KEYPOINT_SLACK_PX`]) a radius of the slack at least gives.
    fn with_capacity(points: usize, size: (usize, usize)) -> Self {
        let cells_along = |n: usize| (n as f64 / KEYPOINT_SLACK_PX).ceil() as usize + 4;
        let cells = cells_along(size.0) * cells_along(size.1);
        Self {
            starts: Vec::with_capacity(cells + 1),
            members: Vec::with_capacity(points),
            cells: Vec::with_capacity(points),
            fill: Vec::with_capacity(cells + 1),
            ..Self::default()
        }
    }

    /// Buckets `points` for a search of `radius` in an image of `size`.
    fn build(
        &mut self,
        points: &[(usize, Vector2<f64>)],
        size: (usize, usize),
        radius: f64,
        distinct_px: f64,
    ) {
        let cell = radius.max(KEYPOINT_SLACK_PX);
        let (w, h) = (size.0 as f64, size.1 as f64);
        self.columns = ((w + 2.0 * radius) / cell).ceil() as usize + 1;
        self.rows = ((h + 2.0 * radius) / cell).ceil() as usize + 1;
        (self.radius, self.distinct_sq, self.cell) = (radius, distinct_px * distinct_px, cell);
        self.starts.clear();
        self.starts.resize(self.columns * self.rows + 1, 0);
        self.members.clear();
        self.members.resize(points.len(), 0);
        let mut cells = std::mem::take(&mut self.cells);
        cells.clear();
        cells.extend(points.iter().map(|(_, c)| self.index(c)));
        for c in cells.iter().flatten() {
            self.starts[c + 1] += 1;
        }
        for k in 1..self.starts.len() {
            self.starts[k] += self.starts[k - 1];
        }
        self.fill.clear();
        self.fill.extend_from_slice(&self.starts);
        for (k, c) in cells.iter().enumerate() {
            if let Some(c) = c {
                self.members[self.fill[*c]] = k;
                self.fill[*c] += 1;
            }
        }
        self.cells = cells;
    }

    /// The cell of pixel `p`, as (column, row); may lie outside the grid.
    fn cell_of(&self, p: &Vector2<f64>) -> (isize, isize) {
        (
            ((p.x + self.radius) / self.cell).floor() as isize,
            ((p.y + self.radius) / self.cell).floor() as isize,
        )
    }

    fn index(&self, p: &Vector2<f64>) -> Option<usize> {
        let (cx, cy) = self.cell_of(p);
        (cx >= 0 && cy >= 0 && (cx as usize) < self.columns && (cy as usize) < self.rows)
            .then(|| cy as usize * self.columns + cx as usize)
    }

    /// Whether predicted landmarks `a` and `b` are one ground point for the
    /// ratio test (never with `distinct_px` 0; `usize::MAX` is no landmark).
    #[inline]
    fn same_place(&self, points: &[(usize, Vector2<f64>)], a: usize, b: usize) -> bool {
        a != usize::MAX
            && b != usize::MAX
            && (points[a].1 - points[b].1).norm_squared() < self.distinct_sq
    }

    /// Compares each of the features `which` with the predicted landmarks
    /// (`points`, as built) within the radius of it, into `scan`.
    fn scan(
        &self,
        points: &[(usize, Vector2<f64>)],
        features: &Features,
        which: &[usize],
        descriptors: &Descriptors,
        scan: &mut Scan,
    ) {
        let r2 = self.radius * self.radius;
        for &fi in which {
            let p = &features.points[fi];
            let (cx, cy) = self.cell_of(p);
            // Best (d1, k1) and runner-up (d2, k2) among other places.
            let (mut d1, mut k1, mut d2, mut k2) =
                (f32::INFINITY, usize::MAX, f32::INFINITY, usize::MAX);
            for yy in (cy - 1).max(0)..=(cy + 1).min(self.rows as isize - 1) {
                for xx in (cx - 1).max(0)..=(cx + 1).min(self.columns as isize - 1) {
                    let c = yy as usize * self.columns + xx as usize;
                    for &k in &self.members[self.starts[c]..self.starts[c + 1]] {
                        if (points[k].1 - p).norm_squared() > r2 {
                            continue;
                        }
                        let d = descriptors.distance(fi, k);
                        if d < d1 {
                            // The old best stays in the running only as another place;
                            // a runner-up at the new best's place drops out.
                            if !self.same_place(points, k, k1) {
                                (d2, k2) = (d1, k1);
                            }
                            if self.same_place(points, k, k2) {
                                (d2, k2) = (f32::INFINITY, usize::MAX);
                            }
                            (d1, k1) = (d, k);
                        } else if d < d2 && !self.same_place(points, k, k1) {
                            (d2, k2) = (d, k);
                        }
                        if d < scan.best_feature_of[k].0 {
                            scan.best_feature_of[k] = (d, fi);
                        }
                    }
                }
            }
            scan.per_feature[fi] = (d1, d2, k1);
            scan.seen[fi] = true;
            scan.scanned += 1;
        }
    }
}

/// What a guided search has found so far: per feature its best and second
/// best distance and best landmark, per landmark its best feature.
#[derive(Default)]
struct Scan {
    per_feature: Vec<(f32, f32, usize)>,
    best_feature_of: Vec<(f32, usize)>,
    seen: Vec<bool>,
    /// How many features have been compared.
    scanned: usize,
}

impl Scan {
    /// Room for `features` features and `landmarks` landmarks.
    fn with_capacity(features: usize, landmarks: usize) -> Self {
        Self {
            per_feature: Vec::with_capacity(features),
            best_feature_of: Vec::with_capacity(landmarks),
            seen: Vec::with_capacity(features),
            scanned: 0,
        }
    }

    /// Nothing found yet, for `features` features and `landmarks` landmarks.
    fn reset(&mut self, features: usize, landmarks: usize) {
        self.per_feature.clear();
        self.per_feature
            .resize(features, (f32::INFINITY, f32::INFINITY, usize::MAX));
        self.best_feature_of.clear();
        self.best_feature_of
            .resize(landmarks, (f32::INFINITY, usize::MAX));
        self.seen.clear();
        self.seen.resize(features, false);
        self.scanned = 0;
    }

    /// Of the features scanned, those whose nearest landmark passes the
    /// ratio test and (with `mutual`) has them as its own nearest of those
    /// scanned, in feature order, into `found`; and how many had a candidate
    /// and how many of those passed the ratio test.
    fn matches(&self, options: &FrameMatchOptions, found: &mut Vec<BestMatch>) -> (usize, usize) {
        let ratio = options.descriptors.ratio;
        let (mut with_candidates, mut ratio_passed) = (0, 0);
        found.clear();
        found.extend(
            (0..self.per_feature.len())
                .filter(|&fi| self.seen[fi])
                .filter_map(|fi| {
                    let (d1, d2, k) = self.per_feature[fi];
                    if k == usize::MAX {
                        return None;
                    }
                    with_candidates += 1;
                    // d1 >= ratio * d2 fails the ratio test (an infinite d2, a lone candidate, passes).
                    if d1 >= ratio * d2 {
                        return None;
                    }
                    ratio_passed += 1;
                    if options.descriptors.mutual && self.best_feature_of[k].1 != fi {
                        return None;
                    }
                    Some(BestMatch {
                        feature: fi,
                        k,
                        d1,
                        d2,
                    })
                }),
        );
        (with_candidates, ratio_passed)
    }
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
