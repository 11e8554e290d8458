//! The scenario checks before take-off (`lodestar run` runs them before any
//! stage starts; `lodestar run --check` prints them and flies nothing).
//!
//! The reference trajectory is sampled at every tick, as the source flies it,
//! and the nadir camera (`CameraPose::looking_down` along the heading, the
//! attitude of `camera_pose_from_flight` without its jitter) is projected at
//! every frame onto the horizontal plane at the terrain height under it (the
//! footprint over relief differs by the relief within it; the checks only
//! ask whether the map has landmarks there). A scenario is refused when:
//!
//! - the route comes lower than `min_height_agl` above the terrain;
//! - the route, or a frame's footprint, leaves the world's local extent (the
//!   renderer has no ground there);
//! - an observation area (`areas`) holds no landmarks of the map, or a frame
//!   over an observation area has fewer than [`MIN_LANDMARKS`] landmarks in
//!   its footprint. Between the areas the route may leave the map: the
//!   default scenario has gaps without fixes by design;
//! - the renderer cannot feed the tick rate (see [`RENDER_P99_MS`]).
//!
//! Each error names the time, the tick and the nearest waypoint. A replayed
//! flight (`replay`) is recorded, not flown: its route checks are skipped.

use std::fmt::Write as _;

use anyhow::{Context as _, Result};
use lodestar_geometry::CameraPose;
use lodestar_mapdb::{Area, MapDatabase};
use lodestar_stage::{Mode, PipelineConfig};
use lodestar_world::World;
use nalgebra::Vector3;

/// Fewest landmarks a footprint over an observation area must hold: P3P's
/// three and one more to tell its solutions apart (RANSAC's smallest check).
pub const MIN_LANDMARKS: usize = 4;

/// Render time of one 640x480 frame on one thread at p99, ms (README,
/// "render, 640x480, 523 frames of the default route": 14.3 ms). Scaled by
/// the frame's pixel count for other sizes. The rule: the render must take
/// at most half the frame period, since the source renders on the same two
/// cores as the features stage, which costs about as much again (ORB 14-21 ms
/// a frame, README).
pub const RENDER_P99_MS: f64 = 14.3;

/// The same on the source's two render threads (README: 9.8 ms), which is
/// what the frame chain waits for when `render_threads` is 2 or more (the
/// machine has two cores, so more threads do not render faster).
pub const RENDER_P99_MS_TWO_THREADS: f64 = 9.8;

/// Pixels of the frame [`RENDER_P99_MS`] was measured on.
const RENDER_PIXELS: f64 = 640.0 * 480.0;

/// Why a replayed flight is not checked.
const REPLAY_SKIPPED: &str = "replay: the flight is recorded (its frames are not rendered), so the route, map and tick-rate checks do not apply";

/// Where on the route something was seen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoutePoint {
    /// Tick.
    pub tick: u64,
    /// Time of the tick, s.
    pub t: f64,
    /// Index of the waypoint nearest in flight time.
    pub waypoint: usize,
    /// Position, local m.
    pub position: [f64; 3],
}

impl std::fmt::Display for RoutePoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "t = {:.1} s (tick {}, near waypoint {}, at {:.0}, {:.0}, {:.0} m)",
            self.t, self.tick, self.waypoint, self.position[0], self.position[1], self.position[2]
        )
    }
}

/// What the check found.
#[derive(Clone, Debug, Default)]
pub struct Preflight {
    /// Why the route checks were skipped (a replayed flight), if they were.
    pub skipped: Option<String>,
    /// Length of the route flown, m.
    pub route_length_m: f64,
    /// Flight time, s.
    pub flight_time_s: f64,
    /// Ticks flown.
    pub ticks: u64,
    /// Lowest height above the terrain and where.
    pub min_agl: Option<(f64, RoutePoint)>,
    /// Highest height above the terrain and where.
    pub max_agl: Option<(f64, RoutePoint)>,
    /// Frames flown.
    pub frames: u64,
    /// Frames with at least [`MIN_LANDMARKS`] landmarks in the footprint.
    pub frames_covered: u64,
    /// Frames over an observation area.
    pub frames_in_areas: u64,
    /// Of those, the ones with at least [`MIN_LANDMARKS`] landmarks in the footprint.
    pub frames_in_areas_covered: u64,
    /// Landmarks of the map in each observation area.
    pub area_landmarks: Vec<usize>,
    /// Frame period, ms.
    pub frame_period_ms: f64,
    /// Estimated p99 render time of one frame, ms.
    pub render_ms: f64,
    /// Whether the tick rate is judged (realtime or paced lockstep).
    pub paced: bool,
    /// The named errors; empty when the scenario may fly.
    pub errors: Vec<String>,
}

impl Preflight {
    /// True when nothing refuses the scenario.
    pub fn passed(&self) -> bool {
        self.errors.is_empty()
    }

