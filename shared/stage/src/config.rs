//! The resolved pipeline configuration the launcher writes and every stage reads.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _, Result};
use serde::{Deserialize, Serialize};

/// Largest image side, px: a frame is `width * height` bytes of shared memory.
pub const MAX_IMAGE_SIDE: u32 = 16_384;
/// Largest `frame_every`: the tick window gives every stage 8 frame periods of slack.
pub const MAX_FRAME_EVERY: u32 = 1000;
/// Largest world coordinate, m: a thousand kilometres from the local origin.
const MAX_COORD: f64 = 1e6;
/// Most render threads of the source (the renderer's own limit).
const MAX_RENDER_THREADS: usize = 16;

/// `value` of `field` is finite and within `[lo, hi]` (`unit` for the message).
fn within(field: &str, value: f64, lo: f64, hi: f64, unit: &str) -> Result<()> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        bail!("{field} = {value}: must be a finite number within {lo}..={hi} {unit}")
    }
}

/// `value` of `field` is finite, positive and at most `hi`.
fn positive(field: &str, value: f64, hi: f64, unit: &str) -> Result<()> {
    if value.is_finite() && value > 0.0 && value <= hi {
        Ok(())
    } else {
        bail!("{field} = {value}: must be a positive finite number, at most {hi} {unit}")
    }
}

/// How the source paces ticks (docs/design.md's timing model).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Ticks by the wall clock; a late command is a deadline miss.
    Realtime,
    /// The source waits for the command of tick k before tick k+1.
    Lockstep,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "realtime" => Ok(Self::Realtime),
            "lockstep" => Ok(Self::Lockstep),
            other => Err(format!("mode '{other}': expected realtime or lockstep")),
        }
    }
}

impl Mode {
    /// The name used in `report.json`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Realtime => "realtime",
            Self::Lockstep => "lockstep",
        }
    }
}

/// The on-board camera (fields left out of a scenario file keep their defaults).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal lengths and principal point, px.
    pub fx: f64,
    /// See `fx`.
    pub fy: f64,
    /// See `fx`.
    pub cx: f64,
    /// See `fx`.
    pub cy: f64,
    /// Attitude jitter of the strapped-down camera, rad (1 sigma per axis).
    pub attitude_sigma: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            fx: 554.0,
            fy: 554.0,
            cx: 320.0,
            cy: 240.0,
            attitude_sigma: 0.005,
        }
    }
}

