//! What the launcher sees of a run: the truth, the ticks, the fixes, the
//! estimates and the commands, by tick; and the accuracy figures of the report.

use std::collections::BTreeMap;

use lodestar_geometry::{centre_bound, CameraPose, PinholeCamera};
use lodestar_messages::{Command, EstimateMsg, Fix, FixStatus, Matches, Tick, Truth};
use nalgebra::{Matrix3, Vector2, Vector3};
use serde_json::{json, Value};

/// One tick's figures.
#[derive(Clone, Copy, Debug, Default)]
pub struct TickRecord {
    /// The source published this tick.
    pub flown: bool,
    /// True position and velocity (none in a replay without truth).
    pub truth: Option<[f64; 6]>,
    /// Reference position.
    pub reference: Option<[f64; 3]>,
    /// Source's command deadline misses so far.
    pub misses_so_far: u64,
    /// A frame was captured.
    pub has_frame: bool,
    /// The fix's status and centre.
    pub fix: Option<(u32, [f64; 3])>,
    /// The fix's correspondences and inliers.
    pub fix_counts: (u32, u32),
    /// Standard deviations of the fix's centre, m.
    pub fix_sigma: [f64; 3],
    /// The position the fix's bearings give on their own and its standard
    /// deviations at unit white scale (`lodestar_stage::frame_position`).
    pub frame_fix: Option<([f64; 3], [f64; 3])>,
    /// The fix's inliers as a mask over its frame's matches (an accepted fix only).
    pub fix_inliers: Option<[u64; lodestar_messages::MAX_CORRESPONDENCES / 64]>,
    /// The true camera attitude of this tick's frame, when one was rendered.
    pub camera_rotation: Option<Matrix3<f64>>,
    /// Cramér-Rao bound of the fix's centre from its inliers at the true
    /// pose (`lodestar_geometry::crb`), m², and the pixel noise it assumes.
    pub fix_bound: Option<(Matrix3<f64>, f64)>,
    /// What the features stage kept at each step of matching this frame.
    pub funnel: Option<Funnel>,
    /// Correspondences gated in by the ransac stage.
    pub gated: u32,
    /// Correspondences, and inliers, within [`CORRECT_PX`] of their
    /// landmark's projection at the true pose.
    pub correct: Option<(u32, u32)>,
    /// Estimated position and its covariance.
    pub estimate: Option<([f64; 6], [[f64; 3]; 3])>,
    /// A command went out for this tick.
    pub commanded: bool,
    /// Capture to command publish, ns.
    pub e2e_ns: Option<u64>,
    /// Capture to the publish of this tick's matches, fix and estimate, ns
    /// (the first of each): with `e2e_ns`, which hop a slow tick lost its
    /// time in.
    pub hops_ns: [Option<u64>; 3],
}

/// Capture to publish of a stage's output, ns.
fn since_capture(stamp: &lodestar_messages::Stamp) -> u64 {
    stamp.publish_ns.saturating_sub(stamp.capture_ns)
}

/// A reprojection error at the true pose under this, px, makes a match correct
/// (the ransac stage's inlier threshold).
pub const CORRECT_PX: f64 = 3.0;

/// Per frame, the candidates left after each step of the features stage.
#[derive(Clone, Copy, Debug, Default)]
pub struct Funnel {
    /// Feature points detected.
    pub features: u32,
    /// Map landmarks projected into the predicted image.
    pub predicted: u32,
    /// Features with a landmark within the search radius.
    pub with_candidates: u32,
    /// Of those, passed the ratio test.
    pub ratio_passed: u32,
    /// Scale of the frame at detection.
    pub scale: f64,
}

/// A frame's correspondence: its pixel and its landmark's position.
pub type PixelAndLandmark = (Vector2<f64>, Vector3<f64>);

/// Everything recorded, by tick.
#[derive(Default)]
pub struct Trace {
    /// Per tick.
    pub ticks: BTreeMap<u64, TickRecord>,
    /// The newest truth.
    pub last_truth: Option<Truth>,
    /// The newest estimate.
    pub last_estimate: Option<EstimateMsg>,
    /// The newest command.
    pub last_command: Option<Command>,
    /// Newest tick of a matches message.
    pub last_matches_tick: Option<u64>,
    /// Newest tick of a fix.
    pub last_fix_tick: Option<u64>,
    /// A replay without `truth.csv`: the truth messages carry ticks only,
    /// and every accuracy figure is null.
    pub no_truth: bool,
    /// The on-board camera, for the fixes' Cramér-Rao bounds (none: no bounds).
    pub camera: Option<PinholeCamera>,
    /// Correspondences (pixel, landmark) of recent frames whose bound is not computed yet.
    pub pending_matches: BTreeMap<u64, Vec<PixelAndLandmark>>,
    /// The pkf stage's filter and `fix_noise.white_scale`, for the position
    /// each fix's bearings give on their own (none: not computed).
    pub frame_filter: Option<(lodestar_filter::Pkf, f64)>,
}

