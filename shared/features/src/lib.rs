//! Feature points of a gray image and their matching, through OpenCV 4.6.
//!
//! The map is built offline, so it can afford ASIFT (OpenCV's
//! `AffineFeature`, which simulates the views of a range of camera tilts
//! and runs a detector on each); in flight the detector must fit the tick,
//! so a frame uses the plain detector whose descriptors the map holds:
//! `asift` and `sift` maps match `sift` frames, `asift-orb` and `orb` maps
//! match `orb` frames, `akaze` matches `akaze`.
//!
//! Matching is brute force over the candidate descriptors (OpenCV's
//! `BFMatcher`, SIMD), with Lowe's ratio test on the two nearest and a
//! mutual check (the map descriptor's own nearest frame descriptor must be
//! the query), so that a correspondence is kept only when it is unambiguous
//! both ways.
#![deny(missing_docs)]

use std::str::FromStr;
use std::time::{Duration, Instant};

use nalgebra::Vector2;
use opencv::core::{self as cv, DMatch, KeyPoint, Mat, Ptr, Vector, CV_8UC1};
use opencv::features2d::{self, Feature2D};
use opencv::prelude::*;

/// Which detector and descriptor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DetectorKind {
    /// ORB: FAST corners, rotated BRIEF, 32-byte binary descriptors.
    Orb,
    /// SIFT: DoG blobs, 128 floats.
    Sift,
    /// AKAZE: nonlinear scale space, 61-byte binary descriptors.
    Akaze,
    /// ASIFT: `AffineFeature` over SIFT (map building only).
    Asift,
    /// `AffineFeature` over ORB (map building only).
    AsiftOrb,
}

impl DetectorKind {
    /// Every kind, in the order the benchmark reports them.
    pub const ALL: [DetectorKind; 5] = [
        DetectorKind::Orb,
        DetectorKind::Akaze,
        DetectorKind::Sift,
        DetectorKind::AsiftOrb,
        DetectorKind::Asift,
    ];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            DetectorKind::Orb => "orb",
            DetectorKind::Sift => "sift",
            DetectorKind::Akaze => "akaze",
            DetectorKind::Asift => "asift",
            DetectorKind::AsiftOrb => "asift-orb",
        }
    }

    /// The descriptor these features carry.
    pub fn family(self) -> DescriptorFamily {
        match self {
            DetectorKind::Orb | DetectorKind::AsiftOrb => DescriptorFamily::Orb,
            DetectorKind::Sift | DetectorKind::Asift => DescriptorFamily::Sift,
            DetectorKind::Akaze => DescriptorFamily::Akaze,
        }
    }

    /// The plain detector a frame uses against a map of this kind.
    pub fn in_flight(self) -> DetectorKind {
        match self {
            DetectorKind::Asift => DetectorKind::Sift,
            DetectorKind::AsiftOrb => DetectorKind::Orb,
            other => other,
        }
    }

    /// The stable code stored in map files.
    pub fn code(self) -> u8 {
        match self {
            DetectorKind::Orb => 1,
            DetectorKind::Sift => 2,
            DetectorKind::Akaze => 3,
            DetectorKind::Asift => 4,
            DetectorKind::AsiftOrb => 5,
        }
    }

    /// The kind of a stored code.
    pub fn from_code(code: u8) -> Option<Self> {
        DetectorKind::ALL.into_iter().find(|k| k.code() == code)
    }
}

impl FromStr for DetectorKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        DetectorKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                format!("unknown detector '{s}': expected orb, sift, akaze, asift or asift-orb")
            })
    }
}

/// The descriptor type: what can be matched against what.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DescriptorFamily {
    /// 32 bytes, Hamming distance.
    Orb,
    /// 128 floats, L2 distance.
    Sift,
    /// 61 bytes, Hamming distance.
    Akaze,
}

impl DescriptorFamily {
    /// Bytes per descriptor.
    pub fn bytes(self) -> usize {
        match self {
            DescriptorFamily::Orb => 32,
            DescriptorFamily::Sift => 128 * 4,
            DescriptorFamily::Akaze => 61,
        }
    }

    /// OpenCV's element type of a descriptor row.
    pub fn mat_type(self) -> i32 {
        match self {
            DescriptorFamily::Sift => cv::CV_32F,
            _ => cv::CV_8U,
        }
    }

    /// Elements per row.
    pub fn columns(self) -> i32 {
        match self {
            DescriptorFamily::Sift => 128,
            other => other.bytes() as i32,
        }
    }

    fn norm(self) -> i32 {
        match self {
            DescriptorFamily::Sift => cv::NORM_L2,
            _ => cv::NORM_HAMMING,
        }
    }
}

/// Why features could not be extracted or matched.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// OpenCV failed.
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    /// The image buffer does not match its size.
    #[error("image buffer holds {got} bytes, {width}x{height} needs {expected}")]
    ImageSize {
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        expected: usize,
        /// Width.
        width: usize,
        /// Height.
        height: usize,
    },
    /// Descriptors of different families cannot be matched.
    #[error("cannot match {query:?} descriptors against {train:?} descriptors")]
    FamilyMismatch {
        /// The frame's family.
        query: DescriptorFamily,
        /// The map's family.
        train: DescriptorFamily,
    },
}