/// Everything the stages of one run need, resolved by the launcher.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PipelineConfig {
    /// Name of the run; prefixes every service, so that runs do not meet.
    pub run: String,
    /// Scenario name, as in the report.
    pub scenario: String,
    /// Tick pacing.
    pub mode: Mode,
    /// Lockstep only: also wait for each tick's wall-clock slot, so that the
    /// stages see their inputs at the nominal rate, one stage at a time.
    #[serde(default)]
    pub paced: bool,
    /// Seed of the wind, the camera jitter, the initial error and RANSAC.
    pub seed: u64,
    /// Tick, s.
    pub dt: f64,
    /// A frame every this many ticks.
    pub frame_every: u32,
    /// Ticks to fly.
    pub ticks: u64,
    /// Cruise speed of the reference, m/s.
    pub speed: f64,
    /// Reference waypoints, m.
    pub waypoints: Vec<[f64; 3]>,
    /// Observation areas `x0, y0, x1, y1` (for the report's observed RMSE).
    pub areas: Vec<[f64; 4]>,
    /// Wind perturbation per tick and velocity component, m/s (eq. 2's W).
    pub perturbation_sigma: f64,
    /// Horizontal and vertical acceleration limits, m/s².
    pub accel_limits: [f64; 2],
    /// Initial estimate's standard deviations: 3 positions (m), 3 velocities (m/s).
    pub initial_sigma: [f64; 6],
    /// World folder (GeoTIFFs and world.json).
    pub world: PathBuf,
    /// Map database file.
    pub map: PathBuf,
    /// The camera.
    pub camera: CameraConfig,
    /// In-flight detector (orb, akaze, sift).
    pub detector: String,
    /// Most feature points per frame.
    pub max_features: usize,
    /// Shrink frames finer than the template to its ground resolution before detection.
    pub match_resolution: bool,
    /// Columns and rows of the grid the frame's ORB points are spread over
    /// (each cell's strongest in turn); `[1, 1]` keeps the strongest of the
    /// whole frame (scenario key `feature_grid`).
    #[serde(default = "default_feature_grid")]
    pub feature_grid: [usize; 2],
    /// Guided matching coarse to fine: the strongest points matched first
    /// align the prediction, then all are searched for a few pixels around
    /// it (scenario key `coarse_to_fine`; see `lodestar_mapdb::matching`).
    #[serde(default)]
    pub coarse_to_fine: bool,
    /// Guided matching's ratio test: candidates predicted within this many
    /// pixels of a feature's best are one ground point, not its runner-up
    /// (scenario key `match_distinct_px`; 0: off;
    /// `lodestar_mapdb::FrameMatchOptions::distinct_px`).
    #[serde(default = "default_match_distinct_px")]
    pub match_distinct_px: f64,
    /// Each match's landmark moved to the ground point whose template patch
    /// correlates best with the frame around its pixel (scenario key
    /// `refine_matches`; `lodestar_mapdb::refine`).
    #[serde(default)]
    pub refine_matches: bool,
    /// Pixel noise assumed by the gate, and the least a bearing's own noise
    /// is (where a fix's residuals show more, theirs: `PoseFix::pixel_sigma`), px.
    pub pixel_sigma: f64,
    /// Map landmark errors, m.
    pub landmark_sigma: [f64; 3],
    /// How the fixes' error compares with their own covariance, new at
    /// every frame and persisting between frames (scenario table
    /// `fix_noise`; measured by `lodestar fix-noise`).
    pub fix_noise: FixNoise,
    /// Most bearings of one fix given to the filter.
    pub max_bearings: usize,
    /// The PKF takes each fix's bearings in one update, with the attitude
    /// error they share (true); or one at a time, each with the attitude
    /// error counted once per bearing in its own noise (false).
    pub shared_attitude_error: bool,
    /// The PKF's elevation pseudo-measurement: `range` (default) or `paper` (eq. 6 as printed).
    pub pkf_form: String,
    /// Render threads of the source.
    pub render_threads: usize,
    /// Lowest height of the route above the terrain the pre-flight check
    /// accepts, m (scenario key `min_height_agl`).
    #[serde(default = "default_min_height_agl")]
    pub min_height_agl: f64,
    /// Where stages write their histograms (`DIR/stages`).
    pub out: PathBuf,
    /// Replay this recorded flight instead of simulating one (scenario key `replay`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay: Option<ReplayConfig>,
    /// `lodestar record`: the source also writes the flight into this dataset folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<PathBuf>,
    /// The MAVLink bridge to an autopilot (scenario table `[mavlink]`, or
    /// `lodestar run --mavlink ADDR`); none: no bridge runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mavlink: Option<MavlinkConfig>,
    /// The Foxglove bridge (`lodestar run --foxglove`, `--record`; scenario
    /// table `[foxglove]`): absent, no bridge runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub foxglove: Option<FoxgloveConfig>,
    /// The stages' SCHED_FIFO priorities in realtime runs (scenario table
    /// `[scheduling]`; see [`crate::scheduling`]).
    #[serde(default)]
    pub scheduling: StagePriorities,
}

/// SCHED_FIFO priority of each stage in realtime runs, 1-99 (higher runs
/// first); 0 keeps a stage on the normal scheduler. By default the three
/// short stages of the tick's deadline (ransac, pkf, control: under 10 ms a
/// tick together) preempt the two long ones (source and features, on the
/// normal scheduler), so that the estimate and the command go out on time
/// while the frame chain keeps both cores busy (README, "Deadline study").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StagePriorities {
    /// Frames and the tick clock.
    pub source: u8,
    /// Feature extraction and matching.
    pub features: u8,
    /// The pose from the matches.
    pub ransac: u8,
    /// The filter.
    pub pkf: u8,
    /// The command.
    pub control: u8,
}

