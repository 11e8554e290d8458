//! The prediction the features and ransac stages are guided by: the filter's
//! newest estimate carried forward to the frame's tick (paper sec. 5).

use lodestar_geometry::{CameraPose, PosePrior};
use lodestar_messages::EstimateMsg;
use nalgebra::{Matrix3, Matrix6, Vector3};

use crate::config::PipelineConfig;

/// The pose prior for a frame at `tick` from `estimate` (of an earlier or the
/// same tick): centre `X~` and its covariance `P~` predicted with constant
/// velocity, the nadir attitude along the estimated heading, attitude
/// uncertainty from the camera's jitter and the heading's uncertainty.
pub fn pose_prior(config: &PipelineConfig, estimate: &EstimateMsg, tick: u64) -> PosePrior {
    let p = Matrix6::from_fn(|i, j| estimate.p[i][j]);
    let x = Vector3::new(estimate.x[0], estimate.x[1], estimate.x[2]);
    let v = Vector3::new(estimate.x[3], estimate.x[4], estimate.x[5]);
    let ahead = tick.saturating_sub(estimate.stamp.tick) as f64 * config.dt;
    let centre = x + v * ahead;
    // Cov(x + t v) = Pxx + t (Pxv + Pvx) + t² Pvv, plus the wind's random walk.
    let pxx = p.fixed_view::<3, 3>(0, 0).into_owned();
    let pxv = p.fixed_view::<3, 3>(0, 3).into_owned();
    let pvv = p.fixed_view::<3, 3>(3, 3).into_owned();
    let steps = ahead / config.dt;
    let wind = config.perturbation_sigma.powi(2) * steps * ahead * ahead / 3.0;
    let centre_covariance =
        pxx + (pxv + pxv.transpose()) * ahead + pvv * ahead * ahead + Matrix3::identity() * wind;
    let speed = v.x.hypot(v.y).max(1.0);
    let heading = v.y.atan2(v.x);
    let heading_sigma = (pvv[(0, 0)] + pvv[(1, 1)]).max(0.0).sqrt() / speed;
    let jitter = config.camera.attitude_sigma;
    let s = config.landmark_sigma;
    PosePrior {
        pose: CameraPose::looking_down(centre, heading),
        centre_covariance: (centre_covariance + centre_covariance.transpose()) * 0.5,
        landmark_covariance: Matrix3::from_diagonal(&Vector3::new(
            s[0] * s[0],
            s[1] * s[1],
            s[2] * s[2],
        )),
        // Both enter as independent errors; the sum of variances, per axis.
        attitude_sigma: (jitter * jitter + heading_sigma * heading_sigma)
            .sqrt()
            .min(0.5),
        pixel_sigma: config.pixel_sigma,
    }
}

/// What is known before the first fix: the launch point (the reference's
/// start, where the flight begins, or a recorded flight's initial estimate)
/// within the initial standard deviations.
pub fn launch_estimate(config: &PipelineConfig) -> Option<EstimateMsg> {
    let start = config.launch_state().ok()?;
    let mut e = EstimateMsg::default();
    e.stamp.version = lodestar_messages::VERSION;
    e.x.copy_from_slice(start.as_slice());
    for (i, s) in config.initial_sigma.iter().enumerate() {
        e.p[i][i] = s * s;
    }
    Some(e)
}

/// An estimate message's 42 numbers (state, then covariance row-major), for hand-over.
pub fn estimate_to_state(e: &EstimateMsg) -> Vec<f64> {
    let mut s: Vec<f64> = e.x.to_vec();
    s.extend(e.p.iter().flatten());
    s
}

/// The PKF's hand-over state, from the estimate it last published (the
/// PKF's own hand-over and crash recovery's alike): the estimate's 42
/// numbers; whether it waits for its tick's fix and that frame's capture
/// time (`[1, capture_ns]`, or `[0, 0]`); its late-fix count; then, from
/// 45, the shift, the joint covariance and the shift's level, row-major
/// (138 in all).
pub fn pkf_state(e: &EstimateMsg, waiting_capture_ns: Option<u64>) -> Vec<f64> {
    let mut s = estimate_to_state(e);
    match waiting_capture_ns {
        Some(capture_ns) => s.extend([1.0, capture_ns as f64]),
        None => s.extend([0.0, 0.0]),
    }
    s.push(e.late_fixes as f64);
    s.extend(e.shift);
    s.extend(e.joint_p.iter().flatten());
    s.extend(e.shift_level.iter().flatten());
    s
}

/// Where [`pkf_state`]'s numbers end: the estimate's 42, the wait's 2, the
/// late-fix count, then the shift (3), the joint covariance (81) and the
/// shift's level (9).
pub const PKF_STATE_LEN: usize = 45 + 3 + 81 + 9;
const _: () = assert!(PKF_STATE_LEN <= lodestar_messages::HANDOVER_STATE_LEN);

/// The PKF's hand-over state read back: the inverse of [`pkf_state`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PkfHandover {
    /// The estimate, with its late-fix count; its shift, joint covariance
    /// and level are zero when the state came without them.
    pub estimate: EstimateMsg,
    /// Whether the state carried the shift's part (a predecessor of 42 or
    /// 45 numbers did not: the shift then starts afresh).
    pub has_shift: bool,
    /// The capture time of the frame whose fix the predecessor waited for.
    pub waiting_capture_ns: Option<u64>,
}

