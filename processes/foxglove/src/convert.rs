//! lodestar's messages in the Foxglove SDK's well-known schemas, and the two
//! JSON channels (accuracy, per-stage latency). Pure functions: the bridge's
//! worker thread calls them, the unit tests check them without a bus.

use foxglove::messages::{
    location_fix::PositionCovarianceType, points_annotation, Color, ImageAnnotations, KeyValuePair,
    LocationFix, Point2, PointsAnnotation, Pose, PoseInFrame, Quaternion, RawImage, Timestamp,
    Vector3 as FgVector3,
};
use lodestar_messages::{CorrespondenceMsg, Role, StageStats};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde_json::{json, Value};

/// The frame every pose is given in: the world's local frame (x east, y north, z up, m).
pub const WORLD_FRAME: &str = "world";
/// The camera's frame, for the image and its annotations.
pub const CAMERA_FRAME: &str = "camera";

/// Converts the stages' monotonic stamps to Unix time, which Foxglove and
/// MCAP expect: one offset, taken once at start-up (both clocks tick at the
/// same rate, so every tick keeps its spacing).
#[derive(Clone, Copy, Debug)]
pub struct UnixClock {
    offset_ns: i128,
}

impl UnixClock {
    /// The offset between the two clocks now.
    pub fn now() -> Self {
        let unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i128);
        Self::with_offset(unix - lodestar_stage::now_ns() as i128)
    }

    /// A clock `offset_ns` ahead of the monotonic one.
    pub fn with_offset(offset_ns: i128) -> Self {
        Self { offset_ns }
    }

    /// Unix ns of monotonic `mono_ns`.
    pub fn unix_ns(&self, mono_ns: u64) -> u64 {
        (mono_ns as i128 + self.offset_ns).clamp(0, u64::MAX as i128) as u64
    }

    /// Foxglove timestamp of monotonic `mono_ns`.
    pub fn timestamp(&self, mono_ns: u64) -> Timestamp {
        let ns = self.unix_ns(mono_ns);
        Timestamp::new(
            (ns / 1_000_000_000).min(u32::MAX as u64) as u32,
            (ns % 1_000_000_000) as u32,
        )
    }
}

fn vector(v: [f64; 3]) -> FgVector3 {
    FgVector3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

/// A pose at `position` with `orientation` (camera to world), in the world frame.
pub fn pose(
    timestamp: Timestamp,
    position: [f64; 3],
    orientation: UnitQuaternion<f64>,
) -> PoseInFrame {
    let q = orientation.quaternion();
    PoseInFrame {
        timestamp: Some(timestamp),
        frame_id: WORLD_FRAME.into(),
        pose: Some(Pose {
            position: Some(vector(position)),
            orientation: Some(Quaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            }),
        }),
    }
}

/// The camera's orientation, camera to world, of the paper's `A` (world to
/// camera, row-major, `r' = A (r - b)`): the rotation `Aᵀ`.
pub fn camera_orientation(a: &[[f64; 3]; 3]) -> UnitQuaternion<f64> {
    let a = Matrix3::from_fn(|i, j| a[i][j]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&a.transpose()))
}

/// A WGS 84 fix of `tick` (in its metadata, key `tick`) with its 3x3
/// position covariance. Local x, y, z are east, north, up, so the covariance
/// is already the ENU one LocationFix asks for (up to the CRS's grid
/// convergence, a fraction of a degree near the world's origin).
pub fn location(
    timestamp: Timestamp,
    tick: u64,
    frame: &str,
    lat_lon_alt: (f64, f64, f64),
    covariance: Option<[[f64; 3]; 3]>,
    color: Option<Color>,
) -> LocationFix {
    let (latitude, longitude, altitude) = lat_lon_alt;
    let (position_covariance, kind) = match covariance {
        Some(c) => (
            c.iter().flat_map(|r| r.iter().copied()).collect(),
            PositionCovarianceType::Known,
        ),
        None => (vec![0.0; 9], PositionCovarianceType::Unknown),
    };
    LocationFix {
        timestamp: Some(timestamp),
        frame_id: frame.into(),
        latitude,
        longitude,
        altitude,
        position_covariance,
        position_covariance_type: kind as i32,
        color,
        metadata: vec![KeyValuePair {
            key: "tick".into(),
            value: tick.to_string(),
        }],
        ..Default::default()
    }
}