impl Default for StagePriorities {
    fn default() -> Self {
        Self {
            source: 0,
            features: 0,
            ransac: 50,
            pkf: 60,
            control: 60,
        }
    }
}

impl StagePriorities {
    /// The priority of stage `name`; `None` for a process that is not one of the five.
    pub fn of(&self, name: &str) -> Option<u8> {
        Some(match name {
            "source" => self.source,
            "features" => self.features,
            "ransac" => self.ransac,
            "pkf" => self.pkf,
            "control" => self.control,
            _ => return None,
        })
    }

    /// Each priority within 0..=99; the error names it (`scheduling.pkf`).
    pub fn validate(&self) -> Result<()> {
        for stage in ["source", "features", "ransac", "pkf", "control"] {
            let p = self.of(stage).unwrap_or(0);
            if p > 99 {
                bail!("scheduling.{stage} = {p}: must be within 0..=99 (0: the normal scheduler)");
            }
        }
        Ok(())
    }
}

/// What the MAVLink bridge (`lodestar-mavlink`) sends, and where.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MavlinkConfig {
    /// Where to send, in the mavlink crate's connection format:
    /// `udpout:HOST:PORT`, `tcpout:HOST:PORT`, `serial:DEVICE:BAUD`.
    pub address: String,
    /// The messages beside HEARTBEAT: `gps_input` (ArduPilot, GPS_TYPE 14)
    /// and/or `odometry` (PX4 external vision).
    pub messages: Vec<String>,
    /// This component's MAVLink system id (the autopilot's, usually 1).
    pub system_id: u8,
    /// This component's MAVLink component id (197: MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    pub component_id: u8,
    /// GPS_INPUT reports a 3D fix only while the filter's newest fix is at
    /// most this old (flight time), s.
    pub fix_timeout_s: f64,
    /// GPS_INPUT and ODOMETRY per second of flight (every estimate when it
    /// equals the tick rate; otherwise every `round(1 / (dt * rate_hz))`-th tick).
    pub rate_hz: f64,
    /// Messages the sender may hold while the link is slow or down; the
    /// oldest is dropped (and counted) beyond it.
    pub queue: usize,
    /// In realtime runs the bridge asks for SCHED_FIFO at this priority
    /// (1-99; 0: stay at the normal time-sharing priority), so that an
    /// estimate goes out the moment it is published instead of after
    /// whichever stage holds the CPU. The bridge runs for a fraction of a
    /// millisecond a tick. Without the privilege (CAP_SYS_NICE or an
    /// RLIMIT_RTPRIO) it stays at the normal priority and says so.
    pub realtime_priority: u8,
}

impl Default for MavlinkConfig {
    fn default() -> Self {
        Self {
            address: String::new(),
            messages: vec!["gps_input".into(), "odometry".into()],
            system_id: 1,
            component_id: 197,
            fix_timeout_s: 3.0,
            rate_hz: 10.0,
            queue: 64,
            realtime_priority: DEFAULT_MAVLINK_PRIORITY,
        }
    }
}

/// The MAVLink bridge's SCHED_FIFO priority unless the scenario sets one:
/// low among real-time priorities (kernel threads and audio use 50 and up).
pub const DEFAULT_MAVLINK_PRIORITY: u8 = 10;

/// The message names `[mavlink] messages` accepts.
pub const MAVLINK_MESSAGES: [&str; 2] = ["gps_input", "odometry"];

