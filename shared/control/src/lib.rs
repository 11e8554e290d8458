//! Locally optimal control of the paper's section 6.
//!
//! Minimising, one step ahead and per axis,
//! `E{(X(t_{k+1}) - X_nom(t_{k+1}))² + ((V(t_{k+1}) - V_nom(t_{k+1})) Δt)²}`
//! under eq. 2 gives eq. 22-23:
//!
//! ```text
//! a(t_k) = a_nom(t_k) + 2 / (5 Δt²) (X_nom(t_k) - X^(t_k)) + 6 / (5 Δt) (V_nom(t_k) - V^(t_k))
//! ```
//!
//! saturated axis by axis to the airframe's limits. With a perfect state the
//! error dynamics `(e, ė Δt)` have eigenvalues 0 and 0.6 per tick, so the
//! tracking error converges geometrically once the command leaves saturation.
#![deny(missing_docs)]

use lodestar_flight::{AccelerationLimits, ReferencePoint};
use nalgebra::Vector3;

/// The eq. 23 controller.
#[derive(Clone, Copy, Debug)]
pub struct TrackingController {
    /// Tick `Δt`, s.
    pub dt: f64,
    /// Per-axis acceleration limits (the saturation after eq. 22).
    pub limits: AccelerationLimits,
}

impl TrackingController {
    /// Eq. 23 before saturation.
    pub fn unsaturated(
        &self,
        reference: &ReferencePoint,
        position: &Vector3<f64>,
        velocity: &Vector3<f64>,
    ) -> Vector3<f64> {
        let dt = self.dt;
        reference.acceleration
            + (reference.position - position) * (2.0 / (5.0 * dt * dt))
            + (reference.velocity - velocity) * (6.0 / (5.0 * dt))
    }

    /// The command: eq. 23 saturated per axis. A non-finite estimate gives the
    /// nominal acceleration (saturated), never a NaN command.
    pub fn command(
        &self,
        reference: &ReferencePoint,
        position: &Vector3<f64>,
        velocity: &Vector3<f64>,
    ) -> Vector3<f64> {
        let a = self.unsaturated(reference, position, velocity);
        if a.iter().all(|v| v.is_finite()) {
            self.limits.saturate(&a)
        } else {
            self.limits.saturate(&reference.acceleration)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lodestar_flight::{MotionModel, ReferenceTrajectory, TrueUav};
    use rand::SeedableRng;

    fn setup() -> (ReferenceTrajectory, TrackingController, MotionModel) {
        let w = [
            Vector3::new(0.0, 0.0, 1000.0),
            Vector3::new(3000.0, 600.0, 1400.0),
            Vector3::new(6000.0, -400.0, 900.0),
        ];
        let r = ReferenceTrajectory::through_waypoints(&w, 50.0).unwrap();
        let limits = AccelerationLimits::symmetric(6.0, 4.0);
        (
            r,
            TrackingController { dt: 0.1, limits },
            MotionModel {
                dt: 0.1,
                perturbation_sigma: 0.0,
            },
        )
    }

    #[test]
    fn with_the_true_state_the_error_converges_within_the_limits() {
        let (reference, controller, model) = setup();
        let start = reference.at_tick(0, 0.1);
        // Start 80 m off and 5 m/s slow: far outside what one saturated tick can fix.
        let mut state = lodestar_flight::State::zeros();
        state
            .fixed_rows_mut::<3>(0)
            .copy_from(&(start.position + Vector3::new(80.0, -60.0, 40.0)));
        state
            .fixed_rows_mut::<3>(3)
            .copy_from(&(start.velocity * 0.9));
        let mut uav = TrueUav::new(state, model, controller.limits);
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let mut errors = Vec::new();
        for k in 0..800 {
            let r = reference.at_tick(k, 0.1);
            let a = controller.command(
                &r,
                &uav.position(),
                &uav.state.fixed_rows::<3>(3).into_owned(),
            );
            // The contract: every command is saturated into the limits.
            for i in 0..3 {
                assert!(a[i] >= controller.limits.min[i] && a[i] <= controller.limits.max[i]);
            }
            uav.fly(&a, &mut rng);
            errors.push((uav.position() - reference.at_tick(k + 1, 0.1).position).norm());
        }
        // Under saturation eq. 23 overshoots (its gains are one-step optimal,
        // not time optimal): the error swings through zero several times with
        // decaying amplitude and is gone after about 56 s here. It is below
        // 1 cm over the last 20 s, and never exceeds the initial 108 m offset
        // (|(80, -60, 40)| = 107.7 m). Measured: 2.8e-6 m late, 107.3 m at worst.
        let late = errors[600..].iter().cloned().fold(0.0, f64::max);
        assert!(late < 0.01, "max error over the last 20 s: {late} m");
        let worst = errors.iter().cloned().fold(0.0, f64::max);
        assert!(worst <= 108.0, "error grew to {worst} m");
    }

    #[test]
    fn nan_estimate_gives_a_finite_command() {
        let (reference, controller, _) = setup();
        let a = controller.command(
            &reference.at(0.0),
            &Vector3::new(f64::NAN, 0.0, 0.0),
            &Vector3::zeros(),
        );
        assert!(a.iter().all(|v| v.is_finite()));
    }
}
