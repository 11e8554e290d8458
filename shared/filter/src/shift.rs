//! The part of a camera fix's error that persists from frame to frame, as a
//! state of the filter (docs/accuracy.md, "The noise model").
//!
//! A fix's error has a part new at every frame and a part the same
//! landmarks carry for as long as they stay in view: consecutive footprints
//! overlap by 99%, so the same keypoints, with the same offsets between the
//! map's orthophoto and the camera's image, are matched again. No scale of
//! the bearings' noise can carry the second part: averaging many fixes
//! shrinks a white error and not a shared one, and how many fixes the
//! filter averages depends on the filter (its process noise), not on the
//! fixes.
//!
//! [`ShiftPkf`] therefore augments the PKF's state with the shift `b` of
//! the position the bearings see, a first-order Gauss-Markov process per
//! world axis:
//!
//! ```text
//! b_{k+1} = a b_k + w_k,   a_i = exp(-Δt / T_i),   E[w wᵀ]_ij = Σ_b,ij (1 - a_i a_j)
//! ```
//!
//! whose stationary covariance is the persistent share of the frame's own
//! covariance, `Σ_b = S P_fix S` with `S = diag(c_m)`. A bearing then
//! measures `X + b`: its pseudo-measurement rows (eq. 6) in `b` are its rows
//! in the position. `P_fix` is the covariance of the position the frame's
//! bearings give on their own ([`Pkf::frame_position`]), because that is
//! what the filter takes: the fix's centre from all its inliers is as sure
//! horizontally but several times surer in height than the eight bearings
//! the filter gets. The white part has a factor `c_w` on the bearings'
//! noise, the same on every axis, and per axis a position error common to
//! the frame's bearings, `c_u` ([`ShiftPkf::common`]), for what an axis has
//! beyond `c_w`. `c_w`, `c_u`, `c_m` and `T` are measured against truth
//! (`lodestar fix-noise`), not tuned: from the frames' normalised error,
//! `c²` and its correlation `ρ₀` from one fix to the next, `c_m² = c² ρ₀`,
//! `T` from where that correlation has fallen to `ρ₀/e`, the white part
//! `c²(1 - ρ₀)` split into `c_w` and `c_u` ([`fit_fix_errors`]).

use std::f64::consts::E;

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::timeline::TimelineFilter;
use crate::update::joseph_step;
use crate::{BearingFrame, Correction, Estimate, Pkf};

/// The persistent part of the fixes' error, per world axis, relative to each
/// fix's own centre covariance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PersistentError {
    /// `c_m`: its standard deviation over the fix's own sigma (0: none).
    pub scale: Vector3<f64>,
    /// `T`: its correlation time, s (positive).
    pub time_constant_s: Vector3<f64>,
}

impl PersistentError {
    /// No persistent error: [`ShiftPkf`] is then the PKF's joint update.
    pub fn none() -> Self {
        Self {
            scale: Vector3::zeros(),
            time_constant_s: Vector3::repeat(1.0),
        }
    }
}

/// The PKF's state `(X, Y, Z, Vx, Vy, Vz)` with the bearings' shift
/// `(b_x, b_y, b_z)`, their covariance, and the shift's stationary covariance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShiftEstimate {
    /// Position, velocity and shift.
    pub x: SVector<f64, 9>,
    /// Their covariance.
    pub p: SMatrix<f64, 9, 9>,
    /// `Σ_b`, from the latest fix's centre covariance (zero before the first).
    pub level: Matrix3<f64>,
}

impl ShiftEstimate {
    /// `estimate` with no shift yet (the first fix sets its covariance).
    pub fn new(estimate: &Estimate) -> Self {
        let mut x = SVector::<f64, 9>::zeros();
        x.fixed_rows_mut::<6>(0).copy_from(&estimate.x);
        let mut p = SMatrix::<f64, 9, 9>::zeros();
        p.fixed_view_mut::<6, 6>(0, 0).copy_from(&estimate.p);
        Self {
            x,
            p,
            level: Matrix3::zeros(),
        }
    }

    /// The position and velocity, and their covariance: the UAV's estimate.
    pub fn estimate(&self) -> Estimate {
        Estimate {
            x: self.x.fixed_rows::<6>(0).into_owned(),
            p: self.p.fixed_view::<6, 6>(0, 0).into_owned(),
        }
    }