impl MavlinkConfig {
    /// Checks every field; errors name it as the scenario file spells it
    /// (`mavlink.rate_hz`), given the tick `dt`.
    pub fn validate(&self, dt: f64) -> Result<()> {
        let scheme = self.address.split(':').next().unwrap_or("");
        let parts = self.address.split(':').count();
        if !matches!(
            scheme,
            "udpout" | "udpin" | "udpbcast" | "tcpout" | "tcpin" | "serial"
        ) || parts != 3
        {
            bail!(
                "mavlink.address '{}': expected udpout:HOST:PORT, tcpout:HOST:PORT or serial:DEVICE:BAUD",
                self.address
            );
        }
        let last = self.address.rsplit(':').next().unwrap_or("");
        if last.parse::<u32>().is_err() {
            bail!(
                "mavlink.address '{}': '{last}' is not a port number or baud rate",
                self.address
            );
        }
        if self.messages.is_empty() {
            bail!("mavlink.messages: name at least one of {MAVLINK_MESSAGES:?}");
        }
        for (i, m) in self.messages.iter().enumerate() {
            if !MAVLINK_MESSAGES.contains(&m.as_str()) {
                bail!("mavlink.messages[{i}] '{m}': expected one of {MAVLINK_MESSAGES:?}");
            }
        }
        if self.system_id == 0 {
            bail!("mavlink.system_id = 0: must be within 1..=255 (0 is the broadcast id)");
        }
        if self.component_id == 0 {
            bail!("mavlink.component_id = 0: must be within 1..=255 (0 is MAV_COMP_ID_ALL)");
        }
        positive("mavlink.fix_timeout_s", self.fix_timeout_s, 3600.0, "s")?;
        positive(
            "mavlink.rate_hz",
            self.rate_hz,
            1.0 / dt + 1e-9,
            "Hz (the tick rate)",
        )?;
        if !(1..=4096).contains(&self.queue) {
            bail!("mavlink.queue = {}: must be within 1..=4096", self.queue);
        }
        if self.realtime_priority > 99 {
            bail!(
                "mavlink.realtime_priority = {}: must be within 0..=99 (0: no real-time priority)",
                self.realtime_priority
            );
        }
        Ok(())
    }

    /// Whether `name` (`gps_input`, `odometry`) is to be sent.
    pub fn sends(&self, name: &str) -> bool {
        self.messages.iter().any(|m| m == name)
    }

    /// GPS_INPUT and ODOMETRY go out for every this-many-th tick.
    pub fn every_ticks(&self, dt: f64) -> u64 {
        ((1.0 / (dt * self.rate_hz)).round() as u64).max(1)
    }
}

/// The camera fixes' error (docs/accuracy.md, "The noise model"), relative
/// to the covariance `P_fix` of the position each frame's bearings give on
/// their own (`lodestar_stage::frame_position`: what the filter takes):
/// a part new at every frame, carried by the bearings' noise (`c_w`, one
/// factor for every axis) and per world axis by a position error common to
/// the frame's bearings (`c_u`), and per world axis a part the same
/// landmarks carry from frame to frame, carried by the PKF as a
/// Gauss-Markov shift (`lodestar_filter::ShiftPkf`). Measured against truth
/// by `lodestar fix-noise`, which prints this table.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FixNoise {
    /// `c_w`: factor on the sigma of the bearings' own and shared noise.
    pub white_scale: f64,
    /// `c_u` per axis x, y, z: the white part beyond `c_w`, common to a
    /// frame's bearings, over the frame's own sigma (0: none; the default
    /// when the table has none).
    #[serde(default)]
    pub common_scale: [f64; 3],
    /// `c_m` per axis x, y, z: the persistent part's sigma over the frame's own (0: none).
    pub persistent_scale: [f64; 3],
    /// `T` per axis x, y, z: the persistent part's correlation time, s.
    pub time_constant_s: [f64; 3],
    /// Per axis x, y, z: the fix centre's whole error over the centre's own
    /// sigma (from all its inliers), for the ransac stage's check of the fix
    /// against the prediction. Without it, `sqrt(c_w² + c_u² + c_m²)`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub check_scale: Option<[f64; 3]>,
}