/// Feature points of one image with their descriptors (one row each).
pub struct Features {
    /// Pixel positions, image coordinates (column, row).
    pub points: Vec<Vector2<f64>>,
    /// Detector responses (strength).
    pub responses: Vec<f32>,
    /// Descriptors, one row per point.
    pub descriptors: Mat,
    /// Their family.
    pub family: DescriptorFamily,
}

impl Features {
    /// No points, of `family`: a buffer for [`Detector::detect_into`].
    pub fn empty(family: DescriptorFamily) -> Self {
        Self::with_capacity(family, 0)
    }

    /// No points yet, room for `points` of `family`.
    pub fn with_capacity(family: DescriptorFamily, points: usize) -> Self {
        Self {
            points: Vec::with_capacity(points),
            responses: Vec::with_capacity(points),
            descriptors: Mat::default(),
            family,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Descriptor `i` as bytes.
    pub fn descriptor_bytes(&self, i: usize) -> opencv::Result<&[u8]> {
        let row = self.descriptors.row(i as i32)?;
        let bytes = self.family.bytes();
        // SAFETY of the slice: a row of a continuous Mat is `bytes` contiguous bytes
        // that live as long as `self.descriptors`.
        let ptr = row.data();
        Ok(unsafe { std::slice::from_raw_parts(ptr, bytes) })
    }
}

/// A detector with a feature limit and a per-frame time budget.
pub struct Detector {
    kind: DetectorKind,
    inner: Ptr<Feature2D>,
    max_features: usize,
    /// The limit asked for at creation: a time budget moves the limit
    /// below it, never above.
    configured_features: usize,
    budget: Option<Duration>,
    spread: Option<Grid>,
    /// Buffers kept from frame to frame.
    scratch: DetectScratch,
    /// Time of the last extraction.
    pub last_time: Duration,
}

/// What a [`Detector`] reuses from one frame to the next, so that a warm
/// detector allocates nothing on the Rust side (OpenCV's own buffers are
/// C++'s).
#[derive(Default)]
struct DetectScratch {
    /// The frame shrunk to the match resolution.
    small: Vec<u8>,
    /// Its size when the last frame was shrunk; `None` when it was not.
    small_size: Option<(usize, usize)>,
    shrink: Downscaler,
    /// Each candidate's grid cell and response.
    cells: Vec<(usize, f32)>,
    spread: CellSpread,
    /// Kept points, strongest first.
    order: Vec<usize>,
}

/// Candidates a spread detector finds per point it keeps.
const CANDIDATES_PER_POINT: usize = 2;

/// A grid of equal cells over the frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    /// Cells across.
    pub columns: usize,
    /// Cells down.
    pub rows: usize,
}

impl Grid {
    fn cells(&self) -> usize {
        self.columns * self.rows
    }

    fn cell(&self, x: f32, y: f32, width: usize, height: usize) -> usize {
        let c = ((x.max(0.0) as usize * self.columns) / width.max(1)).min(self.columns - 1);
        let r = ((y.max(0.0) as usize * self.rows) / height.max(1)).min(self.rows - 1);
        r * self.columns + c
    }
}

/// [`CellSpread::take`] into a new vector.
#[cfg(test)]
fn spread_over_cells(points: &[(usize, f32)], cells: usize, keep: usize) -> Vec<usize> {
    let mut spread = CellSpread::default();
    spread.take(points, cells, keep).to_vec()
}

/// The buffers of [`CellSpread::take`], kept between frames: flat, so that
/// they stop growing once they hold a frame's candidates.
#[derive(Default)]
struct CellSpread {
    /// Where each cell's points start in `members` (one more than cells).
    starts: Vec<usize>,
    /// Each cell's points not yet taken end here.
    ends: Vec<usize>,
    /// The points, cell by cell, each cell's weakest first.
    members: Vec<usize>,
    /// The points taken, in the order taken.
    order: Vec<usize>,
}

impl CellSpread {
    /// Room for `points` points over `cells` cells.
    fn reserve(&mut self, points: usize, cells: usize) {
        self.starts.reserve(cells + 1);
        self.ends.reserve(cells);
        self.members.reserve(points);
        self.order.reserve(points);
    }