/// Frames of correspondences kept waiting for their fix and truth.
const PENDING_TICKS: u64 = 64;

fn newer(a: Option<u64>, b: u64) -> Option<u64> {
    Some(a.map_or(b, |a| a.max(b)))
}

impl Trace {
    /// Records a truth message.
    pub fn truth(&mut self, t: &Truth) {
        let r = self.ticks.entry(t.stamp.tick).or_default();
        r.flown = true;
        r.truth = (!self.no_truth).then_some(t.state);
        r.reference = Some(t.reference);
        r.misses_so_far = t.deadline_misses;
        let a = Matrix3::from_fn(|i, j| t.camera_rotation[i][j]);
        r.camera_rotation = (!self.no_truth && a != Matrix3::zeros()).then_some(a);
        if self.last_truth.is_none_or(|l| t.stamp.tick >= l.stamp.tick) {
            self.last_truth = Some(*t);
        }
        self.bound_fix(t.stamp.tick);
    }

    /// Records a frame's correspondences (for its fix's Cramér-Rao bound).
    pub fn matches(&mut self, m: &Matches) {
        let tick = m.stamp.tick;
        self.last_matches_tick = newer(self.last_matches_tick, tick);
        let r = self.ticks.entry(tick).or_default();
        r.hops_ns[0].get_or_insert(since_capture(&m.stamp));
        r.funnel.get_or_insert(Funnel {
            features: m.features,
            predicted: m.predicted_landmarks,
            with_candidates: m.with_candidates,
            ratio_passed: m.ratio_passed,
            scale: m.detection_scale,
        });
        if self.camera.is_none() || self.no_truth {
            return;
        }
        let entries = m
            .entries()
            .iter()
            .map(|c| (Vector2::from(c.pixel), Vector3::from(c.landmark)))
            .collect();
        self.pending_matches.entry(tick).or_insert(entries);
        let oldest = tick.saturating_sub(PENDING_TICKS);
        self.pending_matches = self.pending_matches.split_off(&oldest);
        self.bound_fix(tick);
    }

    /// The bound of the fix of `tick`, once its correspondences, inliers and
    /// true pose are all in (they arrive on three services in any order).
    fn bound_fix(&mut self, tick: u64) {
        let Some(camera) = self.camera else { return };
        let Some(r) = self.ticks.get_mut(&tick) else {
            return;
        };
        let (Some(inliers), Some(rotation), Some(t), None) =
            (&r.fix_inliers, r.camera_rotation, r.truth, r.fix_bound)
        else {
            return;
        };
        let Some(entries) = self.pending_matches.get(&tick) else {
            return;
        };
        let (pixels, points): (Vec<_>, Vec<_>) = entries.iter().copied().unzip();
        let inliers: Vec<usize> = (0..pixels.len())
            .filter(|&i| inliers[i / 64] & (1 << (i % 64)) != 0)
            .collect();
        let truth = CameraPose::new(rotation, Vector3::new(t[0], t[1], t[2]));
        r.fix_bound = centre_bound(&camera, &pixels, &points, &inliers, &truth)
            .map(|b| (b.covariance, b.pixel_sigma));
        let correct = |i: &usize| {
            camera
                .project(&truth, &points[*i])
                .is_some_and(|c| (c - pixels[*i]).norm() < CORRECT_PX)
        };
        r.correct = Some((
            (0..pixels.len()).filter(correct).count() as u32,
            inliers.iter().filter(|i| correct(i)).count() as u32,
        ));
        self.pending_matches.remove(&tick);
    }

    /// Records a tick message.
    pub fn tick(&mut self, t: &Tick) {
        self.ticks.entry(t.stamp.tick).or_default().has_frame = t.has_frame == 1;
    }