impl FixNoise {
    /// The persistent part as the filter takes it.
    pub fn persistent(&self) -> lodestar_filter::PersistentError {
        lodestar_filter::PersistentError {
            scale: self.persistent_scale.into(),
            time_constant_s: self.time_constant_s.into(),
        }
    }

    /// `c_u` as the filter takes it.
    pub fn common(&self) -> nalgebra::Vector3<f64> {
        self.common_scale.into()
    }

    /// A fix centre's whole error over its own sigma per axis, as the
    /// prediction sees a fix it has no shift estimate for: `check_scale`,
    /// or `sqrt(c_w² + c_u² + c_m²)`.
    pub fn total_scale(&self) -> nalgebra::Vector3<f64> {
        match self.check_scale {
            Some(c) => c.into(),
            None => nalgebra::Vector3::from_fn(|i, _| {
                (self.white_scale.powi(2)
                    + self.common_scale[i].powi(2)
                    + self.persistent_scale[i].powi(2))
                .sqrt()
            }),
        }
    }

    /// Each number finite and within what a fix's error can be.
    pub fn validate(&self) -> Result<()> {
        if !(self.white_scale.is_finite() && (0.1..=1000.0).contains(&self.white_scale)) {
            bail!(
                "fix_noise.white_scale = {}: must be within 0.1..=1000",
                self.white_scale
            );
        }
        for (i, axis) in ["x", "y", "z"].iter().enumerate() {
            let u = self.common_scale[i];
            if !(u.is_finite() && (0.0..=1000.0).contains(&u)) {
                bail!("fix_noise.common_scale {axis} = {u}: must be within 0..=1000");
            }
            if let Some(k) = self.check_scale.map(|c| c[i]) {
                if !(k.is_finite() && (0.1..=1000.0).contains(&k)) {
                    bail!("fix_noise.check_scale {axis} = {k}: must be within 0.1..=1000");
                }
            }
            let (c, t) = (self.persistent_scale[i], self.time_constant_s[i]);
            if !(c.is_finite() && (0.0..=1000.0).contains(&c)) {
                bail!("fix_noise.persistent_scale {axis} = {c}: must be within 0..=1000");
            }
            if !(t.is_finite() && (1e-3..=1e5).contains(&t)) {
                bail!("fix_noise.time_constant_s {axis} = {t}: must be within 0.001..=100000 s");
            }
        }
        Ok(())
    }
}

/// The default `feature_grid`: 16x12 cells. Points spread over the whole
/// frame pin the attitude, and so the centre, that the strongest points
/// alone (`[1, 1]`, clustered on the most textured ground) leave to the
/// tilt-shift ambiguity. With `match_distinct_px = 3`, measured in
/// docs/accuracy.md: default route, whole, lockstep, seed 1: fix error
/// median 9.0 -> 6.6 m, observed RMSE 6.37 -> 4.78 m; Sentinel-2 (2500
/// points): horizontal fix error 24.1 -> 17.7 m RMS.
pub fn default_feature_grid() -> [usize; 2] {
    [16, 12]
}

/// The default `match_distinct_px`, px: the ransac stage's inlier
/// threshold (two candidates closer than it would both be inliers of the
/// true pose, so they are one ground point, not rivals).
pub fn default_match_distinct_px() -> f64 {
    3.0
}

/// The Foxglove bridge's settings: a live WebSocket server, an MCAP
/// recording, or both (scenario table `[foxglove]`; fields left out keep
/// their defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FoxgloveConfig {
    /// Serve the Foxglove WebSocket protocol on this `HOST:PORT` (none: no server).
    pub address: Option<String>,
    /// Camera frames a second sent to Foxglove (the rest are skipped), Hz.
    pub image_rate_hz: f64,
    /// Record every channel into this MCAP file (none: no recording); a
    /// restarted bridge writes `FILE.N.mcap` beside it (N its instance).
    pub record: Option<PathBuf>,
}

