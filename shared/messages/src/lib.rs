//! The messages that cross between lodestar's stage processes (docs/design.md's loop).
//!
//! Every type is `#[repr(C)]`, holds only plain numbers and fixed arrays, and
//! derives iceoryx2's `ZeroCopySend`, so a sample lives in shared memory and is
//! read in place by every subscriber. Every message starts with a [`Stamp`]
//! carrying the layout [`VERSION`], the tick and the capture time of the frame
//! it derives from. A receiver calls [`Validate::validate`] before it trusts a
//! sample: wrong version, counts beyond capacity and non-finite numbers are
//! rejected with a reason that names the field.

use iceoryx2::prelude::ZeroCopySend;

/// Layout version of every message in this crate; bump it when a layout changes.
pub const VERSION: u32 = 3;

/// Most correspondences one frame's matches message carries.
pub const MAX_CORRESPONDENCES: usize = 512;

/// Most bearings one fix passes to the filter.
pub const MAX_BEARINGS: usize = 32;

/// Length of the hand-over state vector: the pkf's is the longest, an
/// estimate's 6 + 36 numbers, 3 of its wait, then the shift filter's
/// 3 + 81 + 9 (138 in all), with room to spare.
pub const HANDOVER_STATE_LEN: usize = 160;

/// Length of a stage name in [`StageStats`].
pub const NAME_LEN: usize = 16;

/// The header every message starts with (docs/design.md: "every message carries the
/// capture time of the frame it derives from and a tick number").
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Stamp {
    /// [`VERSION`] of the sender's layout.
    pub version: u32,
    /// Instance number of the sending process (the launcher counts them).
    pub instance: u32,
    /// Tick the message belongs to.
    pub tick: u64,
    /// Capture time of the frame of that tick, monotonic ns.
    pub capture_ns: u64,
    /// When the message was published, monotonic ns.
    pub publish_ns: u64,
}

impl Stamp {
    /// A stamp of the current layout.
    pub fn new(instance: u32, tick: u64, capture_ns: u64) -> Self {
        Self {
            version: VERSION,
            instance,
            tick,
            capture_ns,
            publish_ns: 0,
        }
    }
}

/// Why a received message was rejected.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Invalid {
    /// The sender's layout version is not ours.
    Version {
        /// The version found.
        found: u32,
    },
    /// A count exceeds the message's capacity.
    Count {
        /// The field.
        field: &'static str,
        /// The value found.
        found: u64,
        /// The capacity.
        capacity: u64,
    },
    /// A number is NaN or infinite.
    NotFinite {
        /// The field.
        field: &'static str,
    },
    /// A value outside its domain.
    OutOfRange {
        /// The field.
        field: &'static str,
    },
    /// A tick further ahead of the ticks the receiver has seen than any
    /// sender of the pipeline can be (see `lodestar_stage::window`).
    TickAhead {
        /// The field.
        field: &'static str,
    },
    /// A tick further behind the ticks the receiver has seen than any
    /// history, late fix or hand-over explains.
    TickBehind {
        /// The field.
        field: &'static str,
    },
    /// A tick at or past the end of the flight (no sender ever reaches it).
    TickPastEnd {
        /// The field.
        field: &'static str,
    },
}

impl std::fmt::Display for Invalid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Invalid::Version { found } => {
                write!(f, "message version {found}, expected {VERSION}")
            }
            Invalid::Count {
                field,
                found,
                capacity,
            } => write!(f, "{field} = {found} exceeds the capacity {capacity}"),
            Invalid::NotFinite { field } => write!(f, "{field} is not finite"),
            Invalid::OutOfRange { field } => write!(f, "{field} is out of range"),
            // Fixed texts: the receiver counts rejections by reason, and a
            // flood of bad ticks must not make a reason per value.
            Invalid::TickAhead { field } => {
                write!(f, "{field} is too far ahead of the ticks seen")
            }
            Invalid::TickBehind { field } => {
                write!(f, "{field} is too far behind the ticks seen")
            }
            Invalid::TickPastEnd { field } => {
                write!(f, "{field} is past the end of the flight")
            }
        }
    }
}

