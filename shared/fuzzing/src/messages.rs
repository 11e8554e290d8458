//! The shared-memory messages: every type of `lodestar-messages` built from
//! random and mutated bytes, exactly as a subscriber finds a sample in shared
//! memory, then [`Validate::validate`] and, for a valid message, what the
//! consuming stage does next (the filter's prediction and correction, RANSAC,
//! the controller, the true UAV's flight). A consumer invariant broken by a
//! validated message (a non-finite filter state, say) is a panic.

use std::mem::{size_of, MaybeUninit};
use std::path::Path;

use lodestar_control::TrackingController;
use lodestar_filter::{BearingNoise, ElevationForm, Estimate, Pkf, Timeline};
use lodestar_flight::{AccelerationLimits, MotionModel, ReferenceTrajectory, TrueUav};
use lodestar_geometry::{estimate_pose, PinholeCamera, PoseOptions};
use lodestar_messages::{
    padded, unpadded, BearingMsg, Command, CorrespondenceMsg, EstimateMsg, Fix, FixStatus,
    FrameHeader, Handover, Invalid, LauncherRequest, Matches, StageRequest, StageStats, Stamp,
    Tick, Truth, Validate,
};
use lodestar_stage::{bearing_frame, TickWindow};
use nalgebra::{Matrix6, Vector3, Vector6};
use rand::SeedableRng;

use crate::mutate::InputKind;
use crate::runner::{kind_of_debug, Rejected, SeedFile, Target};

/// A message type whose every field is a plain number or an array of them,
/// so that every bit pattern of its size is a value (true of every type in
/// `lodestar-messages`, whose crate doc promises it; `ZeroCopySend` needs it).
trait PlainMessage: Copy + 'static {}
impl PlainMessage for FrameHeader {}
impl PlainMessage for Tick {}
impl PlainMessage for Matches {}
impl PlainMessage for Fix {}
impl PlainMessage for EstimateMsg {}
impl PlainMessage for Command {}
impl PlainMessage for Truth {}
impl PlainMessage for StageStats {}
impl PlainMessage for StageRequest {}
impl PlainMessage for Handover {}
impl PlainMessage for LauncherRequest {}

/// The message in `bytes`, padded with zeros or cut to its size: what a
/// subscriber reads from a sample a broken or hostile publisher wrote.
fn decode<T: PlainMessage>(bytes: &[u8]) -> T {
    let mut buf = vec![0u8; size_of::<T>()];
    let n = bytes.len().min(buf.len());
    buf[..n].copy_from_slice(&bytes[..n]);
    // SAFETY: `buf` holds `size_of::<T>()` initialised bytes, and every bit
    // pattern is a valid `T` (PlainMessage: plain numbers only); the read is unaligned-safe.
    unsafe { std::ptr::read_unaligned(buf.as_ptr().cast::<T>()) }
}

/// The bytes of a message built field by field in zeroed memory (padding
/// stays zero, so every byte is initialised).
fn encode<T: PlainMessage>(fill: impl FnOnce(&mut T)) -> Vec<u8> {
    let mut slot = MaybeUninit::<T>::zeroed();
    // SAFETY: all-zero bytes are a valid `T` (plain numbers); `fill` assigns
    // fields, which leaves the zeroed padding as it is.
    let bytes = unsafe {
        fill(&mut *slot.as_mut_ptr());
        std::slice::from_raw_parts(slot.as_ptr().cast::<u8>(), size_of::<T>()).to_vec()
    };
    bytes
}

/// Frame pixels a [`FrameHeader`] is checked against.
const FRAME: (u32, u32) = (64, 48);

/// The seed camera: 640 x 480, f = 800 px.
fn camera() -> PinholeCamera {
    PinholeCamera::new(800.0, 800.0, 320.0, 240.0)
}

/// The seed camera centre, m: 1 km above the ground, looking straight down.
const CENTRE: [f64; 3] = [0.0, 0.0, 1000.0];

