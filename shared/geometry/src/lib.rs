//! Geometry of the camera-to-map fix: the pinhole camera, two P3P solvers,
//! RANSAC, Levenberg-Marquardt refinement and the prediction gate.
//!
//! The paper (Karpenko et al. 2015, sec. 2 and 5) estimates the camera pose
//! `r' = A (r - b)` from feature points matched to 3D landmarks. This crate is
//! that estimator, written so each part can be tested alone:
//!
//! - [`camera`] and [`pose`]: the conventions of docs/design.md.
//! - [`p3p_karpenko`] (the paper's bisection method) and [`p3p_lambda_twist`]
//!   (closed form), behind one calling shape in [`p3p`].
//! - [`ransac`]: RANSAC generic over an [`ransac::Estimator`], tested with an
//!   integer model; [`absolute_pose`] is the small adapter for poses. For
//!   high outlier ratios: [`sprt`] (early rejection of bad models, Chum and
//!   Matas), [`prosac`] (progressive sampling by match quality) and
//!   [`score_lanes`] (verification in f64/f32 vector lanes).
//! - [`refine`]: LM on the reprojection error, with the fix's covariance.
//! - [`crb`]: the Cramér-Rao bound of a fix's centre from its inliers at the true pose.
//! - [`gate`]: the section 5 gate against the filter's prediction.
//!
//! Nothing here panics on bad input: [`estimate_pose`] returns a
//! [`PoseError`] that names the problem.
#![deny(missing_docs)]

pub mod absolute_pose;
pub mod bearings;
pub mod camera;
pub mod crb;
pub mod error;
pub mod gate;
pub mod p3p;
pub mod p3p_karpenko;
pub mod p3p_lambda_twist;
pub mod pose;
pub mod prosac;
pub mod ransac;
pub mod refine;
pub mod score_lanes;
pub mod sprt;

pub use absolute_pose::{estimate_pose, estimate_pose_ranked, PoseFix, PoseOptions, PoseWorkspace};
pub use bearings::{fix_bearings, tangent_sigmas, BearingPicker, FixBearing, FixNoise};
pub use camera::{azimuth_elevation, PinholeCamera};
pub use crb::{centre_bound, CentreBound};
pub use error::PoseError;
pub use gate::PosePrior;
pub use p3p::P3pSolver;
pub use pose::CameraPose;
pub use ransac::{RansacOptions, Sampling};
pub use refine::RefineOptions;
pub use score_lanes::Scoring;
pub use sprt::SprtOptions;