impl std::error::Error for Invalid {}

/// A received message's check: version, capacities, finiteness.
pub trait Validate {
    /// `Ok` when the message can be trusted.
    fn validate(&self) -> Result<(), Invalid>;
}

fn check_version(stamp: &Stamp) -> Result<(), Invalid> {
    if stamp.version == VERSION {
        Ok(())
    } else {
        Err(Invalid::Version {
            found: stamp.version,
        })
    }
}

fn finite(field: &'static str, values: &[f64]) -> Result<(), Invalid> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Invalid::NotFinite { field })
    }
}

fn count(field: &'static str, found: u32, capacity: usize) -> Result<usize, Invalid> {
    if (found as usize) <= capacity {
        Ok(found as usize)
    } else {
        Err(Invalid::Count {
            field,
            found: found.into(),
            capacity: capacity as u64,
        })
    }
}

fn flat<const R: usize, const C: usize>(m: &[[f64; C]; R]) -> impl Iterator<Item = f64> + '_ {
    m.iter().flat_map(|row| row.iter().copied())
}

fn finite_matrix<const R: usize, const C: usize>(
    field: &'static str,
    m: &[[f64; C]; R],
) -> Result<(), Invalid> {
    if flat(m).all(f64::is_finite) {
        Ok(())
    } else {
        Err(Invalid::NotFinite { field })
    }
}

/// The user header of a frame sample; the payload is the `width * height`
/// gray pixels, row-major, rendered by the source straight into shared memory.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct FrameHeader {
    /// Tick and capture time.
    pub stamp: Stamp,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Intrinsics `fx, fy, cx, cy`, px.
    pub intrinsics: [f64; 4],
}

impl FrameHeader {
    /// Checks the header against the payload length it came with.
    pub fn validate_with_len(&self, payload_len: usize) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        finite("frame.intrinsics", &self.intrinsics)?;
        if self.width == 0 || self.height == 0 {
            return Err(Invalid::OutOfRange {
                field: "frame.width/height",
            });
        }
        let expected = self.width as u64 * self.height as u64;
        if expected != payload_len as u64 {
            return Err(Invalid::Count {
                field: "frame.width*height",
                found: expected,
                capacity: payload_len as u64,
            });
        }
        if self.intrinsics[0] <= 0.0 || self.intrinsics[1] <= 0.0 {
            return Err(Invalid::OutOfRange {
                field: "frame.intrinsics",
            });
        }
        Ok(())
    }
}

/// One tick of the simulated flight, from the source to the filter: the
/// acceleration actually applied during the tick that just ended.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Tick {
    /// The tick that starts now and its capture time.
    pub stamp: Stamp,
    /// Acceleration applied from the previous tick to this one, m/s².
    pub applied_accel: [f64; 3],
    /// Tick of the command that was applied (`tick - 1` when it arrived in time).
    pub command_tick: u64,
    /// Realtime: when the source starts the next tick by the wall clock
    /// (CLOCK_MONOTONIC, ns), the deadline of this tick's command; 0 in
    /// lockstep, where the next tick waits for the command.
    pub due_ns: u64,
    /// 1 when a frame is captured at this tick.
    pub has_frame: u8,
    /// 1 when the command of the previous tick missed its deadline.
    pub deadline_missed: u8,
    /// Padding.
    pub _pad: [u8; 6],
}

impl Validate for Tick {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        finite("tick.applied_accel", &self.applied_accel)?;
        if self.has_frame > 1 {
            return Err(Invalid::OutOfRange {
                field: "tick.has_frame",
            });
        }
        Ok(())
    }
}

/// One 2D-3D correspondence: a frame pixel and the map landmark it matched.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct CorrespondenceMsg {
    /// Pixel `(u, v)`.
    pub pixel: [f64; 2],
    /// Landmark, world frame, m.
    pub landmark: [f64; 3],
    /// Match score (descriptor distance ratio; lower is better).
    pub score: f64,
}