    /// Indices of at most `keep` of the points `(cell, response)`, taken a
    /// cell at a time in turn, each cell's strongest first, until `keep` are
    /// taken or none are left: cells with few points give all they have, the
    /// rest share the remainder evenly.
    fn take(&mut self, points: &[(usize, f32)], cells: usize, keep: usize) -> &[usize] {
        // A counting sort by cell, then each cell by response.
        self.starts.clear();
        self.starts.resize(cells + 1, 0);
        for &(cell, _) in points {
            self.starts[cell + 1] += 1;
        }
        for c in 1..=cells {
            self.starts[c] += self.starts[c - 1];
        }
        self.ends.clear();
        self.ends.extend_from_slice(&self.starts[..cells]);
        self.members.clear();
        self.members.resize(points.len(), 0);
        for (i, &(cell, _)) in points.iter().enumerate() {
            self.members[self.ends[cell]] = i;
            self.ends[cell] += 1;
        }
        for c in 0..cells {
            // Weakest first, so that the strongest is taken from the end; ties
            // in index order, as a stable sort would leave them (an unstable
            // sort needs no scratch buffer).
            self.members[self.starts[c]..self.ends[c]]
                .sort_unstable_by(|&a, &b| points[a].1.total_cmp(&points[b].1).then(a.cmp(&b)));
        }
        self.order.clear();
        while self.order.len() < keep {
            let before = self.order.len();
            for c in 0..cells {
                if self.order.len() == keep {
                    break;
                }
                if self.ends[c] > self.starts[c] {
                    self.ends[c] -= 1;
                    self.order.push(self.members[self.ends[c]]);
                }
            }
            if self.order.len() == before {
                break;
            }
        }
        &self.order
    }
}

/// Scale between ORB's pyramid levels.
const ORB_SCALE_FACTOR: f64 = 1.2;

/// Where OpenCV's ORB keypoint `k` of a `width` x `height` image lies in
/// the image's pixels. ORB finds a point at integer pixel `x` of pyramid
/// level `o`, the image resized to `round(width / 1.2^o)` columns (so each
/// level pixel spans `r = width / columns` image pixels, and its centre is at
/// `(x + 0.5) r - 0.5`, OpenCV's `resize` convention), and reports `x 1.2^o`.
/// Uncorrected, a level-7 point lies 1.3 px up and to the left: 13 m on a
/// 10 m template, in the template's axes on the map side and in the camera's
/// on the frame side, so the two sides' offsets do not cancel.
fn orb_pixel(k: &KeyPoint, width: usize, height: usize) -> Vector2<f64> {
    let s = ORB_SCALE_FACTOR.powi(k.octave().max(0));
    let centre = |reported: f32, size: usize| {
        let span = size as f64 / (size as f64 / s).round().max(1.0);
        (reported as f64 / s + 0.5) * span - 0.5
    };
    Vector2::new(centre(k.pt().x, width), centre(k.pt().y, height))
}

fn create(kind: DetectorKind, max_features: usize) -> opencv::Result<Ptr<Feature2D>> {
    let n = max_features.min(i32::MAX as usize) as i32;
    let orb = |n: i32| {
        features2d::ORB::create(
            n,
            ORB_SCALE_FACTOR as f32,
            8,
            31,
            0,
            2,
            features2d::ORB_ScoreType::HARRIS_SCORE,
            31,
            8,
        )
    };
    // A contrast threshold of 0.01 instead of 0.04: aerial and satellite imagery is low in contrast.
    let sift = |n: i32| features2d::SIFT::create(n, 3, 0.01, 10.0, 1.6);
    Ok(match kind {
        DetectorKind::Orb => orb(n)?.into(),
        DetectorKind::Sift => sift(n)?.into(),
        DetectorKind::Akaze => features2d::AKAZE::create(
            features2d::AKAZE_DescriptorType::DESCRIPTOR_MLDB,
            0,
            3,
            0.001,
            4,
            4,
            features2d::KAZE_DiffusivityType::DIFF_PM_G2,
        )?
        .into(),
        // The affine simulations each get a share of the features.
        DetectorKind::Asift => features2d::AffineFeature::create(
            &sift((n / 8).max(100))?.into(),
            5,
            0,
            2f32.sqrt(),
            72.0,
        )?
        .into(),
        DetectorKind::AsiftOrb => features2d::AffineFeature::create(
            &orb((n / 8).max(100))?.into(),
            5,
            0,
            2f32.sqrt(),
            72.0,
        )?
        .into(),
    })
}

impl Detector {
    /// A detector keeping at most `max_features` points (the strongest).
    pub fn new(kind: DetectorKind, max_features: usize) -> Result<Self, FeatureError> {
        Ok(Self {
            kind,
            inner: create(kind, max_features)?,
            max_features,
            configured_features: max_features,
            budget: None,
            spread: None,
            scratch: DetectScratch::default(),
            last_time: Duration::ZERO,
        })
    }

    /// With a per-frame time budget: after a frame over budget the feature
    /// limit drops by 20%, after a frame under 70% of it it grows back by 10%
    /// up to the configured limit.
    pub fn with_budget(mut self, budget: Duration) -> Self {
        self.budget = Some(budget);
        self
    }

    /// Keeping points spread over a `grid` of the frame: the detector looks
    /// for `CANDIDATES_PER_POINT` times the limit, and the limit is filled a
    /// point per cell in turn, each cell's strongest first.
    pub fn with_spread(mut self, grid: Grid) -> Result<Self, FeatureError> {
        self.spread = Some(grid);
        self.inner = create(self.kind, self.candidates())?;
        Ok(self)
    }