/// An opaque colour.
pub fn rgb(r: f64, g: f64, b: f64) -> Color {
    Color { r, g, b, a: 1.0 }
}

/// A gray 8-bit camera frame.
pub fn image(timestamp: Timestamp, width: u32, height: u32, pixels: Vec<u8>) -> RawImage {
    RawImage {
        timestamp: Some(timestamp),
        frame_id: CAMERA_FRAME.into(),
        width,
        height,
        encoding: "mono8".into(),
        step: width,
        data: pixels.into(),
    }
}

/// Which of a frame's correspondences the fix's pose explains: each map
/// landmark projected through the fix (`c = (K A (r - b))_xy / (·)_z`, the
/// paper's camera model, sec. 2) lands within `threshold_px` of its pixel.
/// Returns the inlier and outlier pixels.
pub fn split_inliers(
    correspondences: &[CorrespondenceMsg],
    rotation: &[[f64; 3]; 3],
    centre: &[f64; 3],
    intrinsics: &[f64; 4],
    threshold_px: f64,
) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    let a = Matrix3::from_fn(|i, j| rotation[i][j]);
    let b = Vector3::from(*centre);
    let [fx, fy, cx, cy] = *intrinsics;
    let mut inliers = Vec::new();
    let mut outliers = Vec::new();
    for c in correspondences {
        let r = a * (Vector3::from(c.landmark) - b);
        let inlier = r.z > 0.0 && {
            let u = fx * r.x / r.z + cx;
            let v = fy * r.y / r.z + cy;
            (u - c.pixel[0]).hypot(v - c.pixel[1]) <= threshold_px
        };
        if inlier {
            inliers.push(c.pixel);
        } else {
            outliers.push(c.pixel);
        }
    }
    (inliers, outliers)
}

/// The frame's correspondences as two point sets on the image: inliers of
/// the fix green, the rest red.
pub fn annotations(
    timestamp: Timestamp,
    inliers: &[[f64; 2]],
    outliers: &[[f64; 2]],
) -> ImageAnnotations {
    let points = |pixels: &[[f64; 2]], color: Color| PointsAnnotation {
        timestamp: Some(timestamp),
        r#type: points_annotation::Type::Points as i32,
        points: pixels.iter().map(|p| Point2 { x: p[0], y: p[1] }).collect(),
        outline_color: Some(color),
        fill_color: Some(color),
        thickness: 4.0,
        ..Default::default()
    };
    ImageAnnotations {
        timestamp: Some(timestamp),
        points: vec![
            points(inliers, rgb(0.1, 0.9, 0.2)),
            points(outliers, rgb(0.9, 0.2, 0.1)),
        ],
        ..Default::default()
    }
}

/// The `/accuracy` message of a tick: the estimate's error against the
/// truth and the filter's own standard deviations, per axis and as norms
/// (`sqrt(Pxx + Pyy + Pzz)`, the report's sigma plot).
pub fn accuracy(tick: u64, truth: &[f64; 6], estimate: &[f64; 6], p: &[[f64; 6]; 6]) -> Value {
    let error: Vec<f64> = (0..3).map(|i| estimate[i] - truth[i]).collect();
    let sigma: Vec<f64> = (0..3).map(|i| p[i][i].max(0.0).sqrt()).collect();
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    json!({
        "tick": tick,
        "error_m": {"x": error[0], "y": error[1], "z": error[2], "norm": norm(&error)},
        "sigma_m": {"x": sigma[0], "y": sigma[1], "z": sigma[2], "norm": norm(&sigma)},
    })
}