/// The features stage's output for one frame.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Matches {
    /// Tick and capture time of the frame.
    pub stamp: Stamp,
    /// Feature points found in the frame.
    pub features: u32,
    /// Valid entries of `correspondences`.
    pub count: u32,
    /// 1 when the matching was guided by the filter's prediction.
    pub guided: u8,
    /// Padding.
    pub _pad: [u8; 7],
    /// Tick of the estimate the prediction came from.
    pub prior_tick: u64,
    /// Guided matching: map landmarks projected into the predicted image.
    pub predicted_landmarks: u32,
    /// Guided matching: features with a predicted landmark within the search radius.
    pub with_candidates: u32,
    /// Guided matching: of those, the ones that passed the ratio test (the
    /// mutual check then leaves `count`, before the cap at [`MAX_CORRESPONDENCES`]).
    pub ratio_passed: u32,
    /// Padding.
    pub _pad2: u32,
    /// Scale the frame was resized by before detection (1: full resolution).
    pub detection_scale: f64,
    /// The correspondences, best first.
    pub correspondences: [CorrespondenceMsg; MAX_CORRESPONDENCES],
}

impl Default for Matches {
    fn default() -> Self {
        Self {
            stamp: Stamp::default(),
            features: 0,
            count: 0,
            guided: 0,
            _pad: [0; 7],
            prior_tick: 0,
            predicted_landmarks: 0,
            with_candidates: 0,
            ratio_passed: 0,
            _pad2: 0,
            detection_scale: 1.0,
            correspondences: [CorrespondenceMsg::default(); MAX_CORRESPONDENCES],
        }
    }
}

impl Matches {
    /// The valid correspondences (call after [`Validate::validate`]).
    pub fn entries(&self) -> &[CorrespondenceMsg] {
        &self.correspondences[..(self.count as usize).min(MAX_CORRESPONDENCES)]
    }
}

impl Validate for Matches {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        let n = count("matches.count", self.count, MAX_CORRESPONDENCES)?;
        for c in &self.correspondences[..n] {
            finite("matches.correspondences.pixel", &c.pixel)?;
            finite("matches.correspondences.landmark", &c.landmark)?;
            finite("matches.correspondences.score", &[c.score])?;
        }
        Ok(())
    }
}

/// Outcome of a frame in the ransac stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum FixStatus {
    /// A pose and its bearings.
    Ok = 0,
    /// Too few correspondences to try.
    TooFewMatches = 1,
    /// No consensus, or a degenerate sample set.
    NoConsensus = 2,
    /// A pose was found but contradicts the prediction.
    ContradictsPrediction = 3,
}

impl FixStatus {
    /// The status of a raw value, if known.
    pub fn from_raw(v: u32) -> Option<Self> {
        Some(match v {
            0 => Self::Ok,
            1 => Self::TooFewMatches,
            2 => Self::NoConsensus,
            3 => Self::ContradictsPrediction,
            _ => return None,
        })
    }
}

/// One bearing for the filter (docs/design.md: `d = Aᵀ K⁻¹ [c; 1]`), with the
/// standard deviations of its two tangents propagated from the pixel and
/// attitude errors.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct BearingMsg {
    /// Landmark, world frame, m.
    pub landmark: [f64; 3],
    /// Azimuth `phi`, rad.
    pub phi: f64,
    /// Elevation `lambda`, rad.
    pub lambda: f64,
    /// Standard deviations of `tan phi` and `tan lambda`.
    pub tan_sigma: [f64; 2],
}