/// The Foxglove server's address when `--foxglove` names none.
pub const DEFAULT_FOXGLOVE_ADDRESS: &str = "127.0.0.1:8765";

impl Default for FoxgloveConfig {
    fn default() -> Self {
        Self {
            address: None,
            image_rate_hz: 2.0,
            record: None,
        }
    }
}

impl FoxgloveConfig {
    /// Checks the fields; errors name them as the scenario file spells them.
    pub fn validate(&self, dt: f64) -> Result<()> {
        if self.address.is_none() && self.record.is_none() {
            bail!("foxglove: set address (a live server) or record (an MCAP file), or both");
        }
        if let Some(a) = &self.address {
            a.parse::<std::net::SocketAddr>().map_err(|e| {
                anyhow::anyhow!(
                    "foxglove.address '{a}': expected HOST:PORT with an IP address ({e})"
                )
            })?;
        }
        // At most one image a tick: there is no more than one frame a tick.
        positive(
            "foxglove.image_rate_hz",
            self.image_rate_hz,
            1.0 / dt + 1e-9,
            "Hz (the tick rate)",
        )?;
        if let Some(r) = &self.record {
            if r.extension().is_none_or(|e| e != "mcap") {
                bail!(
                    "foxglove.record '{}': the recording's name must end in .mcap",
                    r.display()
                );
            }
        }
        Ok(())
    }

    /// Ticks between two images sent: the rate rounded to a whole number of ticks.
    pub fn image_every_ticks(&self, dt: f64) -> u64 {
        ((1.0 / (self.image_rate_hz * dt)).round() as u64).max(1)
    }
}

/// The default `min_height_agl`, m: a fixed-wing UAV's usual floor over
/// terrain, and a footprint of about 100 m across for the default camera.
pub fn default_min_height_agl() -> f64 {
    100.0
}

/// A recorded flight to replay, as the launcher found it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplayConfig {
    /// The dataset folder (absolute).
    pub dir: PathBuf,
    /// The dataset has `truth.csv` (without it the report's accuracy is null).
    pub truth: bool,
    /// Initial position and velocity of `dataset.json` (the launch point).
    pub initial: [f64; 6],
    /// The filter starts at `initial` plus an error drawn from
    /// `initial_sigma` with the seed (a recorded simulated flight), not at
    /// `initial` itself.
    pub draw_initial_error: bool,
}