    /// Grows the detector's buffers for frames of `width` x `height`
    /// shrunk to no less than `min_scale`, so that such frames never make
    /// them grow (the limit's candidates included).
    pub fn reserve_for(&mut self, width: usize, height: usize, min_scale: f64) {
        let pixels = width * height;
        let candidates = self
            .candidates()
            .max(self.configured_features * CANDIDATES_PER_POINT);
        let s = &mut self.scratch;
        s.small.reserve(pixels);
        s.cells.reserve(candidates);
        s.spread
            .reserve(candidates, self.spread.map_or(1, |g| g.cells()));
        s.order.reserve(candidates);
        // An output sample covers at most 1 / scale inputs and straddles one more.
        let per = (1.0 / min_scale.clamp(1e-3, 1.0)).ceil() as usize + 1;
        for (taps, n) in [(&mut s.shrink.cols, width), (&mut s.shrink.rows, height)] {
            taps.first.reserve(n);
            taps.weights.reserve(n * per);
        }
        s.shrink.tmp.reserve(pixels);
        s.shrink.row.reserve(width);
    }

    fn candidates(&self) -> usize {
        match self.spread {
            Some(_) => self.max_features * CANDIDATES_PER_POINT,
            None => self.max_features,
        }
    }

    /// The last frame as shrunk by [`Detector::detect_scaled_into`], with
    /// its width and height; `None` when it was detected at full size.
    pub fn shrunk(&self) -> Option<(&[u8], usize, usize)> {
        let (w, h) = self.scratch.small_size?;
        Some((&self.scratch.small[..w * h], w, h))
    }

    /// The kind.
    pub fn kind(&self) -> DetectorKind {
        self.kind
    }

    /// The current feature limit (moves under a time budget).
    pub fn feature_limit(&self) -> usize {
        self.max_features
    }

    /// Features of an image detected at `scale` (< 1 shrinks it first by area
    /// averaging), their positions given in the full image's pixels. Matching a
    /// frame finer than the map's template works better at the template's
    /// ground resolution: ORB's pyramid only goes coarser from the image it is
    /// given, and its descriptors change with scale.
    pub fn detect_scaled(
        &mut self,
        image: &[u8],
        width: usize,
        height: usize,
        scale: f64,
    ) -> Result<Features, FeatureError> {
        let mut out = Features::empty(self.kind.family());
        self.detect_scaled_into(image, width, height, scale, &mut out)?;
        Ok(out)
    }

    /// [`Detector::detect_scaled`] into `out`, whose buffers are reused: a
    /// stage that keeps one `Features` allocates nothing here once warm.
    pub fn detect_scaled_into(
        &mut self,
        image: &[u8],
        width: usize,
        height: usize,
        scale: f64,
        out: &mut Features,
    ) -> Result<(), FeatureError> {
        self.scratch.small_size = None;
        if !(scale > 0.0 && scale < 0.95) {
            return self.detect_into(image, width, height, out);
        }
        let mut small = std::mem::take(&mut self.scratch.small);
        let shrunk = self
            .scratch
            .shrink
            .shrink(image, width, height, scale, &mut small);
        let detected = shrunk.and_then(|(w, h)| {
            self.detect_into(&small, w, h, out)?;
            Ok((w, h))
        });
        self.scratch.small = small;
        let (w, h) = detected?;
        self.scratch.small_size = Some((w, h));
        let (sx, sy) = (width as f64 / w as f64, height as f64 / h as f64);
        for p in &mut out.points {
            p.x = (p.x + 0.5) * sx - 0.5;
            p.y = (p.y + 0.5) * sy - 0.5;
        }
        Ok(())
    }

    /// Features of an 8-bit gray image, `width * height` bytes row-major.
    pub fn detect(
        &mut self,
        image: &[u8],
        width: usize,
        height: usize,
    ) -> Result<Features, FeatureError> {
        let mut out = Features::empty(self.kind.family());
        self.detect_into(image, width, height, &mut out)?;
        Ok(out)
    }