    /// The check as lines, for `lodestar run --check`.
    pub fn table(&self, config: &PipelineConfig) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "pre-flight check of scenario '{}' ({}, dt {} s, a frame every {} tick(s))",
            config.scenario,
            config.mode.name(),
            config.dt,
            config.frame_every
        );
        if let Some(why) = &self.skipped {
            let _ = writeln!(s, "  checks            skipped: {why}");
            let _ = writeln!(s, "  result            pass");
            return s;
        }
        {
            let _ = writeln!(
                s,
                "  route length      {:.0} m through {} waypoints",
                self.route_length_m,
                config.waypoints.len()
            );
            let _ = writeln!(
                s,
                "  flight time       {:.1} s ({} ticks)",
                self.flight_time_s, self.ticks
            );
            if let (Some((lo, at_lo)), Some((hi, at_hi))) = (&self.min_agl, &self.max_agl) {
                let _ = writeln!(s, "  height over ground min {lo:.0} m at {at_lo}");
                let _ = writeln!(
                    s,
                    "                    max {hi:.0} m at {at_hi} (floor min_height_agl = {} m)",
                    config.min_height_agl
                );
            }
            let pct = |a: u64, b: u64| 100.0 * a as f64 / b.max(1) as f64;
            let _ = writeln!(
                s,
                "  map coverage      {:.1}% of {} frames with >= {MIN_LANDMARKS} landmarks in the footprint",
                pct(self.frames_covered, self.frames),
                self.frames
            );
            let _ = writeln!(
                s,
                "                    {:.1}% of the {} frames over the {} observation areas (landmarks per area: {:?})",
                pct(self.frames_in_areas_covered, self.frames_in_areas),
                self.frames_in_areas,
                self.area_landmarks.len(),
                self.area_landmarks
            );
        }
        let _ = writeln!(
            s,
            "  tick rate         frame period {:.1} ms, render {:.1} ms ({}x{}, p99 on one thread){}",
            self.frame_period_ms,
            self.render_ms,
            config.camera.width,
            config.camera.height,
            if self.paced {
                format!(": needs at most {:.1} ms", self.frame_period_ms / 2.0)
            } else {
                ": lockstep, not paced by the clock".into()
            }
        );
        if self.errors.is_empty() {
            let _ = writeln!(s, "  result            pass");
        } else {
            let _ = writeln!(s, "  result            refused:");
            for e in &self.errors {
                let _ = writeln!(s, "    - {e}");
            }
        }
        s
    }

    /// `Err` with the named errors when the scenario is refused.
    pub fn require(&self, config: &PipelineConfig) -> Result<()> {
        if self.passed() {
            return Ok(());
        }
        anyhow::bail!(
            "scenario '{}' refused before take-off (lodestar run --check prints the whole check):\n  - {}",
            config.scenario,
            self.errors.join("\n  - ")
        )
    }
}

/// The first occurrence of a failure, how many ticks had it, and its worst case.
struct Failure {
    first: RoutePoint,
    first_value: f64,
    count: u64,
    worst: f64,
    worst_at: RoutePoint,
}

fn note(slot: &mut Option<Failure>, at: RoutePoint, value: f64, worse: impl Fn(f64, f64) -> bool) {
    match slot {
        None => {
            *slot = Some(Failure {
                first: at,
                first_value: value,
                count: 1,
                worst: value,
                worst_at: at,
            })
        }
        Some(f) => {
            f.count += 1;
            if worse(value, f.worst) {
                f.worst = value;
                f.worst_at = at;
            }
        }
    }
}

/// Corners of the nadir footprint on the horizontal plane at `ground` m
/// (the terrain under the camera), local `(x, y)`; `None` when a corner ray
/// does not reach the plane (the camera is at or under the ground).
fn footprint(
    config: &PipelineConfig,
    position: &Vector3<f64>,
    velocity: &Vector3<f64>,
    ground: f64,
) -> Option<[(f64, f64); 4]> {
    let heading = if velocity.x.hypot(velocity.y) > 1e-6 {
        velocity.y.atan2(velocity.x)
    } else {
        0.0
    };
    let pose = CameraPose::looking_down(*position, heading);
    let c = &config.camera;
    let (w, h) = (f64::from(c.width), f64::from(c.height));
    let mut out = [(0.0, 0.0); 4];
    for (i, (u, v)) in [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
        .into_iter()
        .enumerate()
    {
        // d = Aᵀ K⁻¹ [c; 1] (DESIGN, bearings), met with z = ground.
        let d = pose.rotation.transpose() * Vector3::new((u - c.cx) / c.fx, (v - c.cy) / c.fy, 1.0);
        if d.z >= -1e-9 || position.z <= ground {
            return None;
        }
        let s = (ground - position.z) / d.z;
        out[i] = (position.x + s * d.x, position.y + s * d.y);
    }
    Some(out)
}

/// True when `(x, y)` is inside the convex quadrilateral `q` (either winding).
fn inside(q: &[(f64, f64); 4], x: f64, y: f64) -> bool {
    let mut sign = 0.0f64;
    for i in 0..4 {
        let (a, b) = (q[i], q[(i + 1) % 4]);
        let cross = (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0);
        if cross != 0.0 {
            if sign != 0.0 && cross.signum() != sign {
                return false;
            }
            sign = cross.signum();
        }
    }
    true
}

/// Landmarks of `map` inside footprint `q`, counted up to `enough`.
fn landmarks_in(map: &MapDatabase, q: &[(f64, f64); 4], enough: usize) -> usize {
    let bbox = Area {
        x0: q.iter().map(|p| p.0).fold(f64::INFINITY, f64::min),
        y0: q.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
        x1: q.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max),
        y1: q.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max),
    };
    map.candidates(&bbox)
        .into_iter()
        .filter(|&i| {
            let p = map.landmarks[i].position;
            inside(q, p.x, p.y)
        })
        .take(enough)
        .count()
}

