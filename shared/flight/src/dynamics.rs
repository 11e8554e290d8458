//! Eq. 2: `X(t_{k+1}) = F X(t_k) + B a(t_k) + W(t_k)`.

use nalgebra::{Matrix3, Matrix6, Matrix6x3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::State;

/// The linear motion model of eq. 2 with its perturbation statistics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotionModel {
    /// Tick `Δt`, s.
    pub dt: f64,
    /// Standard deviation of each component of `W` per tick (velocity rows), m/s.
    pub perturbation_sigma: f64,
}

impl MotionModel {
    /// `F`: position integrates velocity over `Δt` (eq. 2).
    pub fn f(&self) -> Matrix6<f64> {
        let mut f = Matrix6::identity();
        for i in 0..3 {
            f[(i, i + 3)] = self.dt;
        }
        f
    }

    /// `B`: `Δt²/2` on the positions, `Δt` on the velocities (eq. 2).
    pub fn b(&self) -> Matrix6x3<f64> {
        let mut b = Matrix6x3::zeros();
        for i in 0..3 {
            b[(i, i)] = 0.5 * self.dt * self.dt;
            b[(i + 3, i)] = self.dt;
        }
        b
    }

    /// `Q = E[W Wᵀ]`: `W = (0, 0, 0, Wx, Wy, Wz)` enters the velocity rows only.
    pub fn q(&self) -> Matrix6<f64> {
        let mut q = Matrix6::zeros();
        let v = self.perturbation_sigma * self.perturbation_sigma;
        for i in 3..6 {
            q[(i, i)] = v;
        }
        q
    }

    /// The noise-free step `F X + B a`.
    #[inline]
    pub fn step(&self, x: &State, accel: &Vector3<f64>) -> State {
        let dt = self.dt;
        let half = 0.5 * dt * dt;
        State::new(
            x[0] + x[3] * dt + accel.x * half,
            x[1] + x[4] * dt + accel.y * half,
            x[2] + x[5] * dt + accel.z * half,
            x[3] + accel.x * dt,
            x[4] + accel.y * dt,
            x[5] + accel.z * dt,
        )
    }
}

/// Per-axis acceleration limits `[a_min, a_max]` of the airframe, m/s².
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AccelerationLimits {
    /// Lower bound per axis.
    pub min: Vector3<f64>,
    /// Upper bound per axis.
    pub max: Vector3<f64>,
}

impl AccelerationLimits {
    /// Symmetric limits `±horizontal` on x and y, `±vertical` on z.
    pub fn symmetric(horizontal: f64, vertical: f64) -> Self {
        Self {
            min: Vector3::new(-horizontal, -horizontal, -vertical),
            max: Vector3::new(horizontal, horizontal, vertical),
        }
    }

    /// The command clamped into the limits, axis by axis (the saturation of sec. 6).
    pub fn saturate(&self, a: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(
            a.x.clamp(self.min.x, self.max.x),
            a.y.clamp(self.min.y, self.max.y),
            a.z.clamp(self.min.z, self.max.z),
        )
    }
}

/// The true UAV: flies eq. 2 with the perturbation drawn each tick and the
/// commanded acceleration saturated by the airframe.
#[derive(Clone, Debug)]
pub struct TrueUav {
    /// Current true state.
    pub state: State,
    /// The motion model it follows.
    pub model: MotionModel,
    /// What the airframe can do.
    pub limits: AccelerationLimits,
}

impl TrueUav {
    /// A UAV at `state`.
    pub fn new(state: State, model: MotionModel, limits: AccelerationLimits) -> Self {
        Self {
            state,
            model,
            limits,
        }
    }

    /// One tick with `command`; returns the acceleration actually applied.
    pub fn fly(&mut self, command: &Vector3<f64>, rng: &mut impl Rng) -> Vector3<f64> {
        let applied = self.limits.saturate(command);
        let mut next = self.model.step(&self.state, &applied);
        for i in 3..6 {
            let w: f64 = StandardNormal.sample(rng);
            next[i] += w * self.model.perturbation_sigma;
        }
        self.state = next;
        applied
    }

    /// Position part of the state.
    pub fn position(&self) -> Vector3<f64> {
        self.state.fixed_rows::<3>(0).into_owned()
    }
}

/// `F P Fᵀ + Q` written out for the block structure of `F` (used by every filter).
pub fn propagate_covariance(model: &MotionModel, p: &Matrix6<f64>) -> Matrix6<f64> {
    let f = model.f();
    let mut next = f * p * f.transpose() + model.q();
    // Keep it exactly symmetric.
    next = (next + next.transpose()) * 0.5;
    next
}

/// The position block of a 6x6 covariance.
pub fn position_block(p: &Matrix6<f64>) -> Matrix3<f64> {
    p.fixed_view::<3, 3>(0, 0).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_matches_f_and_b() {
        let m = MotionModel {
            dt: 0.1,
            perturbation_sigma: 0.0,
        };
        let x = State::new(1.0, 2.0, 3.0, 50.0, -5.0, 2.0);
        let a = Vector3::new(1.0, -2.0, 0.5);
        let expected = m.f() * x + m.b() * a;
        // The same arithmetic in another order: f64 rounding of 50 m/s values.
        assert!((m.step(&x, &a) - expected).norm() < 1e-12);
    }

    #[test]
    fn saturation_clamps_each_axis() {
        let l = AccelerationLimits::symmetric(5.0, 3.0);
        let a = l.saturate(&Vector3::new(10.0, -1.0, -7.0));
        assert_eq!(a, Vector3::new(5.0, -1.0, -3.0));
    }

    #[test]
    fn perturbation_has_the_configured_spread() {
        let m = MotionModel {
            dt: 0.1,
            perturbation_sigma: 0.5,
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut sum_sq = 0.0;
        let n = 20_000;
        for _ in 0..n {
            let mut uav = TrueUav::new(State::zeros(), m, AccelerationLimits::symmetric(9.0, 9.0));
            uav.fly(&Vector3::zeros(), &mut rng);
            sum_sq += uav.state[3] * uav.state[3];
        }
        let sigma = (sum_sq / n as f64).sqrt();
        // A standard deviation from 20,000 draws has a standard error of
        // σ / √(2n) = 0.0025: 0.02 is 8 of them (measured 0.5012).
        assert!((sigma - 0.5).abs() < 0.02, "{sigma}");
    }

    use rand::SeedableRng;
}