impl PipelineConfig {
    /// Reads the file the launcher wrote.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read pipeline config {}", path.display()))?;
        let config: Self = serde_json::from_str(&text)
            .with_context(|| format!("pipeline config {} is malformed", path.display()))?;
        config
            .validate()
            .with_context(|| format!("pipeline config {}", path.display()))?;
        Ok(config)
    }

    /// Checks that every number is finite and in a sensible range; the error
    /// names the field as a scenario file spells it (`initial_sigma[2]`,
    /// `camera.cx`, `areas[1]`), so a NaN or inf written in TOML is refused
    /// before any stage starts instead of turning into NaN estimates that
    /// every stage rejects.
    pub fn validate(&self) -> Result<()> {
        self.scheduling.validate()?;
        if self.run.is_empty()
            || !self
                .run
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            bail!("run '{}': use letters, digits, '-' and '_'", self.run);
        }
        // A tick of a millisecond to ten seconds: the stages' deadlines and
        // the dynamics' Euler step both assume a tick of that order.
        within("dt", self.dt, 1e-3, 10.0, "seconds")?;
        if !(1..=MAX_FRAME_EVERY).contains(&self.frame_every) {
            bail!(
                "frame_every = {}: must be within 1..={MAX_FRAME_EVERY}",
                self.frame_every
            );
        }
        if self.waypoints.len() < 2 {
            bail!("waypoints: need at least two");
        }
        for (i, w) in self.waypoints.iter().enumerate() {
            for (j, v) in w.iter().enumerate() {
                within(
                    &format!("waypoints[{i}][{j}]"),
                    *v,
                    -MAX_COORD,
                    MAX_COORD,
                    "m",
                )?;
            }
        }
        for (i, a) in self.areas.iter().enumerate() {
            for (j, v) in a.iter().enumerate() {
                within(&format!("areas[{i}][{j}]"), *v, -MAX_COORD, MAX_COORD, "m")?;
            }
            if !(a[0] < a[2] && a[1] < a[3]) {
                bail!("areas[{i}] = {a:?}: must be [x0, y0, x1, y1] with x0 < x1 and y0 < y1");
            }
        }
        positive("speed", self.speed, 1000.0, "m/s")?;
        within(
            "perturbation_sigma",
            self.perturbation_sigma,
            0.0,
            100.0,
            "m/s",
        )?;
        for (i, a) in self.accel_limits.iter().enumerate() {
            positive(&format!("accel_limits[{i}]"), *a, 1000.0, "m/s²")?;
        }
        for (i, s) in self.initial_sigma.iter().enumerate() {
            let unit = if i < 3 { "m" } else { "m/s" };
            positive(&format!("initial_sigma[{i}]"), *s, 1e5, unit)?;
        }
        let c = &self.camera;
        for (name, v) in [("camera.width", c.width), ("camera.height", c.height)] {
            if !(1..=MAX_IMAGE_SIDE).contains(&v) {
                bail!("{name} = {v}: must be within 1..={MAX_IMAGE_SIDE} px");
            }
        }
        positive("camera.fx", c.fx, 1e6, "px")?;
        positive("camera.fy", c.fy, 1e6, "px")?;
        // The principal point lies on the image.
        within("camera.cx", c.cx, 0.0, f64::from(c.width), "px")?;
        within("camera.cy", c.cy, 0.0, f64::from(c.height), "px")?;
        // The prior caps the attitude uncertainty at 0.5 rad; a jitter beyond it is no camera mount.
        within("camera.attitude_sigma", c.attitude_sigma, 0.0, 0.5, "rad")?;
        if self.max_features == 0 {
            bail!("max_features must be at least 1");
        }
        let [columns, rows] = self.feature_grid;
        if !(1..=64).contains(&columns) || !(1..=64).contains(&rows) {
            bail!("feature_grid = [{columns}, {rows}]: columns and rows must be within 1..=64");
        }
        if self.max_bearings == 0 || self.max_bearings > lodestar_messages::MAX_BEARINGS {
            bail!(
                "max_bearings = {}: must be within 1..={}",
                self.max_bearings,
                lodestar_messages::MAX_BEARINGS
            );
        }
        self.fix_noise.validate()?;
        if !matches!(self.pkf_form.as_str(), "range" | "paper") {
            bail!("pkf_form '{}': expected range or paper", self.pkf_form);
        }
        positive("pixel_sigma", self.pixel_sigma, 1000.0, "px")?;
        if !(self.match_distinct_px.is_finite() && (0.0..=100.0).contains(&self.match_distinct_px))
        {
            bail!(
                "match_distinct_px = {}: expected 0 to 100 px",
                self.match_distinct_px
            );
        }
        for (i, s) in self.landmark_sigma.iter().enumerate() {
            within(&format!("landmark_sigma[{i}]"), *s, 0.0, 1e4, "m")?;
        }
        within("min_height_agl", self.min_height_agl, 0.0, 1e5, "m")?;
        if !(1..=MAX_RENDER_THREADS).contains(&self.render_threads) {
            bail!(
                "render_threads = {}: must be within 1..={MAX_RENDER_THREADS}",
                self.render_threads
            );
        }
        if let Some(m) = &self.mavlink {
            m.validate(self.dt)?;
        }
        if let Some(f) = &self.foxglove {
            f.validate(self.dt)?;
        }
        Ok(())
    }

    /// The tick period, ns.
    pub fn tick_ns(&self) -> u64 {
        (self.dt * 1e9).round() as u64
    }

    /// Folder of the stages' histogram files.
    pub fn stages_dir(&self) -> PathBuf {
        self.out.join("stages")
    }
}