/// Loads the world and the map of `config` and runs [`check`].
pub fn run(config: &PipelineConfig) -> Result<Preflight> {
    if config.replay.is_some() {
        // Nothing of the world or the map is judged: do not load them.
        return check_replay(config);
    }
    let world = World::load(&config.world)
        .with_context(|| format!("pre-flight check: world {}", config.world.display()))?;
    let map = MapDatabase::load(&config.map, None)
        .with_context(|| format!("pre-flight check: map {}", config.map.display()))?;
    check(config, &world, &map)
}

/// The check of a replayed flight: nothing judged, and the reason.
fn check_replay(config: &PipelineConfig) -> Result<Preflight> {
    Ok(Preflight {
        skipped: Some(REPLAY_SKIPPED.into()),
        ticks: config.ticks,
        flight_time_s: config.ticks as f64 * config.dt,
        ..Preflight::default()
    })
}

/// Runs every check of `config` over `world` and `map`.
pub fn check(config: &PipelineConfig, world: &World, map: &MapDatabase) -> Result<Preflight> {
    let mut p = Preflight {
        frame_period_ms: config.dt * f64::from(config.frame_every) * 1e3,
        render_ms: if config.render_threads >= 2 {
            RENDER_P99_MS_TWO_THREADS
        } else {
            RENDER_P99_MS
        } * f64::from(config.camera.width)
            * f64::from(config.camera.height)
            / RENDER_PIXELS,
        paced: config.mode == Mode::Realtime || config.paced,
        ticks: config.ticks,
        ..Preflight::default()
    };
    if config.replay.is_some() {
        return check_replay(config);
    }
    if p.paced && p.render_ms > p.frame_period_ms / 2.0 {
        p.errors.push(format!(
            "dt = {} s with frame_every = {}: a frame every {:.1} ms, but rendering a {}x{} frame takes about {:.1} ms (p99, {} render thread{}), more than half the period the frame chain has; raise dt or frame_every, or make the camera smaller",
            config.dt, config.frame_every, p.frame_period_ms, config.camera.width, config.camera.height, p.render_ms,
            config.render_threads.min(2), if config.render_threads >= 2 { "s" } else { "" }
        ));
    }

    let reference = config.reference()?;
    // Waypoint times, as the reference spaces them (distance over speed).
    let mut times = vec![0.0];
    for w in config.waypoints.windows(2) {
        let d = Vector3::from(w[1]) - Vector3::from(w[0]);
        times.push(times.last().unwrap() + d.norm() / config.speed);
    }
    let nearest = |t: f64| {
        (0..times.len())
            .min_by(|&a, &b| (times[a] - t).abs().total_cmp(&(times[b] - t).abs()))
            .unwrap_or(0)
    };
    let areas: Vec<Area> = config
        .areas
        .iter()
        .map(|a| Area {
            x0: a[0],
            y0: a[1],
            x1: a[2],
            y1: a[3],
        })
        .collect();
    p.area_landmarks = areas.iter().map(|a| map.candidates(a).len()).collect();
    for (i, n) in p.area_landmarks.iter().enumerate() {
        if *n < MIN_LANDMARKS {
            p.errors.push(format!(
                "areas[{i}] = {:?}: the map {} has {n} landmarks there (fewer than {MIN_LANDMARKS}): the observation area is not covered by the map",
                config.areas[i],
                config.map.display()
            ));
        }
    }

    let (x0, y0, x1, y1) = world.local_extent();
    let in_world = |x: f64, y: f64| x >= x0 && x <= x1 && y >= y0 && y <= y1;
    let (mut low, mut outside, mut off_world_view, mut uncovered) = (None, None, None, None);
    let mut previous: Option<Vector3<f64>> = None;
    for k in 0..config.ticks {
        let t = k as f64 * config.dt;
        let r = reference.at_tick(k as usize, config.dt);
        let pos = r.position;
        if let Some(q) = previous {
            p.route_length_m += (pos - q).norm();
        }
        previous = Some(pos);
        let at = RoutePoint {
            tick: k,
            t,
            waypoint: nearest(t),
            position: [pos.x, pos.y, pos.z],
        };
        let frame = k % u64::from(config.frame_every) == 0;
        // A frame off the world sees no map: counted, never covered.
        p.frames += u64::from(frame);
        let ground = match world.height(pos.x, pos.y) {
            Some(g) if in_world(pos.x, pos.y) => g,
            _ => {
                note(&mut outside, at, 0.0, |_, _| false);
                continue;
            }
        };
        let agl = pos.z - ground;
        if p.min_agl.as_ref().is_none_or(|(m, _)| agl < *m) {
            p.min_agl = Some((agl, at));
        }
        if p.max_agl.as_ref().is_none_or(|(m, _)| agl > *m) {
            p.max_agl = Some((agl, at));
        }
        if agl < config.min_height_agl {
            note(&mut low, at, agl, |a, b| a < b);
        }
        if !frame {
            continue;
        }
        let over_area = areas.iter().position(|a| a.contains(pos.x, pos.y));
        if over_area.is_some() {
            p.frames_in_areas += 1;
        }
        let Some(q) = footprint(config, &pos, &r.velocity, ground) else {
            continue;
        };
        if q.iter().any(|&(x, y)| !in_world(x, y)) {
            note(&mut off_world_view, at, 0.0, |_, _| false);
        }
        let covered = landmarks_in(map, &q, MIN_LANDMARKS) >= MIN_LANDMARKS;
        p.frames_covered += u64::from(covered);
        if let Some(i) = over_area {
            if covered {
                p.frames_in_areas_covered += 1;
            } else {
                note(&mut uncovered, at, i as f64, |_, _| false);
            }
        }
    }
    p.flight_time_s = config.ticks as f64 * config.dt;
    if let Some(f) = low {
        p.errors.push(format!(
            "the route goes below min_height_agl = {} m above the terrain at {}, where it is {:.0} m above the ground; lowest {:.0} m at {}; {} ticks below",
            config.min_height_agl,
            f.first,
            f.first_value,
            f.worst,
            f.worst_at,
            f.count
        ));
    }
    if let Some(f) = outside {
        p.errors.push(format!(
            "the route leaves the world {} (local extent x {x0:.0}..{x1:.0}, y {y0:.0}..{y1:.0} m) at {}; {} ticks outside",
            config.world.display(),
            f.first,
            f.count
        ));
    }
    if let Some(f) = off_world_view {
        p.errors.push(format!(
            "the camera's footprint leaves the world {} (local extent x {x0:.0}..{x1:.0}, y {y0:.0}..{y1:.0} m) at {}, where the renderer has no ground; {} frames",
            config.world.display(),
            f.first,
            f.count
        ));
    }
    if let Some(f) = uncovered {
        p.errors.push(format!(
            "over areas[{}] the camera's footprint holds fewer than {MIN_LANDMARKS} landmarks of the map {} at {}: the route over that observation area leaves the map; {} frames",
            f.first_value,
            config.map.display(),
            f.first,
            f.count
        ));
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nadir_footprint_spans_the_image_at_its_height() {
        let config = crate::pipeline::scenario::default_config();
        // 1000 m above flat ground at 200 m, flying north: image x (640 px)
        // points north, image y (480 px) east.
        let q = footprint(
            &config,
            &Vector3::new(0.0, 0.0, 1200.0),
            &Vector3::new(0.0, 50.0, 0.0),
            200.0,
        )
        .unwrap();
        let (along, across) = (320.0 / 554.0 * 1000.0, 240.0 / 554.0 * 1000.0);
        let ys: Vec<f64> = q.iter().map(|p| p.1).collect();
        let xs: Vec<f64> = q.iter().map(|p| p.0).collect();
        // Exact up to f64 rounding of kilometre coordinates.
        for (v, want) in [
            (ys.iter().cloned().fold(f64::MIN, f64::max), along),
            (xs.iter().cloned().fold(f64::MIN, f64::max), across),
        ] {
            assert!((v - want).abs() < 1e-6, "{v} against {want}");
        }
        assert!(inside(&q, 0.0, 0.0) && inside(&q, 400.0, 500.0));
        assert!(!inside(&q, 0.0, along + 1.0) && !inside(&q, across + 1.0, 0.0));
        // Under the ground there is no footprint.
        assert!(footprint(
            &config,
            &Vector3::new(0.0, 0.0, 100.0),
            &Vector3::zeros(),
            200.0
        )
        .is_none());
    }
}
