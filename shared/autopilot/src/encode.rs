//! The filter's estimate as MAVLink messages.
//!
//! lodestar's local frame is x east, y north, z up (docs/design.md); MAVLink's
//! local frame is NED: north = y, east = x, down = -z. A covariance goes
//! across the same way, `P_ned = T P Tᵀ` with `T` that permutation and sign.

use lodestar_messages::EstimateMsg;
use lodestar_world::geo::{GeoError, GeoFrame};

use crate::dialect::{
    GpsFixType, GpsInputIgnoreFlags, MavAutopilot, MavEstimatorType, MavFrame, MavModeFlag,
    MavState, MavType, GPS_INPUT_DATA, HEARTBEAT_DATA, ODOMETRY_DATA,
};
use crate::time::gps_week;

/// A GNSS receiver's typical user range error, m: a dilution of precision is
/// an accuracy over it, so the HDOP and VDOP sent are those a receiver as
/// accurate as the filter would report (ArduPilot checks HDOP before it
/// trusts a GPS).
pub const GNSS_UERE_M: f64 = 5.0;

/// Why an estimate could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// The estimate's position does not convert to WGS 84 through the world's CRS.
    #[error("estimate of tick {tick} at ({x}, {y}) m: {source}")]
    Geo {
        /// The estimate's tick.
        tick: u64,
        /// Local east, m.
        x: f64,
        /// Local north, m.
        y: f64,
        /// PROJ's complaint.
        #[source]
        source: GeoError,
    },
    /// The latitude or longitude is outside its range (a position far off the world).
    #[error("estimate of tick {tick}: latitude {lat}, longitude {lon} out of range")]
    OutOfRange {
        /// The estimate's tick.
        tick: u64,
        /// Degrees.
        lat: f64,
        /// Degrees.
        lon: f64,
    },
}

/// Local ENU index of each NED axis, and its sign.
const NED_OF_ENU: [(usize, f64); 3] = [(1, 1.0), (0, 1.0), (2, -1.0)];

/// `v` (ENU) in NED.
pub fn ned(v: [f64; 3]) -> [f64; 3] {
    NED_OF_ENU.map(|(i, s)| s * v[i])
}

/// The 3x3 block of `p` starting at `offset` (0: position, 3: velocity), in NED.
pub fn ned_block(p: &[[f64; 6]; 6], offset: usize) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (r, &(i, si)) in NED_OF_ENU.iter().enumerate() {
        for (c, &(j, sj)) in NED_OF_ENU.iter().enumerate() {
            out[r][c] = si * sj * p[offset + i][offset + j];
        }
    }
    out
}

/// The upper triangle (21 numbers, row-major) of a 6x6 covariance whose first
/// three states are `block` and whose last three are unknown (NaN): what
/// ODOMETRY's `pose_covariance` and `velocity_covariance` hold.
pub fn upper_triangle(block: &[[f64; 3]; 3]) -> [f32; 21] {
    let mut out = [f32::NAN; 21];
    for (r, row) in block.iter().enumerate() {
        // Row r of the triangle starts after 6 + 5 + ... + (7 - r) entries.
        let start = 6 * r - r * r.saturating_sub(1) / 2;
        for (c, v) in row.iter().enumerate().skip(r) {
            out[start + c - r] = *v as f32;
        }
    }
    out
}

/// Horizontal, vertical and speed accuracy (1 sigma), m and m/s, of a
/// covariance: the horizontal one is the radial (DRMS) error
/// `sqrt(Pxx + Pyy)`, the vertical one `sqrt(Pzz)`, the speed one
/// `sqrt(Pvx + Pvy + Pvz)`.
pub fn accuracies(p: &[[f64; 6]; 6]) -> (f64, f64, f64) {
    (
        (p[0][0] + p[1][1]).max(0.0).sqrt(),
        p[2][2].max(0.0).sqrt(),
        (p[3][3] + p[4][4] + p[5][5]).max(0.0).sqrt(),
    )
}

/// Turns estimates into messages for one world.
pub struct Encoder {
    geo: GeoFrame,
}

impl Encoder {
    /// An encoder through `geo` (the world's `World::geo_frame()`).
    pub fn new(geo: GeoFrame) -> Self {
        Self { geo }
    }