/// Ground landmarks around the nadir point and their pixels in the seed camera.
fn ground_views(n: usize) -> Vec<([f64; 2], [f64; 3])> {
    (0..n)
        .map(|i| {
            let a = i as f64 * 2.399_963; // golden angle: spread, not collinear
            let r = 30.0 + 8.0 * i as f64;
            let p = [r * a.cos(), r * a.sin(), 5.0 * (i % 3) as f64];
            // Nadir camera: A = diag(1, -1, -1), r' = A (p - b), c = K r' / r'_z.
            let rc = [p[0] - CENTRE[0], -(p[1] - CENTRE[1]), -(p[2] - CENTRE[2])];
            let c = camera();
            (
                [c.fx * rc[0] / rc[2] + c.cx, c.fy * rc[1] / rc[2] + c.cy],
                p,
            )
        })
        .collect()
}

/// One valid message of each type, as the pipeline would publish it.
fn seeds() -> Vec<(&'static str, Vec<u8>)> {
    let stamp = Stamp::new(1, 120, 12_000_000_000);
    vec![
        (
            "frame",
            encode::<FrameHeader>(|m| {
                m.stamp = stamp;
                m.width = FRAME.0;
                m.height = FRAME.1;
                m.intrinsics = [80.0, 80.0, 32.0, 24.0];
            }),
        ),
        (
            "tick",
            encode::<Tick>(|m| {
                m.stamp = stamp;
                m.applied_accel = [0.5, -0.2, 0.1];
                m.command_tick = 119;
                m.has_frame = 1;
            }),
        ),
        (
            "matches",
            encode::<Matches>(|m| {
                m.stamp = stamp;
                let views = ground_views(40);
                m.features = 900;
                m.count = views.len() as u32;
                m.guided = 1;
                m.prior_tick = 119;
                for (slot, (pixel, landmark)) in m.correspondences.iter_mut().zip(views) {
                    *slot = CorrespondenceMsg {
                        pixel,
                        landmark,
                        score: 0.8,
                    };
                }
            }),
        ),
        (
            "fix",
            encode::<Fix>(|m| {
                m.stamp = stamp;
                m.status = FixStatus::Ok as u32;
                m.matches = 40;
                m.inliers = 36;
                m.iterations = 12;
                m.gated = 38;
                m.rotation = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
                m.centre = CENTRE;
                m.centre_covariance = [[4.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 9.0]];
                m.attitude_covariance = [[1e-6, 0.0, 0.0], [0.0, 1e-6, 0.0], [0.0, 0.0, 1e-6]];
                m.rms_px = 0.9;
                let views = ground_views(8);
                m.bearing_count = views.len() as u32;
                for (slot, (_, l)) in m.bearings.iter_mut().zip(views) {
                    let d = [l[0] - CENTRE[0], l[1] - CENTRE[1], l[2] - CENTRE[2]];
                    *slot = BearingMsg {
                        landmark: l,
                        phi: d[1].atan2(d[0]),
                        lambda: d[2].atan2(d[0].hypot(d[1])),
                        tan_sigma: [2e-3, 2e-3],
                    };
                }
            }),
        ),
        (
            "estimate",
            encode::<EstimateMsg>(|m| {
                m.stamp = stamp;
                m.x = [10.0, -5.0, 1000.0, 40.0, 1.0, 0.0];
                for i in 0..6 {
                    m.p[i][i] = if i < 3 { 25.0 } else { 1.0 };
                }
                m.fix_applied = 1;
                m.accepted_bearings = 8;
            }),
        ),
        (
            "command",
            encode::<Command>(|m| {
                m.stamp = stamp;
                m.accel = [0.4, 0.1, -0.05];
            }),
        ),
        (
            "truth",
            encode::<Truth>(|m| {
                m.stamp = stamp;
                m.state = [12.0, -4.0, 1001.0, 40.0, 1.0, 0.0];
                m.reference = [10.0, -5.0, 1000.0];
                m.applied_accel = [0.4, 0.1, -0.05];
                m.command_tick = 119;
            }),
        ),
        (
            "stats",
            encode::<StageStats>(|m| {
                m.stamp = stamp;
                m.name = padded("ransac");
                m.pid = 4242;
                m.count = 120;
                m.service_us = [900.0, 1500.0, 2100.0, 2500.0, 2600.0];
                m.age_us = [30.0, 60.0, 90.0];
                m.last_tick = 120;
            }),
        ),
        (
            "request",
            encode::<StageRequest>(|m| {
                m.stamp = stamp;
                m.target_instance = 1;
                m.action = StageRequest::HAND_OVER;
                m.successor = 2;
            }),
        ),
        (
            "handover",
            encode::<Handover>(|m| {
                m.stamp = stamp;
                m.successor = 2;
                m.state_len = 42;
                for (i, v) in m.state.iter_mut().take(42).enumerate() {
                    *v = i as f64 * 0.5;
                }
            }),
        ),
        (
            "launcher",
            encode::<LauncherRequest>(|m| {
                m.stamp = stamp;
                m.stage = padded("pkf");
                m.binary = padded("target/release/lodestar-pkf");
                m.at_tick = 400;
            }),
        ),
    ]
}