/// The ransac stage's output for one frame: status, pose, and inlier bearings.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Fix {
    /// Tick and capture time of the frame.
    pub stamp: Stamp,
    /// A [`FixStatus`] as `u32`.
    pub status: u32,
    /// Correspondences received.
    pub matches: u32,
    /// Inliers of the pose.
    pub inliers: u32,
    /// RANSAC iterations.
    pub iterations: u32,
    /// Correspondences the prediction gate kept.
    pub gated: u32,
    /// Valid entries of `bearings`.
    pub bearing_count: u32,
    /// The paper's `A`, world to camera, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Camera centre `b`, m.
    pub centre: [f64; 3],
    /// Covariance of `b`, m².
    pub centre_covariance: [[f64; 3]; 3],
    /// Covariance of the attitude's error as a small world-frame rotation
    /// `ω` (every bearing's direction `d` off by `d × ω`), rad²; zero when
    /// unknown. The bearings' `tan_sigma` then hold their own errors only.
    pub attitude_covariance: [[f64; 3]; 3],
    /// RMS reprojection error of the inliers, px.
    pub rms_px: f64,
    /// Bit `i` (word `i / 64`, bit `i % 64`) set: correspondence `i` of the
    /// frame's [`Matches`] is an inlier of the pose. For the evaluator's
    /// Cramér-Rao bound of the fix (its inliers at the true pose).
    pub inlier_mask: [u64; MAX_CORRESPONDENCES / 64],
    /// Bearings to a spread of inliers.
    pub bearings: [BearingMsg; MAX_BEARINGS],
}

impl Default for Fix {
    fn default() -> Self {
        Self {
            stamp: Stamp::default(),
            status: FixStatus::NoConsensus as u32,
            matches: 0,
            inliers: 0,
            iterations: 0,
            gated: 0,
            bearing_count: 0,
            rotation: [[0.0; 3]; 3],
            centre: [0.0; 3],
            centre_covariance: [[0.0; 3]; 3],
            attitude_covariance: [[0.0; 3]; 3],
            rms_px: 0.0,
            inlier_mask: [0; MAX_CORRESPONDENCES / 64],
            bearings: [BearingMsg::default(); MAX_BEARINGS],
        }
    }
}

impl Fix {
    /// The valid bearings (call after [`Validate::validate`]).
    pub fn entries(&self) -> &[BearingMsg] {
        &self.bearings[..(self.bearing_count as usize).min(MAX_BEARINGS)]
    }

    /// The status, if known.
    pub fn status(&self) -> Option<FixStatus> {
        FixStatus::from_raw(self.status)
    }

    /// Marks correspondence `i` of the frame's matches as an inlier
    /// (indices at or beyond [`MAX_CORRESPONDENCES`] are ignored).
    pub fn mark_inlier(&mut self, i: usize) {
        if i < MAX_CORRESPONDENCES {
            self.inlier_mask[i / 64] |= 1 << (i % 64);
        }
    }

    /// Whether correspondence `i` of the frame's matches is an inlier.
    pub fn is_inlier(&self, i: usize) -> bool {
        i < MAX_CORRESPONDENCES && self.inlier_mask[i / 64] & (1 << (i % 64)) != 0
    }
}

impl Validate for Fix {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        let status = self.status().ok_or(Invalid::OutOfRange {
            field: "fix.status",
        })?;
        let n = count("fix.bearing_count", self.bearing_count, MAX_BEARINGS)?;
        if status != FixStatus::Ok {
            return if n == 0 {
                Ok(())
            } else {
                Err(Invalid::OutOfRange {
                    field: "fix.bearing_count",
                })
            };
        }
        finite_matrix("fix.rotation", &self.rotation)?;
        finite("fix.centre", &self.centre)?;
        finite_matrix("fix.centre_covariance", &self.centre_covariance)?;
        finite_matrix("fix.attitude_covariance", &self.attitude_covariance)?;
        if (0..3).any(|i| self.attitude_covariance[i][i] < 0.0) {
            return Err(Invalid::OutOfRange {
                field: "fix.attitude_covariance",
            });
        }
        finite("fix.rms_px", &[self.rms_px])?;
        for b in &self.bearings[..n] {
            finite("fix.bearings.landmark", &b.landmark)?;
            finite("fix.bearings.phi/lambda", &[b.phi, b.lambda])?;
            finite("fix.bearings.tan_sigma", &b.tan_sigma)?;
            if b.tan_sigma.iter().any(|s| *s <= 0.0) {
                return Err(Invalid::OutOfRange {
                    field: "fix.bearings.tan_sigma",
                });
            }
        }
        Ok(())
    }
}