    /// [`Detector::detect`] into `out`, reusing its buffers.
    pub fn detect_into(
        &mut self,
        image: &[u8],
        width: usize,
        height: usize,
        out: &mut Features,
    ) -> Result<(), FeatureError> {
        check_image_size(image, width, height)?;
        let start = Instant::now();
        let mat = Mat::new_rows_cols_with_data(height as i32, width as i32, image)?;
        debug_assert_eq!(mat.typ(), CV_8UC1);
        let mut keypoints: Vector<KeyPoint> = Vector::new();
        let mut descriptors = Mat::default();
        if let Some(grid) = self.spread {
            // Descriptors only of the points kept: the candidates cost their
            // detection alone.
            let mut found: Vector<KeyPoint> = Vector::new();
            self.inner.detect(&mat, &mut found, &cv::no_array())?;
            let cells = &mut self.scratch.cells;
            cells.clear();
            cells.extend(
                found
                    .iter()
                    .map(|k| (grid.cell(k.pt().x, k.pt().y, width, height), k.response())),
            );
            let taken = self
                .scratch
                .spread
                .take(cells, grid.cells(), self.max_features);
            for &i in taken {
                keypoints.push(found.get(i)?);
            }
            self.inner.compute(&mat, &mut keypoints, &mut descriptors)?;
        } else {
            self.inner.detect_and_compute(
                &mat,
                &cv::no_array(),
                &mut keypoints,
                &mut descriptors,
                false,
            )?;
        }
        // Keep the strongest `max_features` (SIFT and AKAZE ignore or lack a
        // limit); ties in index order, as a stable sort would leave them.
        let order = &mut self.scratch.order;
        order.clear();
        order.extend(0..keypoints.len());
        if order.len() > self.max_features {
            order.sort_unstable_by(|&a, &b| {
                let (ra, rb) = (
                    keypoints.get(a).map_or(0.0, |k| k.response()),
                    keypoints.get(b).map_or(0.0, |k| k.response()),
                );
                rb.total_cmp(&ra).then(a.cmp(&b))
            });
            order.truncate(self.max_features);
        }
        let family = self.kind.family();
        let mut kept = Mat::new_rows_cols_with_default(
            order.len() as i32,
            family.columns(),
            family.mat_type(),
            cv::Scalar::all(0.0),
        )?;
        let (points, responses) = (&mut out.points, &mut out.responses);
        points.clear();
        responses.clear();
        for (row, &i) in order.iter().enumerate() {
            let k = keypoints.get(i)?;
            points.push(match self.kind {
                DetectorKind::Orb => orb_pixel(&k, width, height),
                _ => Vector2::new(k.pt().x as f64, k.pt().y as f64),
            });
            responses.push(k.response());
            let src = descriptors.row(i as i32)?;
            let mut dst = kept.row_mut(row as i32)?;
            src.copy_to(&mut dst)?;
        }
        self.last_time = start.elapsed();
        if let Some(budget) = self.budget {
            if self.last_time > budget && self.max_features > 100 {
                self.set_limit(self.max_features * 4 / 5)?;
            } else if self.last_time.as_secs_f64() < 0.7 * budget.as_secs_f64() {
                let grown = (self.max_features * 11 / 10 + 1).min(self.configured_features);
                self.set_limit(grown)?;
            }
        }
        out.descriptors = kept;
        out.family = family;
        Ok(())
    }

    fn set_limit(&mut self, n: usize) -> opencv::Result<()> {
        if n != self.max_features {
            self.max_features = n;
            if matches!(self.kind, DetectorKind::Orb) {
                self.inner = create(self.kind, self.candidates())?;
            }
        }
        Ok(())
    }
}

/// A descriptor match between a query (frame) row and a train (map) row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DescriptorMatch {
    /// Row of the query descriptors.
    pub query: usize,
    /// Row of the train descriptors.
    pub train: usize,
    /// Descriptor distance.
    pub distance: f32,
    /// Nearest over second-nearest distance (lower is more distinctive).
    pub ratio: f32,
}

/// Ratio test and mutual check settings.
#[derive(Clone, Copy, Debug)]
pub struct MatchOptions {
    /// Keep a match when nearest / second nearest is below this (Lowe: 0.8).
    pub ratio: f32,
    /// Require the train row's nearest query row to be the query row.
    pub mutual: bool,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            mutual: true,
        }
    }
}

/// Matches `query` rows against `train` rows of the same family.
pub fn match_descriptors(
    query: &Mat,
    query_family: DescriptorFamily,
    train: &Mat,
    train_family: DescriptorFamily,
    options: &MatchOptions,
) -> Result<Vec<DescriptorMatch>, FeatureError> {
    if query_family != train_family {
        return Err(FeatureError::FamilyMismatch {
            query: query_family,
            train: train_family,
        });
    }
    if query.rows() == 0 || train.rows() < 2 {
        return Ok(Vec::new());
    }
    let matcher = features2d::BFMatcher::create(query_family.norm(), false)?;
    let mut knn: Vector<Vector<DMatch>> = Vector::new();
    matcher.knn_train_match(query, train, &mut knn, 2, &cv::no_array(), false)?;
    let reverse_best: Option<Vec<i32>> = if options.mutual {
        let mut back: Vector<DMatch> = Vector::new();
        matcher.train_match(train, query, &mut back, &cv::no_array())?;
        let mut best = vec![-1; train.rows() as usize];
        for m in back.iter() {
            best[m.query_idx as usize] = m.train_idx;
        }
        Some(best)
    } else {
        None
    };
    let mut out = Vec::new();
    for pair in knn.iter() {
        if pair.len() < 2 {
            continue;
        }
        let (a, b) = (pair.get(0)?, pair.get(1)?);
        let ratio = if b.distance > 0.0 {
            a.distance / b.distance
        } else {
            1.0
        };
        if ratio >= options.ratio {
            continue;
        }
        if let Some(best) = &reverse_best {
            if best[a.train_idx as usize] != a.query_idx {
                continue;
            }
        }
        out.push(DescriptorMatch {
            query: a.query_idx as usize,
            train: a.train_idx as usize,
            distance: a.distance,
            ratio,
        });
    }
    Ok(out)
}

/// The input samples each output sample of a 1-D area resampling covers:
/// `per` consecutive ones from a first, with weights summing to one
/// (unused taps weigh nothing).
#[derive(Default)]
struct Taps {
    /// Input and output lengths they were made for.
    n_in: usize,
    n_out: usize,
    per: usize,
    first: Vec<usize>,
    weights: Vec<f32>,
}

