//! What lodestar tells an autopilot over MAVLink.
//!
//! The filter's estimate (local metres, x east, y north, z up; its 6x6
//! covariance) becomes the messages two autopilots take from an external
//! navigation source:
//!
//! - `GPS_INPUT` for ArduPilot (`GPS_TYPE 14`, [`encode::gps_input`]):
//!   WGS 84 latitude and longitude through the world's CRS (GDAL OSR / PROJ,
//!   `lodestar_world::geo::GeoFrame`, never a hand-written projection), NED
//!   velocity, accuracies from the covariance, a 3D fix only while the filter's
//!   newest fix is recent, GPS time of the frame's capture.
//! - `ODOMETRY` for PX4 (EKF2 external vision, [`encode::odometry`]):
//!   `MAV_FRAME_LOCAL_NED` position and velocity with the covariance's upper
//!   triangles, `MAV_ESTIMATOR_TYPE_VIO`.
//! - `HEARTBEAT` ([`encode::heartbeat`]): an onboard component with its own
//!   system and component ids.
//!
//! [`link::Link`] sends them from a thread of its own through a bounded queue
//! that drops its oldest message when full, so the caller (the bridge's bus
//! loop) never waits on a socket; a failed connection or write is counted and
//! retried with an exponential back-off.

#![deny(missing_docs)]

pub mod encode;
pub mod link;
pub mod time;

pub use encode::{EncodeError, Encoder};
pub use link::{Kind, Link, LinkStats, Outgoing};
/// The mavlink crate itself (its parser reads a recorded stream back).
pub use mavlink;
/// The MAVLink dialect lodestar speaks (ardupilotmega, which includes common).
pub use mavlink::dialects::ardupilotmega as dialect;