/// Every message type, from random and mutated bytes.
pub struct Messages;

fn invalid(ty: &str, e: Invalid) -> Rejected {
    Rejected {
        kind: format!("{ty}: {}", kind_of_debug(&format!("{e:?}"))),
        message: e.to_string(),
    }
}

/// The tick window of a stage that has seen tick 120 (the seeds' tick) of a 1000-tick flight.
fn window() -> TickWindow {
    TickWindow::with_bounds(Some(120), 0, 64, 128, 100_000_000, 1000)
}

/// The filter as the pkf stage builds it for the default scenario.
fn filter() -> Pkf {
    Pkf {
        model: MotionModel {
            dt: 0.1,
            perturbation_sigma: 0.3,
        },
        noise: BearingNoise {
            landmark_sigma: Vector3::new(2.0, 2.0, 3.0),
            tan_phi_sigma: 2e-3,
            tan_lambda_sigma: 2e-3,
        },
        elevation: ElevationForm::Range,
    }
}

/// The estimate the filter has at the seeds' tick: near the seed camera.
fn prior() -> Estimate {
    Estimate {
        x: Vector6::new(5.0, 3.0, 990.0, 40.0, 0.0, 0.0),
        p: Matrix6::from_diagonal(&Vector6::new(100.0, 100.0, 100.0, 4.0, 4.0, 4.0)),
    }
}

fn assert_finite(what: &str, e: &Estimate) {
    assert!(
        e.is_finite(),
        "{what} left a non-finite filter state: {e:?}"
    );
}