/// Reads a [`pkf_state`] back, at `tick`; `None` with fewer than the
/// estimate's 42 numbers.
pub fn pkf_from_state(state: &[f64], tick: u64) -> Option<PkfHandover> {
    let mut estimate = estimate_from_state(state, tick)?;
    let mut waiting_capture_ns = None;
    if state.len() >= 45 {
        if state[42] == 1.0 {
            waiting_capture_ns = Some(state[43] as u64);
        }
        estimate.late_fixes = state[44] as u64;
    }
    let has_shift = state.len() >= PKF_STATE_LEN;
    if has_shift {
        let shift = &state[45..PKF_STATE_LEN];
        estimate.shift.copy_from_slice(&shift[..3]);
        for i in 0..9 {
            estimate.joint_p[i].copy_from_slice(&shift[3 + 9 * i..12 + 9 * i]);
        }
        for i in 0..3 {
            estimate.shift_level[i].copy_from_slice(&shift[84 + 3 * i..87 + 3 * i]);
        }
    }
    Some(PkfHandover {
        estimate,
        has_shift,
        waiting_capture_ns,
    })
}

/// The inverse of [`estimate_to_state`], at `tick`.
pub fn estimate_from_state(state: &[f64], tick: u64) -> Option<EstimateMsg> {
    if state.len() < 42 {
        return None;
    }
    let mut e = EstimateMsg::default();
    e.stamp.version = lodestar_messages::VERSION;
    e.stamp.tick = tick;
    e.x.copy_from_slice(&state[..6]);
    for i in 0..6 {
        e.p[i].copy_from_slice(&state[6 + 6 * i..12 + 6 * i]);
    }
    Some(e)
}

/// The hand-over state of a stage whose only state is its prior: the
/// estimate's 42 numbers and its tick (empty without one).
pub fn prior_to_state(prior: Option<&EstimateMsg>) -> Vec<f64> {
    prior.map_or_else(Vec::new, |p| {
        let mut s = estimate_to_state(p);
        s.push(p.stamp.tick as f64);
        s
    })
}

/// The inverse of [`prior_to_state`].
pub fn prior_from_state(state: &[f64]) -> Option<EstimateMsg> {
    (state.len() == 43)
        .then(|| estimate_from_state(state, state[42] as u64))
        .flatten()
}

/// The newest estimate a guided stage (features, ransac) steers by: the
/// launch estimate until the filter's first one arrives.
#[derive(Clone, Copy, Debug)]
pub struct Guide {
    estimate: Option<EstimateMsg>,
}

impl Guide {
    /// Starts from the launch point.
    pub fn new(config: &PipelineConfig) -> Self {
        Self {
            estimate: launch_estimate(config),
        }
    }

    /// Takes the newest of `estimates`. Feed it through the stage's
    /// [`crate::TickWindow`] (`Input::drain_within`): an estimate stamped far
    /// ahead would otherwise stay the newest for good and the guide would
    /// never move again.
    pub fn update(&mut self, estimates: impl IntoIterator<Item = EstimateMsg>) {
        for e in estimates {
            if self.estimate.is_none_or(|p| e.stamp.tick >= p.stamp.tick) {
                self.estimate = Some(e);
            }
        }
    }

    /// The estimate, if any.
    pub fn estimate(&self) -> Option<&EstimateMsg> {
        self.estimate.as_ref()
    }

    /// The hand-over state ([`prior_to_state`]).
    pub fn to_state(&self) -> Vec<f64> {
        prior_to_state(self.estimate.as_ref())
    }

    /// Takes a predecessor's state; keeps its own when the state is empty.
    pub fn restore(&mut self, state: &[f64]) {
        if let Some(e) = prior_from_state(state) {
            self.estimate = Some(e);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An estimate whose every number differs.
    fn estimate() -> EstimateMsg {
        let mut e = EstimateMsg::default();
        e.stamp.tick = 7;
        let mut n = 0.0;
        let mut next = || {
            n += 1.25;
            n
        };
        e.x = std::array::from_fn(|_| next());
        e.p = std::array::from_fn(|_| std::array::from_fn(|_| next()));
        e.shift = std::array::from_fn(|_| next());
        e.joint_p = std::array::from_fn(|_| std::array::from_fn(|_| next()));
        e.shift_level = std::array::from_fn(|_| std::array::from_fn(|_| next()));
        e.late_fixes = 11;
        e
    }

    #[test]
    fn the_pkf_state_reads_back_as_written() {
        let e = estimate();
        for waiting in [None, Some(123_456_789)] {
            let state = pkf_state(&e, waiting);
            assert_eq!(state.len(), PKF_STATE_LEN);
            let back = pkf_from_state(&state, 7).unwrap();
            assert!(back.has_shift);
            assert_eq!(back.waiting_capture_ns, waiting);
            assert_eq!(back.estimate.x, e.x);
            assert_eq!(back.estimate.p, e.p);
            assert_eq!(back.estimate.shift, e.shift);
            assert_eq!(back.estimate.joint_p, e.joint_p);
            assert_eq!(back.estimate.shift_level, e.shift_level);
            assert_eq!(back.estimate.late_fixes, 11);
        }
    }

    #[test]
    fn a_state_without_the_shift_reads_back_without_it() {
        let state = pkf_state(&estimate(), Some(5));
        let back = pkf_from_state(&state[..45], 7).unwrap();
        assert!(!back.has_shift);
        assert_eq!(back.waiting_capture_ns, Some(5));
        assert_eq!(back.estimate.shift, [0.0; 3]);
        let bare = pkf_from_state(&state[..42], 7).unwrap();
        assert_eq!(
            (bare.waiting_capture_ns, bare.estimate.late_fixes),
            (None, 0)
        );
        assert!(pkf_from_state(&state[..41], 7).is_none());
    }
}