    /// Records a fix (the first one of its tick counts).
    pub fn fix(&mut self, f: &Fix) {
        let r = self.ticks.entry(f.stamp.tick).or_default();
        r.hops_ns[1].get_or_insert(since_capture(&f.stamp));
        if r.fix.is_none() {
            r.fix = Some((f.status, f.centre));
            r.fix_counts = (f.matches, f.inliers);
            r.gated = f.gated;
            r.fix_sigma = std::array::from_fn(|i| f.centre_covariance[i][i].max(0.0).sqrt());
            if f.status == FixStatus::Ok as u32 {
                r.fix_inliers = Some(f.inlier_mask);
                r.frame_fix = self.frame_filter.as_ref().and_then(|(pkf, white)| {
                    let frame = lodestar_stage::bearing_frame(f, pkf, *white);
                    let (c, p) = lodestar_stage::frame_position(pkf, *white, f, &frame)?;
                    Some((c.into(), std::array::from_fn(|i| p[(i, i)].sqrt())))
                });
            }
        }
        self.last_fix_tick = newer(self.last_fix_tick, f.stamp.tick);
        self.bound_fix(f.stamp.tick);
    }

    /// Records an estimate.
    pub fn estimate(&mut self, e: &EstimateMsg) {
        let r = self.ticks.entry(e.stamp.tick).or_default();
        r.hops_ns[2].get_or_insert(since_capture(&e.stamp));
        let p = std::array::from_fn(|i| std::array::from_fn(|j| e.p[i][j]));
        r.estimate = Some((e.x, p));
        if self
            .last_estimate
            .is_none_or(|l| e.stamp.tick >= l.stamp.tick)
        {
            self.last_estimate = Some(*e);
        }
    }

    /// Records a command.
    pub fn command(&mut self, c: &Command) {
        let r = self.ticks.entry(c.stamp.tick).or_default();
        r.commanded = true;
        r.e2e_ns.get_or_insert(since_capture(&c.stamp));
        if self
            .last_command
            .is_none_or(|l| c.stamp.tick >= l.stamp.tick)
        {
            self.last_command = Some(*c);
        }
    }

    /// The newest tick of the flight seen.
    pub fn current_tick(&self) -> u64 {
        self.last_truth.map_or(0, |t| t.stamp.tick)
    }

    /// Frames captured in `[from, to]` that never produced a fix.
    pub fn lost_frames(&self, from: u64, to: u64) -> u64 {
        self.ticks
            .range(from..=to)
            .filter(|(_, r)| r.has_frame && r.fix.is_none())
            .count() as u64
    }

    /// Frames of ticks in `[from, to]` (every `frame_every`-th tick has one)
    /// that were never captured (the source was down) or never produced a
    /// fix: what an outage cost.
    pub fn outage_lost_frames(&self, from: u64, to: u64, frame_every: u32) -> u64 {
        let every = u64::from(frame_every.max(1));
        self.ticks
            .range(from..=to)
            .filter(|(k, r)| r.flown && *k % every == 0 && (!r.has_frame || r.fix.is_none()))
            .count() as u64
    }

    /// Command deadline misses of the source in `[from, to]`.
    pub fn misses_between(&self, from: u64, to: u64) -> u64 {
        let at = |k: u64| {
            self.ticks
                .range(..=k)
                .next_back()
                .map_or(0, |(_, r)| r.misses_so_far)
        };
        at(to).saturating_sub(at(from.saturating_sub(1)))
    }