impl PipelineConfig {
    /// The reference trajectory through the waypoints.
    pub fn reference(&self) -> Result<lodestar_flight::ReferenceTrajectory> {
        let points: Vec<nalgebra::Vector3<f64>> = self
            .waypoints
            .iter()
            .map(|w| nalgebra::Vector3::new(w[0], w[1], w[2]))
            .collect();
        lodestar_flight::ReferenceTrajectory::through_waypoints(&points, self.speed).ok_or_else(
            || anyhow::anyhow!("waypoints: no trajectory through them (repeated points?)"),
        )
    }

    /// Where the flight starts, position and velocity: the recorded
    /// flight's initial estimate, or the reference's start.
    pub fn launch_state(&self) -> Result<nalgebra::Vector6<f64>> {
        if let Some(r) = &self.replay {
            return Ok(nalgebra::Vector6::from(r.initial));
        }
        let start = self.reference()?.at_tick(0, self.dt);
        let mut x = nalgebra::Vector6::zeros();
        x.fixed_rows_mut::<3>(0).copy_from(&start.position);
        x.fixed_rows_mut::<3>(3).copy_from(&start.velocity);
        Ok(x)
    }

    /// The filter's initial state and its standard deviations: the launch
    /// state, plus an error drawn from `initial_sigma` with the seed in a
    /// simulated flight (and in the replay of one).
    pub fn initial_estimate(&self) -> Result<(nalgebra::Vector6<f64>, nalgebra::Vector6<f64>)> {
        use rand::Rng as _;
        let mut x = self.launch_state()?;
        let sigma = nalgebra::Vector6::from(self.initial_sigma);
        if self.replay.as_ref().is_none_or(|r| r.draw_initial_error) {
            let mut rng = self.rng("initial-estimate", 0);
            for i in 0..6 {
                x[i] += rng.sample::<f64, _>(rand_distr::StandardNormal) * sigma[i];
            }
        }
        Ok((x, sigma))
    }

    /// The motion model of eq. 2.
    pub fn model(&self) -> lodestar_flight::MotionModel {
        lodestar_flight::MotionModel {
            dt: self.dt,
            perturbation_sigma: self.perturbation_sigma,
        }
    }

    /// The PKF the pkf stage flies (eq. 2, 3 and 6 with this run's motion
    /// model, landmark noise and elevation form); the evaluator takes each
    /// frame's bearings through the same one.
    pub fn pkf(&self) -> lodestar_filter::Pkf {
        let elevation = match self.pkf_form.as_str() {
            "paper" => lodestar_filter::ElevationForm::Paper,
            _ => lodestar_filter::ElevationForm::Range,
        };
        lodestar_filter::Pkf {
            model: self.model(),
            noise: lodestar_filter::BearingNoise {
                landmark_sigma: nalgebra::Vector3::from(self.landmark_sigma),
                // Every camera bearing carries its own tangent noise; these are unused.
                tan_phi_sigma: 2e-3,
                tan_lambda_sigma: 2e-3,
            },
            elevation,
        }
    }

    /// The airframe's acceleration limits.
    pub fn limits(&self) -> lodestar_flight::AccelerationLimits {
        lodestar_flight::AccelerationLimits::symmetric(self.accel_limits[0], self.accel_limits[1])
    }

    /// A random generator for `purpose` at `tick`, the same in every process
    /// and every instance: a successor or a restarted stage draws what its
    /// predecessor would have drawn.
    pub fn rng(&self, purpose: &str, tick: u64) -> rand::rngs::StdRng {
        use rand::SeedableRng;
        let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ self.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        for b in purpose.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        h ^= tick.wrapping_mul(0xd6e8_feb8_6659_fd93);
        rand::rngs::StdRng::seed_from_u64(h)
    }
}