impl Taps {
    /// Makes the taps for `n_in` inputs to `n_out` outputs, unless they
    /// are already those (the buffers are reused).
    fn prepare(&mut self, n_in: usize, n_out: usize) {
        if self.n_in == n_in && self.n_out == n_out && !self.first.is_empty() {
            return;
        }
        let step = n_in as f64 / n_out as f64;
        // An output spans `step` inputs and straddles at most one more.
        let per = step.ceil() as usize + 1;
        (self.n_in, self.n_out, self.per) = (n_in, n_out, per);
        self.first.clear();
        self.weights.clear();
        self.weights.resize(n_out * per, 0.0);
        for o in 0..n_out {
            let (a, b) = (o as f64 * step, (o + 1) as f64 * step);
            let first = a.floor() as usize;
            let w = &mut self.weights[o * per..(o + 1) * per];
            let mut i = first;
            while (i as f64) < b && i < n_in && i - first < per {
                let cover = (b.min(i as f64 + 1.0) - a.max(i as f64)) / step;
                w[i - first] = cover.max(0.0) as f32;
                i += 1;
            }
            self.first.push(first);
        }
    }

    fn of(&self, o: usize) -> (usize, &[f32]) {
        (
            self.first[o],
            &self.weights[o * self.per..(o + 1) * self.per],
        )
    }
}

/// An error unless `image` holds `width * height` bytes.
fn check_image_size(image: &[u8], width: usize, height: usize) -> Result<(), FeatureError> {
    if image.len() != width * height {
        return Err(FeatureError::ImageSize {
            got: image.len(),
            expected: width * height,
            width,
            height,
        });
    }
    Ok(())
}

/// Area-averaging shrink ([`downscale`]) that keeps its taps and
/// intermediate rows from one frame to the next.
#[derive(Default)]
struct Downscaler {
    cols: Taps,
    rows: Taps,
    /// The image with its columns shrunk, as floats.
    tmp: Vec<f32>,
    row: Vec<f32>,
}

impl Downscaler {
    /// [`downscale`] into `out`: the shrunk image's size.
    fn shrink(
        &mut self,
        image: &[u8],
        width: usize,
        height: usize,
        scale: f64,
        out: &mut Vec<u8>,
    ) -> Result<(usize, usize), FeatureError> {
        check_image_size(image, width, height)?;
        let w = ((width as f64 * scale).round() as usize).max(1);
        let h = ((height as f64 * scale).round() as usize).max(1);
        self.cols.prepare(width, w);
        self.rows.prepare(height, h);
        let (cols, rows) = (&self.cols, &self.rows);
        // Columns first, into f32 rows, then rows.
        let tmp = &mut self.tmp;
        tmp.clear();
        tmp.resize(w * height, 0.0);
        for (src, dst) in image.chunks_exact(width).zip(tmp.chunks_exact_mut(w)) {
            for (x, d) in dst.iter_mut().enumerate() {
                let (first, weights) = cols.of(x);
                let mut v = 0.0;
                for (k, &c) in weights.iter().enumerate() {
                    v += src[(first + k).min(width - 1)] as f32 * c;
                }
                *d = v;
            }
        }
        out.clear();
        out.resize(w * h, 0);
        let row = &mut self.row;
        row.clear();
        row.resize(w, 0.0);
        for (y, dst) in out.chunks_exact_mut(w).enumerate() {
            let (first, weights) = rows.of(y);
            row.fill(0.0);
            for (k, &c) in weights.iter().enumerate() {
                let src = &tmp[(first + k).min(height - 1) * w..][..w];
                for (r, &t) in row.iter_mut().zip(src) {
                    *r += t * c;
                }
            }
            for (d, &v) in dst.iter_mut().zip(row.iter()) {
                // Half away from zero, as `f32::round` (v >= 0; the difference is exact).
                let whole = v.min(255.0) as u32;
                *d = (whole + (v - whole as f32 >= 0.5) as u32).min(255) as u8;
            }
        }
        Ok((w, h))
    }
}

/// Shrinks an 8-bit gray image by `scale` (0 < scale <= 1) with area
/// averaging: every output pixel is the mean of the input area it covers,
/// partial pixels weighted by their covered fraction. Returns the image and
/// its size.
pub fn downscale(
    image: &[u8],
    width: usize,
    height: usize,
    scale: f64,
) -> Result<(Vec<u8>, usize, usize), FeatureError> {
    let mut out = Vec::new();
    let (w, h) = Downscaler::default().shrink(image, width, height, scale, &mut out)?;
    Ok((out, w, h))
}

#[cfg(test)]
mod downscale_tests {
    use super::downscale;

    #[test]
    fn area_downscale_keeps_the_mean_and_halves_exactly() {
        let (w, h) = (64, 48);
        let image: Vec<u8> = (0..w * h).map(|i| ((i * 37) % 251) as u8).collect();
        let (half, hw, hh) = downscale(&image, w, h, 0.5).unwrap();
        assert_eq!((hw, hh), (32, 24));
        // Each output pixel of a 2x shrink is the mean of its 2x2 block.
        let block = |x: usize, y: usize| {
            let s: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .map(|(dx, dy)| image[(2 * y + dy) * w + 2 * x + dx] as u32)
                .sum();
            (s as f32 / 4.0).round() as u8
        };
        // One gray level for the f32 weights' rounding; with weights of 0.5
        // every sum here is exact, so the two agree exactly in practice.
        for y in 0..hh {
            for x in 0..hw {
                assert!((half[y * hw + x] as i32 - block(x, y) as i32).abs() <= 1);
            }
        }
        let (small, sw, sh) = downscale(&image, w, h, 0.63).unwrap();
        let mean = |v: &[u8]| v.iter().map(|&p| p as f64).sum::<f64>() / v.len() as f64;
        assert_eq!((sw, sh), (40, 30));
        // Area weights keep the mean (up to f32 weight rounding); rounding
        // each output pixel to an integer moves it by at most 0.5.
        assert!((mean(&small) - mean(&image)).abs() < 1.0);
    }