    /// The shift and its covariance.
    pub fn shift(&self) -> (Vector3<f64>, Matrix3<f64>) {
        (
            self.x.fixed_rows::<3>(6).into_owned(),
            self.p.fixed_view::<3, 3>(6, 6).into_owned(),
        )
    }

    /// The position the bearings see, `X + b`, as a six-state estimate whose
    /// position covariance is that of `X + b`: where each pair's noise
    /// (eq. 19) is evaluated.
    fn seen(&self) -> Estimate {
        let mut e = self.estimate();
        for i in 0..3 {
            e.x[i] += self.x[6 + i];
            for j in 0..3 {
                e.p[(i, j)] += self.p[(6 + i, 6 + j)] + self.p[(i, 6 + j)] + self.p[(6 + i, j)];
            }
        }
        e
    }

    /// True when every number is finite.
    pub fn is_finite(&self) -> bool {
        self.x.iter().all(|v| v.is_finite())
            && self.p.iter().all(|v| v.is_finite())
            && self.level.iter().all(|v| v.is_finite())
    }
}

/// The PKF with the fixes' persistent error as a state (see the module doc).
#[derive(Clone, Copy, Debug)]
pub struct ShiftPkf {
    /// The pseudo-measurements, their noise and the motion model.
    pub pkf: Pkf,
    /// The persistent error's model.
    pub persistent: PersistentError,
    /// `c_u` per world axis: the part of a frame's error that is new at
    /// every frame but common to all of its bearings, beyond what their own
    /// noise gives, over the frame's own sigma (0: none). A position error
    /// `u ~ N(0, S_u P_fix S_u)`, `S_u = diag(c_u)`, drawn anew for each
    /// frame: the bearings' noise has one factor for every axis, and this
    /// is what an axis needs beyond it.
    pub common: Vector3<f64>,
}

impl ShiftPkf {
    /// `a_i = exp(-Δt / T_i)`, the shift's decay over one tick.
    fn decay(&self) -> Vector3<f64> {
        self.persistent
            .time_constant_s
            .map(|t| (-self.pkf.model.dt / t).exp())
    }

    /// Eq. 10 for the motion, the Gauss-Markov step for the shift.
    pub fn predict(&self, state: &ShiftEstimate, accel: &Vector3<f64>) -> ShiftEstimate {
        let model = &self.pkf.model;
        let a = self.decay();
        let mut x = state.x;
        let motion = model.step(&state.x.fixed_rows::<6>(0).into_owned(), accel);
        x.fixed_rows_mut::<6>(0).copy_from(&motion);
        for i in 0..3 {
            x[6 + i] *= a[i];
        }
        let mut f = SMatrix::<f64, 9, 9>::zeros();
        f.fixed_view_mut::<6, 6>(0, 0).copy_from(&model.f());
        let mut q = SMatrix::<f64, 9, 9>::zeros();
        q.fixed_view_mut::<6, 6>(0, 0).copy_from(&model.q());
        for i in 0..3 {
            f[(6 + i, 6 + i)] = a[i];
            for j in 0..3 {
                q[(6 + i, 6 + j)] = state.level[(i, j)] * (1.0 - a[i] * a[j]);
            }
        }
        let p = f * state.p * f.transpose() + q;
        ShiftEstimate {
            x,
            p: (p + p.transpose()) * 0.5,
            level: state.level,
        }
    }