impl Messages {
    /// Validates `bytes` as message `ty` and runs the consumer of a valid one.
    fn consume(ty: &str, bytes: &[u8]) -> Result<(), Invalid> {
        match ty {
            "frame" => decode::<FrameHeader>(bytes).validate_with_len((FRAME.0 * FRAME.1) as usize),
            "tick" => {
                let t = decode::<Tick>(bytes);
                t.validate()?;
                let w = window();
                w.check_at("tick", t.stamp.tick, 0)?;
                // The pkf stage predicts from its tick up to the message's with the applied acceleration.
                let mut timeline = Timeline::new(filter(), prior(), 120, 64);
                while timeline.current_tick() < t.stamp.tick {
                    timeline.advance(&Vector3::from(t.applied_accel));
                }
                assert_finite("a validated tick", timeline.current());
                Ok(())
            }
            "matches" => {
                let m = decode::<Matches>(bytes);
                m.validate()?;
                window().check_at("matches.stamp.tick", m.stamp.tick, 0)?;
                let pixels: Vec<_> = m.entries().iter().map(|c| c.pixel.into()).collect();
                let points: Vec<_> = m.entries().iter().map(|c| c.landmark.into()).collect();
                if let Ok(fix) =
                    estimate_pose(&camera(), &pixels, &points, &PoseOptions::default(), None)
                {
                    assert!(
                        fix.pose.centre.iter().all(|v| v.is_finite())
                            && fix.pose.rotation.iter().all(|v| v.is_finite()),
                        "a pose from validated matches is not finite: {:?}",
                        fix.pose
                    );
                }
                Ok(())
            }
            "fix" => {
                let f = decode::<Fix>(bytes);
                f.validate()?;
                window().check_at("fix.stamp.tick", f.stamp.tick, 0)?;
                // The pkf stage: a fix at its capture tick, at most the filter's tick.
                let mut timeline = Timeline::new(filter(), prior(), 120, 64);
                while timeline.current_tick() < f.stamp.tick {
                    timeline.advance(&Vector3::zeros());
                }
                if f.status() == Some(FixStatus::Ok) {
                    let frame = bearing_frame(&f, &filter(), 1.0);
                    if let Some(p) = frame.fix_covariance {
                        assert!(
                            p.iter().all(|v| v.is_finite()) && p.cholesky().is_some(),
                            "a validated fix's bearings gave a covariance that is not \
                             positive definite: {p:?}"
                        );
                    }
                    if let Ok(c) = timeline.correct_frame(f.stamp.tick, &frame) {
                        assert_finite("a validated fix", &c.estimate);
                    }
                    assert_finite("a validated fix", timeline.current());
                }
                Ok(())
            }
            "estimate" => {
                let e = decode::<EstimateMsg>(bytes);
                e.validate()?;
                window().check_at("estimate.stamp.tick", e.stamp.tick, 0)?;
                // The control stage: eq. 23 towards the reference at the estimate's tick.
                let reference = ReferenceTrajectory::through_waypoints(
                    &[
                        Vector3::new(0.0, 0.0, 1000.0),
                        Vector3::new(4000.0, 0.0, 1000.0),
                    ],
                    40.0,
                )
                .expect("two distinct waypoints");
                let controller = TrackingController {
                    dt: 0.1,
                    limits: AccelerationLimits::symmetric(3.0, 1.5),
                };
                let r = reference.at_tick(e.stamp.tick as usize, 0.1);
                let x = e.x;
                let a = controller.command(
                    &r,
                    &Vector3::new(x[0], x[1], x[2]),
                    &Vector3::new(x[3], x[4], x[5]),
                );
                let command = Command {
                    stamp: Stamp::new(0, e.stamp.tick, e.stamp.capture_ns),
                    accel: a.into(),
                };
                assert!(
                    command.validate().is_ok(),
                    "the command for a validated estimate is refused: {command:?}"
                );
                Ok(())
            }
            "command" => {
                let c = decode::<Command>(bytes);
                c.validate()?;
                window().check_at("command.stamp.tick", c.stamp.tick, 0)?;
                // The source flies the true UAV with it (saturated).
                let mut uav = TrueUav::new(
                    Vector6::new(0.0, 0.0, 1000.0, 40.0, 0.0, 0.0),
                    MotionModel {
                        dt: 0.1,
                        perturbation_sigma: 0.3,
                    },
                    AccelerationLimits::symmetric(3.0, 1.5),
                );
                let mut rng = rand::rngs::StdRng::seed_from_u64(1);
                let applied = uav.fly(&Vector3::from(c.accel), &mut rng);
                assert!(
                    applied.iter().all(|v| v.is_finite())
                        && uav.position().iter().all(|v| v.is_finite()),
                    "a validated command flew the UAV to a non-finite state"
                );
                Ok(())
            }
            "truth" => decode::<Truth>(bytes).validate(),
            "stats" => {
                let s = decode::<StageStats>(bytes);
                s.validate()?;
                let _ = s.name();
                Ok(())
            }
            "request" => decode::<StageRequest>(bytes).validate(),
            "handover" => {
                let h = decode::<Handover>(bytes);
                h.validate()?;
                let _ = h.state();
                Ok(())
            }
            "launcher" => {
                let l = decode::<LauncherRequest>(bytes);
                l.validate()?;
                let _ = (unpadded(&l.stage), unpadded(&l.binary));
                Ok(())
            }
            other => unreachable!("no message type {other}"),
        }
    }
}

impl Target for Messages {
    fn name(&self) -> &'static str {
        "messages"
    }
    fn prepare(&self, _seeds: &Path, _scratch: &Path) -> Result<Vec<SeedFile>, String> {
        Ok(seeds()
            .into_iter()
            .map(|(name, bytes)| SeedFile {
                name: name.into(),
                bytes,
                kind: InputKind::Binary,
            })
            .collect())
    }
    fn on_disk(&self) -> bool {
        false
    }
    fn run(&self, _scratch: &Path, file: &SeedFile, bytes: &[u8]) -> Result<(), Rejected> {
        Self::consume(&file.name, bytes).map_err(|e| invalid(&file.name, e))
    }
    /// A message error names the field (`fix.status`) or the layout version.
    fn names_its_input(&self, _scratch: &Path, file: &SeedFile, message: &str) -> bool {
        message.contains(&format!("{}.", file.name))
            || message.starts_with("message version")
            || message.starts_with("tick ")
    }
}