    /// Writes `trace.csv`: per tick the truth, the reference, the estimate
    /// with its position variances, and the fix.
    pub fn write_csv(&self, path: &std::path::Path) -> std::io::Result<()> {
        use std::fmt::Write as _;
        let mut out = String::from(
            "tick,x,y,z,vx,vy,vz,ref_x,ref_y,ref_z,est_x,est_y,est_z,est_vx,est_vy,est_vz,pxx,pyy,pzz,fix_status,fix_x,fix_y,fix_z,fix_sx,fix_sy,fix_sz,matches,inliers,crb_sx,crb_sy,crb_sz,crb_pixel_sigma,features,predicted_landmarks,with_candidates,ratio_passed,detection_scale,gated,correct_matches,correct_inliers,matches_ms,fix_ms,estimate_ms,command_ms,frame_x,frame_y,frame_z,frame_sx,frame_sy,frame_sz\n",
        );
        // Shortest text that reads back to the same f64: the trace is exact,
        // so two flights compare bit for bit.
        let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
        let u = |v: Option<u32>| v.map_or(String::new(), |v| v.to_string());
        // Latencies to the microsecond.
        let ms = |v: Option<u64>| v.map_or(String::new(), |v| format!("{:.3}", v as f64 / 1e6));
        for (k, r) in &self.ticks {
            let t = r.truth;
            let e = r.estimate;
            let f = r.fix;
            let b = r.fix_bound;
            let bound_sigma = |i: usize| b.map(|b| b.0[(i, i)].max(0.0).sqrt());
            let _ = writeln!(
                out,
                "{k},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.3},{:.3},{:.3},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                opt(t.map(|t| t[0])), opt(t.map(|t| t[1])), opt(t.map(|t| t[2])),
                opt(t.map(|t| t[3])), opt(t.map(|t| t[4])), opt(t.map(|t| t[5])),
                opt(r.reference.map(|p| p[0])), opt(r.reference.map(|p| p[1])), opt(r.reference.map(|p| p[2])),
                opt(e.map(|e| e.0[0])), opt(e.map(|e| e.0[1])), opt(e.map(|e| e.0[2])),
                opt(e.map(|e| e.0[3])), opt(e.map(|e| e.0[4])), opt(e.map(|e| e.0[5])),
                opt(e.map(|e| e.1[0][0])), opt(e.map(|e| e.1[1][1])), opt(e.map(|e| e.1[2][2])),
                f.map_or(String::new(), |f| f.0.to_string()),
                opt(f.map(|f| f.1[0])), opt(f.map(|f| f.1[1])), opt(f.map(|f| f.1[2])),
                r.fix_sigma[0], r.fix_sigma[1], r.fix_sigma[2],
                r.fix_counts.0, r.fix_counts.1,
                opt(bound_sigma(0)), opt(bound_sigma(1)), opt(bound_sigma(2)),
                opt(b.map(|b| b.1)),
                u(r.funnel.map(|f| f.features)), u(r.funnel.map(|f| f.predicted)),
                u(r.funnel.map(|f| f.with_candidates)), u(r.funnel.map(|f| f.ratio_passed)),
                opt(r.funnel.map(|f| f.scale)), r.gated,
                u(r.correct.map(|c| c.0)), u(r.correct.map(|c| c.1)),
                ms(r.hops_ns[0]), ms(r.hops_ns[1]), ms(r.hops_ns[2]), ms(r.e2e_ns),
                opt(r.frame_fix.map(|f| f.0[0])), opt(r.frame_fix.map(|f| f.0[1])),
                opt(r.frame_fix.map(|f| f.0[2])), opt(r.frame_fix.map(|f| f.1[0])),
                opt(r.frame_fix.map(|f| f.1[1])), opt(r.frame_fix.map(|f| f.1[2])),
            );
        }
        std::fs::write(path, out)
    }