    /// The frame's bearings in one update of the state augmented with the
    /// frame's attitude error `ω` (as [`Pkf::correct_jointly`]) and its
    /// common white error `u` (see [`ShiftPkf::common`]), each pair with
    /// rows `[H_k  0  H_k,pos  L_k  H_k,pos]` in `(X, V, b, ω, u)`. The
    /// frame's fix covariance first sets the shift's level `Σ_b = S P_fix S`
    /// and the common error's `S_u P_fix S_u`; at the first fix the level is
    /// also the shift's covariance.
    pub fn correct_frame(
        &self,
        prior: &ShiftEstimate,
        frame: &BearingFrame,
    ) -> Correction<ShiftEstimate> {
        let mut start = *prior;
        let mut common = Matrix3::zeros();
        if let Some(fix) = frame.fix_covariance {
            let s = Matrix3::from_diagonal(&self.persistent.scale);
            let level = s * fix * s;
            if start.level == Matrix3::zeros() {
                start.p.fixed_view_mut::<3, 3>(6, 6).copy_from(&level);
            }
            start.level = level;
            let s_u = Matrix3::from_diagonal(&self.common);
            common = s_u * fix * s_u;
        }
        let seen = start.seen();
        let mut delta = SVector::<f64, 15>::zeros();
        let mut p = SMatrix::<f64, 15, 15>::zeros();
        p.fixed_view_mut::<9, 9>(0, 0).copy_from(&start.p);
        if let Some(sigma) = &frame.attitude_covariance {
            p.fixed_view_mut::<3, 3>(9, 9).copy_from(sigma);
        }
        p.fixed_view_mut::<3, 3>(12, 12).copy_from(&common);
        let mut accepted = 0;
        let mut rejected = Vec::new();
        for (i, b) in frame.bearings.iter().enumerate() {
            let m = match self.pkf.pseudo_measurement(&seen, b) {
                Ok(m) => m,
                Err(reason) => {
                    rejected.push((i, reason));
                    continue;
                }
            };
            let [l_phi, l_lambda] = self.pkf.attitude_rows(&seen, b);
            let mut h = SMatrix::<f64, 2, 15>::zeros();
            h.fixed_view_mut::<2, 6>(0, 0).copy_from(&m.h);
            h.fixed_view_mut::<2, 3>(0, 6)
                .copy_from(&m.h.fixed_view::<2, 3>(0, 0));
            h.fixed_view_mut::<1, 3>(0, 9).copy_from(&l_phi);
            h.fixed_view_mut::<1, 3>(1, 9).copy_from(&l_lambda);
            h.fixed_view_mut::<2, 3>(0, 12)
                .copy_from(&m.h.fixed_view::<2, 3>(0, 0));
            // m_k - H_k (X~ + b~), less what the pairs before it explain.
            let innovation = m.innovation - h * delta;
            match joseph_step(&delta, &p, &h, &innovation, &m.r) {
                Ok((d, q)) => {
                    delta = d;
                    p = q;
                    accepted += 1;
                }
                Err(reason) => rejected.push((i, reason)),
            }
        }
        if accepted == 0 {
            return Correction {
                estimate: start,
                accepted,
                rejected,
            };
        }
        let estimate = ShiftEstimate {
            x: start.x + delta.fixed_rows::<9>(0),
            p: p.fixed_view::<9, 9>(0, 0).into_owned(),
            level: start.level,
        };
        Correction {
            estimate,
            accepted,
            rejected,
        }
    }
}

impl TimelineFilter for ShiftPkf {
    type State = ShiftEstimate;

    fn predict_state(&self, state: &ShiftEstimate, accel: &Vector3<f64>) -> ShiftEstimate {
        self.predict(state, accel)
    }

    fn correct_state(
        &self,
        state: &ShiftEstimate,
        frame: &BearingFrame,
    ) -> Correction<ShiftEstimate> {
        self.correct_frame(state, frame)
    }
}

/// One camera fix measured against truth: its centre's error and its own
/// sigma, per world axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FixSample {
    /// The tick it was captured at.
    pub tick: u64,
    /// Fix centre minus the true position, m.
    pub error: Vector3<f64>,
    /// The fix's own standard deviation (its covariance's diagonal), m.
    pub sigma: Vector3<f64>,
}

/// The fixes' error model as measured from their errors, per world axis
/// (see [`fit_fix_errors`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FixErrorFit {
    /// Fixes measured.
    pub fixes: usize,
    /// `c²`: the mean square of the normalised error `z = e / σ`.
    pub c2: Vector3<f64>,
    /// `ρ₀`: the autocorrelation of `z` between fixes one tick apart, the
    /// persistent part's share of its variance.
    pub rho1: Vector3<f64>,
    /// The integrated autocorrelation time `1 + 2 Σ ρ(L)`, ticks.
    pub tau_ticks: Vector3<f64>,
    /// The white part's sigma factor per axis, `sqrt(c² (1 - ρ₀))`.
    pub white: Vector3<f64>,
    /// `c_w`: the bearings' factor, the least of [`FixErrorFit::white`]
    /// (their noise has one factor for every axis).
    pub white_scale: f64,
    /// `c_u`: what each axis's white part needs beyond `c_w`, common to a
    /// frame's bearings, `sqrt(white² - c_w²)` ([`ShiftPkf::common`]).
    pub common_scale: Vector3<f64>,
    /// `c_m = sqrt(c² ρ₀)` and `T`, where `ρ` falls to `ρ₀ / e`, per axis.
    pub persistent: PersistentError,
}