    /// The direct definition, output pixel by output pixel: the covered
    /// input area's weighted sum, rows of columns, rounded half away.
    fn direct(image: &[u8], width: usize, height: usize, w: usize, h: usize) -> Vec<u8> {
        let spans = |n_in: usize, n_out: usize, o: usize| {
            let step = n_in as f64 / n_out as f64;
            let (a, b) = (o as f64 * step, (o + 1) as f64 * step);
            (a.floor() as usize..n_in)
                .take_while(|&i| (i as f64) < b)
                .map(|i| (i, ((b.min(i as f64 + 1.0) - a.max(i as f64)) / step) as f32))
                .collect::<Vec<_>>()
        };
        let mut out = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let v: f32 = spans(height, h, y)
                    .iter()
                    .map(|&(r, cr)| {
                        let row: f32 = spans(width, w, x)
                            .iter()
                            .map(|&(c, cc)| image[r * width + c] as f32 * cc)
                            .sum();
                        row * cr
                    })
                    .sum();
                out[y * w + x] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    #[test]
    fn every_scale_gives_the_direct_area_average_exactly() {
        let (w, h) = (97, 61);
        let image: Vec<u8> = (0..w * h).map(|i| ((i * 89 + i / 7) % 256) as u8).collect();
        for scale in [0.917, 0.75, 0.5, 0.4, 0.33, 0.1] {
            let (small, sw, sh) = downscale(&image, w, h, scale).unwrap();
            assert_eq!(small, direct(&image, w, h, sw, sh), "scale {scale}");
        }
    }
}

#[cfg(test)]
mod spread_tests {
    use super::{spread_over_cells, Grid};

    #[test]
    fn each_cell_gives_its_strongest_in_turn() {
        // Cell 0 has four strong points, cell 1 one weak, cell 2 two.
        let points = [
            (0, 9.0),
            (0, 8.0),
            (0, 7.0),
            (0, 6.0),
            (1, 0.5),
            (2, 2.0),
            (2, 3.0),
        ];
        assert_eq!(spread_over_cells(&points, 3, 3), vec![0, 4, 6]);
        // Cell 1 runs out; the others share the rest, strongest first.
        assert_eq!(spread_over_cells(&points, 3, 6), vec![0, 4, 6, 1, 5, 2]);
        // Asked for more than there are: all of them, once.
        let mut all = spread_over_cells(&points, 3, 100);
        all.sort_unstable();
        assert_eq!(all, (0..points.len()).collect::<Vec<_>>());
    }

    #[test]
    fn grid_cells_cover_the_frame_edge_to_edge() {
        let g = Grid {
            columns: 16,
            rows: 12,
        };
        assert_eq!(g.cell(0.0, 0.0, 640, 480), 0);
        assert_eq!(g.cell(39.9, 0.0, 640, 480), 0);
        assert_eq!(g.cell(40.0, 0.0, 640, 480), 1);
        assert_eq!(g.cell(639.7, 479.6, 640, 480), 16 * 12 - 1);
        // Points just outside (ORB keeps a border, but refinement may not) clamp.
        assert_eq!(g.cell(-0.4, 480.2, 640, 480), 11 * 16);
    }
}

#[cfg(test)]
mod orb_position_tests {
    use super::{Detector, DetectorKind, Grid};
    use opencv::prelude::MatTraitConst;

    /// A textured 640x480 image: overlapping bright and dark discs of many
    /// sizes (corners at every scale), from a fixed linear congruential draw.
    fn texture(w: usize, h: usize) -> Vec<u8> {
        let mut state = 12345u64;
        let mut draw = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as f64 / (1u64 << 31) as f64
        };
        let mut image = vec![128f64; w * h];
        for _ in 0..600 {
            let (cx, cy, r, v) = (
                draw() * w as f64,
                draw() * h as f64,
                2.0 + draw() * 25.0,
                draw() * 160.0 - 80.0,
            );
            let (x0, x1) = ((cx - r).max(0.0) as usize, ((cx + r) as usize + 1).min(w));
            let (y0, y1) = ((cy - r).max(0.0) as usize, ((cy + r) as usize + 1).min(h));
            for y in y0..y1 {
                for x in x0..x1 {
                    if (x as f64 - cx).hypot(y as f64 - cy) < r {
                        image[y * w + x] += v;
                    }
                }
            }
        }
        image.iter().map(|&p| p.clamp(0.0, 255.0) as u8).collect()
    }

