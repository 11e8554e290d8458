//! Peers of lodestar's algorithms (OpenCV, PoseLib), called on lodestar's data
//! types, so that a benchmark or a cross-check runs both on identical input.
#![deny(missing_docs)]

pub mod opencv_peer;
pub mod pose_vs_poselib;
pub mod poselib_peer;
pub mod pyvenv;
pub mod timing;
