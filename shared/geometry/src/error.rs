//! Why a pose could not be estimated.

use thiserror::Error;

/// The failure of [`crate::estimate_pose`]. Every case names what was wrong,
/// so that a caller can report it without knowing the algorithm.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum PoseError {
    /// Fewer than the three correspondences a P3P sample needs.
    #[error("too few correspondences: {given} given, at least 3 are needed")]
    TooFewCorrespondences {
        /// How many were given.
        given: usize,
    },
    /// The pixel and world-point lists have different lengths.
    #[error("{pixels} pixels but {points} world points: the lists must pair up")]
    LengthMismatch {
        /// Number of pixels.
        pixels: usize,
        /// Number of world points.
        points: usize,
    },
    /// The match-quality list does not pair up with the pixels.
    #[error("{quality} match qualities but {pixels} pixels: the lists must pair up")]
    QualityLength {
        /// Number of qualities.
        quality: usize,
        /// Number of pixels.
        pixels: usize,
    },
    /// A NaN or infinite coordinate.
    #[error("correspondence {index}: {what} is not finite")]
    NonFinite {
        /// Index of the correspondence.
        index: usize,
        /// Which part: "pixel", "world point" or "match quality".
        what: &'static str,
    },
    /// The camera intrinsics are not usable.
    #[error("invalid camera: focal lengths must be positive and all intrinsics finite")]
    InvalidCamera,
    /// An option is outside its range.
    #[error("invalid option {name}: {reason}")]
    InvalidOption {
        /// The option's name.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The prediction (pose prior) is not usable.
    #[error("invalid prior: {reason}")]
    InvalidPrior {
        /// What is wrong with it.
        reason: String,
    },
    /// The prediction gate left fewer than three correspondences.
    #[error("the prediction gate kept {kept} of {total} correspondences, fewer than 3")]
    TooFewAfterGate {
        /// Correspondences inside the gate.
        kept: usize,
        /// Correspondences before the gate.
        total: usize,
    },
    /// Every sample drawn was degenerate (coincident or collinear points, equal rays).
    #[error("degenerate configuration: all {samples} samples were collinear or coincident")]
    Degenerate {
        /// Samples drawn.
        samples: usize,
    },
    /// No pose had enough inliers.
    #[error("no consensus: best pose has {best_inliers} inliers, {required} required ({iterations} iterations)")]
    NoConsensus {
        /// Inliers of the best pose found (0 when no sample gave a pose).
        best_inliers: usize,
        /// Inliers required for a fix.
        required: usize,
        /// RANSAC iterations run.
        iterations: usize,
    },
    /// The fix is too far from the prediction to be believed (paper sec. 5).
    #[error("fix contradicts the prediction: Mahalanobis² {mahalanobis_sq:.1} over the {threshold:.1} gate")]
    ContradictsPrediction {
        /// Squared Mahalanobis distance of the fix's centre from the predicted one.
        mahalanobis_sq: f64,
        /// The chi-square threshold it exceeded.
        threshold: f64,
    },
}