    /// The same corner seen in the image and in the image turned by 180
    /// degrees must come out at the same place. ORB reports a point of
    /// pyramid level `o` at `x 1.2^o`, offset by `(1.2^o - 1) / 2` px towards
    /// the origin in both images, so uncorrected the pairs disagree by
    /// `1.2^o - 1` px (0.44 px at level 2, 2.6 px at level 7).
    #[test]
    fn orb_points_are_where_the_corner_is_at_every_pyramid_level() {
        let (w, h) = (640, 480);
        let image = texture(w, h);
        let turned: Vec<u8> = image.iter().rev().copied().collect();
        let mut detector = Detector::new(DetectorKind::Orb, 3000).unwrap();
        let a = detector.detect(&image, w, h).unwrap();
        let b = detector.detect(&turned, w, h).unwrap();
        // Pairs: the same Harris response (it is symmetric under the turn)
        // within 4 px of the turned-back position.
        let mut offsets = Vec::new();
        for (i, p) in a.points.iter().enumerate() {
            for (j, q) in b.points.iter().enumerate() {
                let back = nalgebra::Vector2::new((w - 1) as f64 - q.x, (h - 1) as f64 - q.y);
                let same = (a.responses[i] - b.responses[j]).abs() <= 1e-4 * a.responses[i].abs();
                if same && (back - p).norm() < 4.0 {
                    offsets.push(back - p);
                }
            }
        }
        assert!(offsets.len() > 300, "{} pairs", offsets.len());
        let n = offsets.len() as f64;
        let mean = offsets.iter().sum::<nalgebra::Vector2<f64>>() / n;
        // Uncorrected the mean is 0.8-0.9 px per axis over the mix of levels;
        // cv::resize's rounding of level sizes leaves well under 0.1 px.
        assert!(mean.norm() < 0.1, "mean offset {mean:?} over {n} pairs");
    }

    /// Spread points reach the frame's weak corners: with the right half at
    /// half the contrast, the 800 strongest points all lie in the left half
    /// (65 of 192 cells), the spread ones reach into the right (101 cells,
    /// 29 points there), as far as the twice as many candidates go.
    #[test]
    fn spread_points_fill_the_cells_a_plain_detector_leaves_empty() {
        let (w, h) = (640, 480);
        let mut image = texture(w, h);
        // Low contrast on the right half: its corners are weak.
        for y in 0..h {
            for x in w / 2..w {
                let p = &mut image[y * w + x];
                *p = (128 + (*p as i32 - 128) / 2) as u8;
            }
        }
        let grid = Grid {
            columns: 16,
            rows: 12,
        };
        let occupied = |f: &super::Features| {
            let mut cells = [false; 192];
            for p in &f.points {
                cells[grid.cell(p.x as f32, p.y as f32, w, h)] = true;
            }
            cells.iter().filter(|&&c| c).count()
        };
        let plain = Detector::new(DetectorKind::Orb, 800)
            .unwrap()
            .detect(&image, w, h)
            .unwrap();
        let spread = Detector::new(DetectorKind::Orb, 800)
            .unwrap()
            .with_spread(grid)
            .unwrap()
            .detect(&image, w, h)
            .unwrap();
        assert!(
            spread.len() >= 790 && spread.len() <= 800,
            "{} points",
            spread.len()
        );
        assert_eq!(spread.descriptors.rows() as usize, spread.len());
        let right = |f: &super::Features| f.points.iter().filter(|p| p.x >= (w / 2) as f64).count();
        let (a, b) = (occupied(&plain), occupied(&spread));
        let (ra, rb) = (right(&plain), right(&spread));
        assert!(
            b >= a + 25 && ra < 5 && rb >= 20,
            "cells with points: plain {a}, spread {b} of 192; right half {ra} and {rb}"
        );
    }
}

#[cfg(test)]
mod budget_tests {
    use super::{Detector, DetectorKind};
    use std::time::Duration;

    /// A 320x240 image of random-looking blocks: corners everywhere.
    fn blocks() -> Vec<u8> {
        (0..320 * 240)
            .map(|i: usize| {
                let (x, y) = (i % 320 / 8, i / 320 / 8);
                ((x * 37 + y * 91 + x * y * 13) % 251) as u8
            })
            .collect()
    }

    #[test]
    fn a_time_budget_lowers_the_limit_and_never_raises_it_past_the_configured_one() {
        let image = blocks();
        // A budget no frame can miss: the limit stays where it was set.
        let mut roomy = Detector::new(DetectorKind::Orb, 500)
            .unwrap()
            .with_budget(Duration::from_secs(3600));
        for _ in 0..5 {
            roomy.detect(&image, 320, 240).unwrap();
        }
        assert_eq!(roomy.feature_limit(), 500);
        // A budget every frame misses: 20% less a frame, down to about 100.
        let mut tight = Detector::new(DetectorKind::Orb, 500)
            .unwrap()
            .with_budget(Duration::from_nanos(1));
        tight.detect(&image, 320, 240).unwrap();
        assert_eq!(tight.feature_limit(), 400);
        for _ in 0..10 {
            tight.detect(&image, 320, 240).unwrap();
        }
        assert!(tight.feature_limit() <= 100, "{}", tight.feature_limit());
    }
}