    /// GPS_INPUT (id 232) for ArduPilot's `GPS_TYPE 14`: the estimate's
    /// position in WGS 84 (altitude: the world's heights, `GeoFrame`), its
    /// NED velocity, accuracies from the covariance ([`accuracies`]), a 3D fix
    /// when `fix_3d` and no fix otherwise, no satellites, and the time fields
    /// of the frame's capture at UNIX time `capture_unix_ns`.
    pub fn gps_input(
        &self,
        e: &EstimateMsg,
        fix_3d: bool,
        capture_unix_ns: u64,
    ) -> Result<GPS_INPUT_DATA, EncodeError> {
        let tick = e.stamp.tick;
        let (lat, lon, alt) = self
            .geo
            .to_wgs84(e.x[0], e.x[1], e.x[2])
            .map_err(|source| EncodeError::Geo {
                tick,
                x: e.x[0],
                y: e.x[1],
                source,
            })?;
        if !(lat.is_finite() && lon.is_finite() && lat.abs() <= 90.0 && lon.abs() <= 180.0) {
            return Err(EncodeError::OutOfRange { tick, lat, lon });
        }
        let v = ned([e.x[3], e.x[4], e.x[5]]);
        let (horiz, vert, speed) = accuracies(&e.p);
        let (week, week_ms) = gps_week(capture_unix_ns);
        Ok(GPS_INPUT_DATA {
            time_usec: capture_unix_ns / 1000,
            gps_id: 0,
            ignore_flags: GpsInputIgnoreFlags::empty(),
            time_week_ms: week_ms,
            time_week: week,
            fix_type: if fix_3d {
                GpsFixType::GPS_FIX_TYPE_3D_FIX
            } else {
                GpsFixType::GPS_FIX_TYPE_NO_FIX
            },
            lat: (lat * 1e7).round() as i32,
            lon: (lon * 1e7).round() as i32,
            alt: alt as f32,
            hdop: (horiz / GNSS_UERE_M) as f32,
            vdop: (vert / GNSS_UERE_M) as f32,
            vn: v[0] as f32,
            ve: v[1] as f32,
            vd: v[2] as f32,
            speed_accuracy: speed as f32,
            horiz_accuracy: horiz as f32,
            vert_accuracy: vert as f32,
            satellites_visible: 0,
            yaw: 0, // not available
        })
    }
}

/// ODOMETRY (id 331) for PX4's external vision: position and velocity in
/// `MAV_FRAME_LOCAL_NED` about the world's local origin (both `frame_id` and
/// `child_frame_id`: the velocity is in the local frame too), no attitude
/// (quaternion and angular rates NaN), the position and velocity covariance
/// blocks' upper triangles ([`upper_triangle`]), `MAV_ESTIMATOR_TYPE_VIO`,
/// stamped with the frame's capture at UNIX time `capture_unix_ns`.
pub fn odometry(e: &EstimateMsg, capture_unix_ns: u64) -> ODOMETRY_DATA {
    let p = ned([e.x[0], e.x[1], e.x[2]]);
    let v = ned([e.x[3], e.x[4], e.x[5]]);
    ODOMETRY_DATA {
        time_usec: capture_unix_ns / 1000,
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        x: p[0] as f32,
        y: p[1] as f32,
        z: p[2] as f32,
        q: [f32::NAN; 4],
        vx: v[0] as f32,
        vy: v[1] as f32,
        vz: v[2] as f32,
        rollspeed: f32::NAN,
        pitchspeed: f32::NAN,
        yawspeed: f32::NAN,
        pose_covariance: upper_triangle(&ned_block(&e.p, 0)),
        velocity_covariance: upper_triangle(&ned_block(&e.p, 3)),
        reset_counter: 0,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
        quality: 0, // unknown: the covariance carries it
    }
}