/// The filter's state at a tick: `X = (x, y, z, vx, vy, vz)` and its covariance.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct EstimateMsg {
    /// Tick and capture time of its frame.
    pub stamp: Stamp,
    /// The state, m and m/s.
    pub x: [f64; 6],
    /// Its covariance, row-major.
    pub p: [[f64; 6]; 6],
    /// 1 when this tick's fix was applied before publishing.
    pub fix_applied: u8,
    /// Padding.
    pub _pad: [u8; 3],
    /// Bearings the filter accepted at this tick.
    pub accepted_bearings: u32,
    /// Fixes that arrived after their tick's estimate went out and were replayed.
    pub late_fixes: u64,
    /// The fixes' persistent error, the filter's state beyond `x`
    /// (`lodestar_filter::ShiftPkf`), m: with `joint_p` and `shift_level`
    /// what a replacement of a crashed PKF needs to carry on unchanged.
    pub shift: [f64; 3],
    /// Covariance of `(x, shift)`, row-major; its top-left 6 x 6 is `p`.
    pub joint_p: [[f64; 9]; 9],
    /// The shift's stationary covariance, m², row-major.
    pub shift_level: [[f64; 3]; 3],
}

impl Default for EstimateMsg {
    fn default() -> Self {
        Self {
            stamp: Stamp::default(),
            x: [0.0; 6],
            p: [[0.0; 6]; 6],
            fix_applied: 0,
            _pad: [0; 3],
            accepted_bearings: 0,
            late_fixes: 0,
            shift: [0.0; 3],
            joint_p: [[0.0; 9]; 9],
            shift_level: [[0.0; 3]; 3],
        }
    }
}

impl Validate for EstimateMsg {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        finite("estimate.x", &self.x)?;
        finite_matrix("estimate.p", &self.p)?;
        finite("estimate.shift", &self.shift)?;
        finite_matrix("estimate.joint_p", &self.joint_p)?;
        finite_matrix("estimate.shift_level", &self.shift_level)?;
        if (0..6).any(|i| self.p[i][i] < 0.0) {
            return Err(Invalid::OutOfRange {
                field: "estimate.p (negative variance)",
            });
        }
        Ok(())
    }
}

/// The controller's command for the tick after `stamp.tick`.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Command {
    /// Tick of the estimate it derives from, and that frame's capture time.
    pub stamp: Stamp,
    /// Commanded acceleration, m/s² (already within the airframe's limits).
    pub accel: [f64; 3],
}

impl Validate for Command {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        finite("command.accel", &self.accel)
    }
}

/// The true state at a tick, for the evaluator only (no estimation stage reads it).
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Truth {
    /// Tick and capture time.
    pub stamp: Stamp,
    /// True position and velocity.
    pub state: [f64; 6],
    /// The reference position at this tick.
    pub reference: [f64; 3],
    /// The acceleration applied from the previous tick.
    pub applied_accel: [f64; 3],
    /// Command deadline misses so far.
    pub deadline_misses: u64,
    /// Tick of the last command applied.
    pub command_tick: u64,
    /// The true camera attitude `A` (world to camera, row-major) of the
    /// frame rendered at this tick; all zero when none was rendered (a tick
    /// without a frame, or a replay).
    pub camera_rotation: [[f64; 3]; 3],
}

impl Validate for Truth {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        finite("truth.state", &self.state)?;
        finite_matrix("truth.camera_rotation", &self.camera_rotation)?;
        finite("truth.reference", &self.reference)
    }
}

/// Role of a stage process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Role {
    /// Processing its inputs.
    Active = 0,
    /// Attached and waiting to take over from the active instance.
    Standby = 1,
    /// Handing over and about to exit.
    Leaving = 2,
}

