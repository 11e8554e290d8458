//! The UAV's flight: the discrete motion model of the paper's eq. 2, a
//! reference trajectory generator, and the camera attitude that follows the
//! flight.
//!
//! State `X = (X, Y, Z, Vx, Vy, Vz)` in the local world frame (x east, y
//! north, z up, metres); controls are accelerations; the perturbation `W`
//! (turbulence and autopilot error) enters the velocity rows.
#![deny(missing_docs)]

pub mod attitude;
pub mod dynamics;
pub mod reference;

pub use attitude::camera_pose_from_flight;
pub use dynamics::{AccelerationLimits, MotionModel, TrueUav};
pub use reference::{ReferencePoint, ReferenceTrajectory};

/// Position and velocity, `(X, Y, Z, Vx, Vy, Vz)`.
pub type State = nalgebra::Vector6<f64>;