/// The `/stats` message: one row per stage process, its latency
/// percentiles and counters as it last published them.
pub fn latency_table(stats: &[StageStats]) -> Value {
    let rows: Vec<Value> = stats
        .iter()
        .map(|s| {
            let role = match s.role {
                r if r == Role::Active as u32 => "active",
                r if r == Role::Standby as u32 => "standby",
                _ => "leaving",
            };
            json!({
                "stage": s.name(),
                "instance": s.stamp.instance,
                "role": role,
                "count": s.count,
                "p50_us": s.service_us[0],
                "p90_us": s.service_us[1],
                "p99_us": s.service_us[2],
                "p999_us": s.service_us[3],
                "max_us": s.service_us[4],
                "age_p50_us": s.age_us[0],
                "age_p99_us": s.age_us[1],
                "deadline_misses": s.deadline_misses,
                "dropped_inputs": s.dropped_inputs,
                "rejected_inputs": s.rejected_inputs,
                "last_tick": s.last_tick,
            })
        })
        .collect();
    json!({ "stages": rows })
}

/// JSON Schema of [`accuracy`]'s messages.
pub const ACCURACY_SCHEMA: &str = r#"{"type":"object","properties":{"tick":{"type":"integer"},"error_m":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"norm":{"type":"number"}}},"sigma_m":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"norm":{"type":"number"}}}}}"#;

/// JSON Schema of [`latency_table`]'s messages.
pub const LATENCY_SCHEMA: &str = r#"{"type":"object","properties":{"stages":{"type":"array","items":{"type":"object","properties":{"stage":{"type":"string"},"instance":{"type":"integer"},"role":{"type":"string"},"count":{"type":"integer"},"p50_us":{"type":"number"},"p90_us":{"type":"number"},"p99_us":{"type":"number"},"p999_us":{"type":"number"},"max_us":{"type":"number"},"age_p50_us":{"type":"number"},"age_p99_us":{"type":"number"},"deadline_misses":{"type":"integer"},"dropped_inputs":{"type":"integer"},"rejected_inputs":{"type":"integer"},"last_tick":{"type":"integer"}}}}}}"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nadir_camera_looks_down_and_its_quaternion_rotates_the_optical_axis_to_minus_z() {
        // Camera x east, y south, z down: A's rows are the camera axes in the world.
        let a = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
        let q = camera_orientation(&a);
        let axis = q * Vector3::z();
        assert!((axis - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        let x = q * Vector3::x();
        assert!((x - Vector3::x()).norm() < 1e-12);
    }

    #[test]
    fn only_correspondences_the_pose_reprojects_within_the_threshold_are_inliers() {
        // Nadir camera 100 m above the origin, f = 500 px, principal point (320, 240).
        let a = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
        let b = [0.0, 0.0, 100.0];
        let k = [500.0, 500.0, 320.0, 240.0];
        // Landmark (10, 20, 0): r' = (10, -20, 100), pixel (370, 140).
        let good = CorrespondenceMsg {
            pixel: [370.0, 141.0],
            landmark: [10.0, 20.0, 0.0],
            score: 0.5,
        };
        let off = CorrespondenceMsg {
            pixel: [380.0, 140.0],
            ..good
        };
        let behind = CorrespondenceMsg {
            landmark: [10.0, 20.0, 200.0],
            ..good
        };
        let (inl, out) = split_inliers(&[good, off, behind], &a, &b, &k, 3.0);
        assert_eq!(inl, vec![[370.0, 141.0]]);
        assert_eq!(out.len(), 2);
    }

    #[test]
    fn the_unix_clock_keeps_the_spacing_of_ticks() {
        let c = UnixClock::with_offset(1_700_000_000_000_000_000);
        let t = c.timestamp(1_500_000_123);
        assert_eq!(c.unix_ns(1_500_000_123), 1_700_000_001_500_000_123);
        assert_eq!(t, Timestamp::new(1_700_000_001, 500_000_123));
    }

    #[test]
    fn accuracy_reports_error_and_sigma_norms() {
        let mut p = [[0.0; 6]; 6];
        p[0][0] = 9.0;
        p[1][1] = 16.0;
        let v = accuracy(7, &[0.0; 6], &[3.0, 4.0, 0.0, 0.0, 0.0, 0.0], &p);
        assert_eq!(v["error_m"]["norm"], 5.0);
        assert_eq!(v["sigma_m"]["norm"], 5.0);
        assert_eq!(v["tick"], 7);
    }
}