/// Periodic statistics of one stage process.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct StageStats {
    /// Publish time; `instance` names the process.
    pub stamp: Stamp,
    /// Stage name, NUL-padded ASCII.
    pub name: [u8; NAME_LEN],
    /// A [`Role`] as `u32`.
    pub role: u32,
    /// OS process id.
    pub pid: u32,
    /// Inputs served.
    pub count: u64,
    /// Service time percentiles p50, p90, p99, p99.9, max, µs.
    pub service_us: [f64; 5],
    /// Age since capture at publish, p50, p99, max, µs.
    pub age_us: [f64; 3],
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Inputs dropped (overwritten before they were read).
    pub dropped_inputs: u64,
    /// Inputs rejected as malformed.
    pub rejected_inputs: u64,
    /// Last tick handled.
    pub last_tick: u64,
}

impl StageStats {
    /// The stage name as text.
    pub fn name(&self) -> String {
        let end = self.name.iter().position(|&c| c == 0).unwrap_or(NAME_LEN);
        String::from_utf8_lossy(&self.name[..end]).into_owned()
    }

    /// Stores `name`, cut to [`NAME_LEN`] bytes.
    pub fn set_name(&mut self, name: &str) {
        self.name = [0; NAME_LEN];
        for (d, s) in self.name.iter_mut().zip(name.bytes()) {
            *d = s;
        }
    }
}

impl Validate for StageStats {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        if self.role > Role::Leaving as u32 {
            return Err(Invalid::OutOfRange {
                field: "stats.role",
            });
        }
        finite("stats.service_us", &self.service_us)?;
        finite("stats.age_us", &self.age_us)
    }
}

/// A request from the launcher to one stage process.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct StageRequest {
    /// `instance` is the launcher's; `tick` unused.
    pub stamp: Stamp,
    /// The process the request is for.
    pub target_instance: u32,
    /// What to do: [`StageRequest::HAND_OVER`] or [`StageRequest::STOP`].
    pub action: u32,
    /// For a hand-over: the instance that takes over.
    pub successor: u32,
    /// Padding.
    pub _pad: u32,
}

impl StageRequest {
    /// Hand the state over to `successor`, then exit.
    pub const HAND_OVER: u32 = 1;
    /// Finish and exit.
    pub const STOP: u32 = 2;
}

impl Validate for StageRequest {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        if !(1..=2).contains(&self.action) {
            return Err(Invalid::OutOfRange {
                field: "request.action",
            });
        }
        Ok(())
    }
}

/// The state a leaving stage process passes to its successor (make before break).
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Handover {
    /// `instance` is the leaving process; `tick` the last tick it handled.
    pub stamp: Stamp,
    /// The instance that takes over.
    pub successor: u32,
    /// Valid entries of `state`.
    pub state_len: u32,
    /// The stage's state, in the stage's own order.
    pub state: [f64; HANDOVER_STATE_LEN],
}

impl Default for Handover {
    fn default() -> Self {
        Self {
            stamp: Stamp::default(),
            successor: 0,
            state_len: 0,
            state: [0.0; HANDOVER_STATE_LEN],
        }
    }
}

impl Handover {
    /// The valid part of the state.
    pub fn state(&self) -> &[f64] {
        &self.state[..(self.state_len as usize).min(HANDOVER_STATE_LEN)]
    }
}

impl Validate for Handover {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)?;
        let n = count("handover.state_len", self.state_len, HANDOVER_STATE_LEN)?;
        finite("handover.state", &self.state[..n])
    }
}

/// A request to the launcher from `lodestar swap` (and its answer).
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct LauncherRequest {
    /// `instance` numbers the request.
    pub stamp: Stamp,
    /// The stage, NUL-padded ASCII.
    pub stage: [u8; NAME_LEN],
    /// The binary to start instead of the stage's own, NUL-padded (empty: the default).
    pub binary: [u8; 256],
    /// In an answer: 0 done, otherwise failed.
    pub result: u32,
    /// In an answer: the tick the successor took over from.
    pub at_tick: u64,
    /// In an answer: frames lost across the swap.
    pub lost_frames: u64,
}