    /// Whether the end-to-end latency stayed bounded: the mean over the last
    /// quarter of the ticks is within 25% (plus 2 ms) of the first quarter's.
    /// Growing queues would show as a rising latency.
    pub fn latency_bounded(&self) -> Option<bool> {
        let e: Vec<f64> = self
            .ticks
            .values()
            .filter_map(|r| r.e2e_ns)
            .map(|v| v as f64)
            .collect();
        let q = e.len() / 4;
        if q < 5 {
            return None;
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        Some(mean(&e[e.len() - q..]) <= 1.25 * mean(&e[..q]) + 2e6)
    }

    /// Frames captured.
    pub fn frames(&self) -> u64 {
        self.ticks.values().filter(|r| r.has_frame).count() as u64
    }

    /// The report's `accuracy` block: errors of the estimate against the
    /// truth over the whole flight and over the observation areas, tracking
    /// error against the reference, ANEES (position NEES / 3), the NEES of
    /// each axis alone (`e_i² / P_ii`, 1 when honest), the 95% bounds an
    /// honest filter's ANEES and per-axis NEES keep over a flight of this
    /// length and correlation (`anees_bounds95`, `nees_per_axis_bounds95`,
    /// from `nees_correlation_ticks`, the NEES's integrated autocorrelation
    /// time) and fixes.
    pub fn accuracy(&self, areas: &[[f64; 4]]) -> Value {
        let (mut sq, mut n, mut sq_obs, mut n_obs, mut max_err) =
            (0.0, 0usize, 0.0, 0usize, 0.0f64);
        // The NEES tick by tick, per axis and whole (over 3): their means are
        // the report's, their correlation in time sets how far an honest
        // flight's means may stray from 1.
        let mut nees_series: [Vec<f64>; 4] = Default::default();
        let (mut track_sq, mut n_track) = (0.0, 0usize);
        let mut fixes = 0u64;
        let mut fix_errors = Vec::new();
        // Per bounded fix: |error| / sqrt(tr CRB), sqrt(tr CRB), and error² / CRB per axis.
        let (mut ratios, mut bounds, mut axis_nees) = (Vec::new(), Vec::new(), [0.0; 3]);
        for r in self.ticks.values() {
            if let Some((status, centre)) = r.fix {
                if status == FixStatus::Ok as u32 {
                    fixes += 1;
                    if let Some(t) = r.truth {
                        let e = Vector3::from(centre) - Vector3::new(t[0], t[1], t[2]);
                        fix_errors.push(e.norm());
                        if let Some((c, _)) = r.fix_bound {
                            let bound = c.trace().max(0.0).sqrt();
                            ratios.push(e.norm() / bound);
                            bounds.push(bound);
                            for (i, n) in axis_nees.iter_mut().enumerate() {
                                *n += e[i] * e[i] / c[(i, i)];
                            }
                        }
                    }
                }
            }
            let Some(t) = r.truth else { continue };
            let truth = Vector3::new(t[0], t[1], t[2]);
            if let Some(reference) = r.reference {
                track_sq += (truth - Vector3::from(reference)).norm_squared();
                n_track += 1;
            }
            let Some((x, p)) = r.estimate else { continue };
            let e = Vector3::new(x[0], x[1], x[2]) - truth;
            sq += e.norm_squared();
            n += 1;
            max_err = max_err.max(e.norm());
            let inside = areas
                .iter()
                .any(|a| truth.x >= a[0] && truth.x <= a[2] && truth.y >= a[1] && truth.y <= a[3]);
            if inside {
                sq_obs += e.norm_squared();
                n_obs += 1;
            }
            let cov = Matrix3::from_fn(|i, j| p[i][j]);
            if let Some(inv) = cov.try_inverse() {
                let m = (e.transpose() * inv * e)[(0, 0)];
                if m.is_finite() {
                    nees_series[3].push(m / 3.0);
                    for (i, series) in nees_series[..3].iter_mut().enumerate() {
                        series.push(e[i] * e[i] / cov[(i, i)]);
                    }
                }
            }
        }
        let rms = |s: f64, n: usize| {
            if n == 0 {
                f64::NAN
            } else {
                (s / n as f64).sqrt()
            }
        };
        let median = quantile(&mut fix_errors, 0.5);
        let bounded = ratios.len();
        let axis_nees = axis_nees.map(|n| finite(n / bounded as f64));
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64; // NaN when empty
        let estimate_axis_nees: Vec<_> = nees_series[..3].iter().map(|v| finite(mean(v))).collect();
        // 95% bounds of an honest flight's ANEES and per-axis NEES over this
        // flight's length and correlation (lodestar_stats::consistency).
        let bounds_of = |series: &[f64], dof: usize| {
            let tau = lodestar_stats::integrated_autocorrelation_time(series);
            let (lo, hi) = lodestar_stats::nees_mean_bounds95(series.len(), tau, dof);
            (finite(tau), [finite(lo), finite(hi)])
        };
        let (nees_tau, anees_bounds) = bounds_of(&nees_series[3], 3);
        let axis_bounds: Vec<_> = (0..3).map(|i| bounds_of(&nees_series[i], 1).1).collect();
        json!({
            "position_rmse_m": finite(rms(sq, n)),
            "position_rmse_observed_m": finite(rms(sq_obs, n_obs)),
            "max_position_error_m": finite(if n == 0 { f64::NAN } else { max_err }),
            "tracking_rmse_m": finite(rms(track_sq, n_track)),
            "anees": finite(mean(&nees_series[3])),
            "nees_per_axis": estimate_axis_nees,
            "anees_bounds95": anees_bounds,
            "nees_per_axis_bounds95": axis_bounds,
            "nees_correlation_ticks": nees_tau,
            "nees_samples": nees_series[3].len(),
            "fixes": fixes,
            "estimated_ticks": n,
            "observed_ticks": n_obs,
            "fix_error_median_m": finite(median),
            "fix_bound": {
                "fixes": bounded,
                "crb_median_m": finite(quantile(&mut bounds, 0.5)),
                "ratio_median": finite(quantile(&mut ratios, 0.5)),
                "ratio_p95": finite(quantile(&mut ratios, 0.95)),
                "axis_error_sq_over_crb": axis_nees,
            },
        })
    }
}

/// The `p` quantile of `v` (nearest rank; NaN when empty); sorts `v`.
fn quantile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// JSON has no NaN: a missing figure is `null`.
pub fn finite(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}