/// HEARTBEAT (id 0) of an onboard navigation component: no autopilot of its
/// own, active.
pub fn heartbeat() -> HEARTBEAT_DATA {
    HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimate() -> EstimateMsg {
        let mut e = EstimateMsg::default();
        e.stamp.tick = 7;
        e.x = [100.0, 200.0, 300.0, 25.0, -3.0, 1.5];
        // A full covariance: distinct entries so a wrong index shows.
        for (i, row) in e.p.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = if i == j {
                    (i + 1) as f64 * 4.0
                } else {
                    0.1 * (i + j) as f64
                };
            }
        }
        e
    }

    #[test]
    fn enu_to_ned_swaps_east_north_and_flips_up() {
        assert_eq!(ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0]);
        let e = estimate();
        let b = ned_block(&e.p, 0);
        // Pnn = Pyy, Pee = Pxx, Pdd = Pzz, Pne = Pyx, Pnd = -Pyz, Ped = -Pxz.
        assert_eq!(b[0][0], e.p[1][1]);
        assert_eq!(b[1][1], e.p[0][0]);
        assert_eq!(b[2][2], e.p[2][2]);
        assert_eq!(b[0][1], e.p[1][0]);
        assert_eq!(b[0][2], -e.p[1][2]);
        assert_eq!(b[1][2], -e.p[0][2]);
        let v = ned_block(&e.p, 3);
        assert_eq!(v[0][0], e.p[4][4]);
        assert_eq!(v[1][2], -e.p[3][5]);
    }

    #[test]
    fn upper_triangle_is_row_major_with_unknown_rotation() {
        let b = [[1.0, 2.0, 3.0], [2.0, 4.0, 5.0], [3.0, 5.0, 6.0]];
        let t = upper_triangle(&b);
        // Row 0: (0,0)..(0,5) at 0..=5; row 1: (1,1).. at 6..=10; row 2: (2,2).. at 11..=14.
        assert_eq!(&t[0..3], &[1.0, 2.0, 3.0]);
        assert!(t[3..6].iter().all(|v| v.is_nan()));
        assert_eq!(&t[6..8], &[4.0, 5.0]);
        assert!(t[8..11].iter().all(|v| v.is_nan()));
        assert_eq!(t[11], 6.0);
        assert!(t[12..].iter().all(|v| v.is_nan()));
    }

    #[test]
    fn gps_input_round_trips_through_the_crs() {
        // UTM 33N with the origin at 500 km E, 5 800 km N (Brandenburg).
        let origin = [500_000.0, 5_800_000.0];
        let enc = Encoder::new(GeoFrame::new("EPSG:32633", origin).unwrap());
        let e = estimate();
        let m = enc.gps_input(&e, true, 1_483_228_800_000_000_000).unwrap();
        let back = GeoFrame::new("EPSG:32633", origin).unwrap();
        let (x, y, _) = back
            .from_wgs84(m.lat as f64 * 1e-7, m.lon as f64 * 1e-7, 0.0)
            .unwrap();
        // 1e-7 degree of latitude is 1.1 cm: the wire's resolution.
        assert!(
            (x - 100.0).abs() < 0.02 && (y - 200.0).abs() < 0.02,
            "{x} {y}"
        );
        assert_eq!(m.alt, 300.0);
        assert_eq!((m.vn, m.ve, m.vd), (-3.0, 25.0, -1.5));
        assert_eq!(m.fix_type, GpsFixType::GPS_FIX_TYPE_3D_FIX);
        assert_eq!((m.time_week, m.time_week_ms), (1930, 18_000));
        let h = (e.p[0][0] + e.p[1][1]).sqrt() as f32;
        assert_eq!(m.horiz_accuracy, h);
        assert_eq!(m.vert_accuracy, e.p[2][2].sqrt() as f32);
        let s = (e.p[3][3] + e.p[4][4] + e.p[5][5]).sqrt() as f32;
        assert_eq!(m.speed_accuracy, s);
        let no_fix = enc.gps_input(&e, false, 0).unwrap();
        assert_eq!(no_fix.fix_type, GpsFixType::GPS_FIX_TYPE_NO_FIX);
    }

    #[test]
    fn odometry_is_local_ned_vio() {
        let e = estimate();
        let o = odometry(&e, 2_000_000);
        assert_eq!((o.x, o.y, o.z), (200.0, 100.0, -300.0));
        assert_eq!((o.vx, o.vy, o.vz), (-3.0, 25.0, -1.5));
        assert_eq!(o.time_usec, 2000);
        assert_eq!(o.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!(o.estimator_type, MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO);
        assert_eq!(o.pose_covariance[0], e.p[1][1] as f32);
        assert_eq!(o.pose_covariance[6], e.p[0][0] as f32);
        assert_eq!(o.velocity_covariance[11], e.p[5][5] as f32);
    }
}