impl Default for LauncherRequest {
    fn default() -> Self {
        Self {
            stamp: Stamp::default(),
            stage: [0; NAME_LEN],
            binary: [0; 256],
            result: 0,
            at_tick: 0,
            lost_frames: 0,
        }
    }
}

/// A message with a [`Stamp`] that is checked on receipt.
pub trait Message: Validate + Copy + core::fmt::Debug + ZeroCopySend + 'static {
    /// The stamp.
    fn stamp(&self) -> &Stamp;
    /// The stamp, to fill in before publishing.
    fn stamp_mut(&mut self) -> &mut Stamp;
}

macro_rules! message {
    ($($t:ty),*) => {$(
        impl Message for $t {
            fn stamp(&self) -> &Stamp {
                &self.stamp
            }
            fn stamp_mut(&mut self) -> &mut Stamp {
                &mut self.stamp
            }
        }
    )*};
}

message!(
    Tick,
    Matches,
    Fix,
    EstimateMsg,
    Command,
    Truth,
    StageStats,
    StageRequest,
    Handover,
    LauncherRequest
);

impl Validate for LauncherRequest {
    fn validate(&self) -> Result<(), Invalid> {
        check_version(&self.stamp)
    }
}

/// NUL-padded bytes of `text`, cut to `N`.
pub fn padded<const N: usize>(text: &str) -> [u8; N] {
    let mut out = [0; N];
    for (d, s) in out.iter_mut().zip(text.bytes()) {
        *d = s;
    }
    out
}

/// The text of NUL-padded bytes.
pub fn unpadded(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&c| c == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fix_with_nan_or_too_many_bearings_is_rejected_naming_the_field() {
        let mut fix = Fix {
            stamp: Stamp::new(1, 5, 0),
            status: FixStatus::Ok as u32,
            bearing_count: 1,
            ..Default::default()
        };
        fix.bearings[0].tan_sigma = [1e-3, 1e-3];
        assert_eq!(fix.validate(), Ok(()));
        fix.bearings[0].phi = f64::NAN;
        assert_eq!(
            fix.validate(),
            Err(Invalid::NotFinite {
                field: "fix.bearings.phi/lambda"
            })
        );
        fix.bearings[0].phi = 0.0;
        fix.bearing_count = MAX_BEARINGS as u32 + 1;
        assert!(matches!(fix.validate(), Err(Invalid::Count { .. })));
        fix.bearing_count = 1;
        fix.attitude_covariance[1][1] = -1e-6;
        assert_eq!(
            fix.validate(),
            Err(Invalid::OutOfRange {
                field: "fix.attitude_covariance"
            })
        );
        fix.attitude_covariance[1][1] = 1e-6;
        assert_eq!(fix.validate(), Ok(()));
        fix.stamp.version = 99;
        assert_eq!(fix.validate(), Err(Invalid::Version { found: 99 }));
    }

    #[test]
    fn a_frame_header_must_describe_its_payload() {
        let h = FrameHeader {
            stamp: Stamp::new(0, 0, 0),
            width: 640,
            height: 480,
            intrinsics: [554.0, 554.0, 320.0, 240.0],
        };
        assert_eq!(h.validate_with_len(640 * 480), Ok(()));
        assert!(matches!(
            h.validate_with_len(100),
            Err(Invalid::Count { .. })
        ));
    }

    #[test]
    fn estimates_with_negative_variance_and_matches_beyond_capacity_are_rejected() {
        let mut e = EstimateMsg {
            stamp: Stamp::new(0, 0, 0),
            ..Default::default()
        };
        assert_eq!(e.validate(), Ok(()));
        e.p[2][2] = -1.0;
        assert!(e.validate().is_err());
        let m = Matches {
            stamp: Stamp::new(0, 0, 0),
            count: MAX_CORRESPONDENCES as u32 + 1,
            ..Default::default()
        };
        assert!(matches!(m.validate(), Err(Invalid::Count { .. })));
    }
}