/// The lags up to which the autocorrelation is measured, ticks.
pub const MAX_LAG: usize = 600;
/// Fewer pairs than this at a lag say nothing about it.
const MIN_PAIRS: usize = 20;
/// A persistent share below this is none.
const MIN_SHARE: f64 = 0.02;

/// Fits the two-part error model to fixes measured against truth, ticks
/// `dt` seconds apart: per axis, `z = e / σ`; `c² = mean z²`; `ρ(L)` the
/// autocorrelation of `z` between fixes `L` ticks apart, summed up to its
/// first negative lag. A first-order Gauss-Markov part plus a white one has
/// `ρ(L) = ρ₀ a^L` for `L ≥ 1`, so `ρ₀ ≈ ρ(1)`, and `T` is where `ρ` has
/// fallen to `ρ(1)/e` (`(L - 1) Δt`), or `Δt Σ_{L≥1} ρ(L) / ρ₀` when it never
/// does. `None` with fewer than [`MIN_PAIRS`] fixes or a non-finite sample.
pub fn fit_fix_errors(samples: &[FixSample], dt: f64) -> Option<FixErrorFit> {
    let ok = |s: &FixSample| {
        s.error.iter().all(|v| v.is_finite()) && s.sigma.iter().all(|v| v.is_finite() && *v > 0.0)
    };
    if samples.len() < MIN_PAIRS || !samples.iter().all(ok) || !(dt.is_finite() && dt > 0.0) {
        return None;
    }
    let first = samples.iter().map(|s| s.tick).min()?;
    let last = samples.iter().map(|s| s.tick).max()?;
    let span = (last - first) as usize + 1;
    let (mut c2, mut rho1, mut tau) = (Vector3::zeros(), Vector3::zeros(), Vector3::zeros());
    let (mut scale, mut time_constant) = (Vector3::zeros(), Vector3::repeat(dt));
    let mut white = Vector3::zeros();
    for axis in 0..3 {
        // z by tick, NaN where there was no fix.
        let mut z = vec![f64::NAN; span];
        for s in samples {
            z[(s.tick - first) as usize] = s.error[axis] / s.sigma[axis];
        }
        let n = samples.len() as f64;
        let present = || z.iter().copied().filter(|v| !v.is_nan());
        let mean = present().sum::<f64>() / n;
        let var = present().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        c2[axis] = present().map(|v| v * v).sum::<f64>() / n;
        let rho = |lag: usize| -> Option<f64> {
            let (mut sum, mut pairs) = (0.0, 0usize);
            for t in 0..span.saturating_sub(lag) {
                let (a, b) = (z[t], z[t + lag]);
                if !a.is_nan() && !b.is_nan() {
                    sum += (a - mean) * (b - mean);
                    pairs += 1;
                }
            }
            (pairs >= MIN_PAIRS && var > 0.0).then(|| sum / pairs as f64 / var)
        };
        // ρ(L) up to its first negative lag: its area, and where it has
        // fallen to ρ(1)/e.
        let first = rho(1).unwrap_or(0.0).clamp(0.0, 1.0);
        let (mut area, mut previous, mut crossing) = (0.0, first, None);
        for lag in 1..=MAX_LAG {
            match rho(lag) {
                Some(r) if r >= 0.0 => {
                    area += r;
                    if crossing.is_none() && lag > 1 && r <= first / E {
                        // Linear between the lags either side of ρ(1)/e.
                        let f = (previous - first / E) / (previous - r).max(f64::EPSILON);
                        crossing = Some((lag - 1) as f64 - 1.0 + f);
                    }
                    previous = r;
                }
                _ => break,
            }
        }
        rho1[axis] = first;
        tau[axis] = 1.0 + 2.0 * area;
        white[axis] = (c2[axis] * (1.0 - first)).sqrt();
        if first >= MIN_SHARE {
            scale[axis] = (c2[axis] * first).sqrt();
            // A Gauss-Markov part has ρ(L) = ρ(1) exp(-(L - 1) Δt / T): it
            // falls to ρ(1)/e at L - 1 = T / Δt. That crossing is less
            // sensitive to the noisy tail than the area; the area is the
            // fallback when ρ never falls that far.
            let lags = crossing.unwrap_or(area / first);
            time_constant[axis] = (dt * lags).max(dt);
        }
    }
    let white_scale = white.min();
    Some(FixErrorFit {
        fixes: samples.len(),
        c2,
        rho1,
        tau_ticks: tau,
        white,
        white_scale,
        common_scale: white.map(|w| (w * w - white_scale * white_scale).max(0.0).sqrt()),
        persistent: PersistentError {
            scale,
            time_constant_s: time_constant,
        },
    })
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    use super::*;

    /// Fixes whose error is a white part and a Gauss-Markov part of known
    /// size and time, on a flight with gaps (fixes missing a tick in five):
    /// the fit finds both.
    #[test]
    fn the_fit_recovers_a_white_and_a_persistent_part() {
        let dt = 0.1f64;
        let (white, persistent): (Vector3<f64>, Vector3<f64>) =
            (Vector3::new(1.3, 1.2, 1.4), Vector3::new(1.0, 1.2, 0.7));
        let t: Vector3<f64> = Vector3::new(3.0, 5.0, 2.0);
        let a: Vector3<f64> = t.map(|t| (-dt / t).exp());
        let sigma: Vector3<f64> = Vector3::new(4.0, 5.0, 2.0);
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut n = || rng.sample::<f64, _>(StandardNormal);
        let mut b = Vector3::<f64>::zeros();
        let mut samples = Vec::new();
        for tick in 0..60_000u64 {
            for i in 0..3 {
                b[i] = a[i] * b[i] + persistent[i] * (1.0 - a[i] * a[i]).sqrt() * n();
            }
            if tick % 5 == 4 {
                continue;
            }
            let e = Vector3::from_fn(|i, _| sigma[i] * (b[i] + white[i] * n()));
            samples.push(FixSample {
                tick,
                error: e,
                sigma,
            });
        }
        let fit = fit_fix_errors(&samples, dt).unwrap();
        let c2 = white.component_mul(&white) + persistent.component_mul(&persistent);
        for i in 0..3 {
            // 48 000 fixes, ~1000 independent stretches of the slowest
            // part: c² and c_m within 10%, T within 20%.
            assert!((fit.c2[i] / c2[i] - 1.0).abs() < 0.1, "{fit:?}");
            let m = fit.persistent.scale[i];
            assert!(
                (m / persistent[i] - 1.0).abs() < 0.1,
                "axis {i}: c_m {m}, {fit:?}"
            );
            let ti = fit.persistent.time_constant_s[i];
            assert!((ti / t[i] - 1.0).abs() < 0.2, "axis {i}: T {ti}, {fit:?}");
        }
        // The bearings take the least white part (y's 1.2); the common
        // part tops each axis up to its own.
        assert!((fit.white_scale / white.min() - 1.0).abs() < 0.1, "{fit:?}");
        for i in 0..3 {
            let w = fit.white[i];
            assert!((w / white[i] - 1.0).abs() < 0.1, "axis {i}: {fit:?}");
            let topped = (fit.white_scale.powi(2) + fit.common_scale[i].powi(2)).sqrt();
            assert!((topped / w - 1.0).abs() < 1e-9, "axis {i}: {fit:?}");
        }
        assert_eq!(fit.common_scale.y, 0.0, "{fit:?}");
    }

    #[test]
    fn too_few_or_broken_fixes_give_no_fit() {
        let s = FixSample {
            tick: 0,
            error: Vector3::zeros(),
            sigma: Vector3::repeat(1.0),
        };
        assert!(fit_fix_errors(&[s; 5], 0.1).is_none());
        let mut many: Vec<_> = (0..100).map(|t| FixSample { tick: t, ..s }).collect();
        many[7].sigma.x = 0.0;
        assert!(fit_fix_errors(&many, 0.1).is_none());
    }
}
