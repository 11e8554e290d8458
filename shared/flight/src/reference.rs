//! The reference trajectory: waypoints flown at about constant speed, as a
//! C² cubic spline in time per axis, with its nominal velocity and
//! acceleration.
//!
//! Waypoint times come from the chord lengths at the cruise speed; a natural
//! cubic spline through them is smooth in acceleration, so the nominal
//! acceleration `a_nom` of eq. 22-23 is continuous. For the discrete model we
//! take `a_nom(t_k) = (V(t_{k+1}) - V(t_k)) / Δt`: eq. 2 then reproduces the
//! reference velocity exactly and its position to within the jerk term.

use nalgebra::Vector3;

/// The reference at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReferencePoint {
    /// Nominal position, m.
    pub position: Vector3<f64>,
    /// Nominal velocity, m/s.
    pub velocity: Vector3<f64>,
    /// Nominal acceleration, m/s².
    pub acceleration: Vector3<f64>,
}

/// A natural cubic spline of one axis over knot times.
#[derive(Clone, Debug)]
struct Spline {
    t: Vec<f64>,
    y: Vec<f64>,
    /// Second derivatives at the knots.
    m: Vec<f64>,
}

impl Spline {
    fn natural(t: &[f64], y: &[f64]) -> Self {
        let n = t.len();
        let mut m = vec![0.0; n];
        if n > 2 {
            // Tridiagonal system for the interior second derivatives (Thomas algorithm).
            let h: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
            let mut diag = vec![0.0; n];
            let mut rhs = vec![0.0; n];
            for i in 1..n - 1 {
                diag[i] = 2.0 * (h[i - 1] + h[i]);
                rhs[i] = 6.0 * ((y[i + 1] - y[i]) / h[i] - (y[i] - y[i - 1]) / h[i - 1]);
            }
            for i in 2..n - 1 {
                let w = h[i - 1] / diag[i - 1];
                diag[i] -= w * h[i - 1];
                rhs[i] -= w * rhs[i - 1];
            }
            for i in (1..n - 1).rev() {
                let upper = if i + 1 < n - 1 { h[i] * m[i + 1] } else { 0.0 };
                m[i] = (rhs[i] - upper) / diag[i];
            }
        }
        Self {
            t: t.to_vec(),
            y: y.to_vec(),
            m,
        }
    }

    /// Value, first and second derivative at `time` (clamped to the knot range).
    fn eval(&self, time: f64) -> (f64, f64, f64) {
        let n = self.t.len();
        let time = time.clamp(self.t[0], self.t[n - 1]);
        let i = match self.t.partition_point(|&tk| tk <= time) {
            0 => 0,
            k if k >= n => n - 2,
            k => k - 1,
        };
        let h = self.t[i + 1] - self.t[i];
        let a = (self.t[i + 1] - time) / h;
        let b = (time - self.t[i]) / h;
        let (m0, m1) = (self.m[i], self.m[i + 1]);
        let (y0, y1) = (self.y[i], self.y[i + 1]);
        let value = a * y0 + b * y1 + ((a * a * a - a) * m0 + (b * b * b - b) * m1) * h * h / 6.0;
        let slope = (y1 - y0) / h + ((1.0 - 3.0 * a * a) * m0 + (3.0 * b * b - 1.0) * m1) * h / 6.0;
        let curvature = a * m0 + b * m1;
        (value, slope, curvature)
    }
}

/// A reference trajectory through waypoints.
#[derive(Clone, Debug)]
pub struct ReferenceTrajectory {
    axes: [Spline; 3],
    duration: f64,
}

impl ReferenceTrajectory {
    /// Through `waypoints` at about `speed` m/s. Needs at least two distinct waypoints.
    pub fn through_waypoints(waypoints: &[Vector3<f64>], speed: f64) -> Option<Self> {
        if waypoints.len() < 2 || speed.is_nan() || speed <= 0.0 {
            return None;
        }
        let mut times = vec![0.0];
        for w in waypoints.windows(2) {
            let d = (w[1] - w[0]).norm();
            if d.is_nan() || d <= 0.0 {
                return None;
            }
            times.push(times.last().unwrap() + d / speed);
        }
        let axis = |k: usize| {
            let y: Vec<f64> = waypoints.iter().map(|w| w[k]).collect();
            Spline::natural(&times, &y)
        };
        Some(Self {
            axes: [axis(0), axis(1), axis(2)],
            duration: *times.last().unwrap(),
        })
    }

    /// Flight time from the first to the last waypoint, s.
    pub fn duration(&self) -> f64 {
        self.duration
    }

    /// The continuous reference at time `t`.
    pub fn at(&self, t: f64) -> ReferencePoint {
        let e: [(f64, f64, f64); 3] = [
            self.axes[0].eval(t),
            self.axes[1].eval(t),
            self.axes[2].eval(t),
        ];
        ReferencePoint {
            position: Vector3::new(e[0].0, e[1].0, e[2].0),
            velocity: Vector3::new(e[0].1, e[1].1, e[2].1),
            acceleration: Vector3::new(e[0].2, e[1].2, e[2].2),
        }
    }

    /// The reference at tick `k` of length `dt`, with the discrete nominal
    /// acceleration `(V(t_{k+1}) - V(t_k)) / Δt` (see the module doc).
    pub fn at_tick(&self, k: usize, dt: f64) -> ReferencePoint {
        let now = self.at(k as f64 * dt);
        let next = self.at((k + 1) as f64 * dt);
        ReferencePoint {
            acceleration: (next.velocity - now.velocity) / dt,
            ..now
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trajectory() -> ReferenceTrajectory {
        let w = [
            Vector3::new(0.0, 0.0, 1000.0),
            Vector3::new(2000.0, 400.0, 1300.0),
            Vector3::new(4000.0, -300.0, 900.0),
            Vector3::new(6000.0, 200.0, 1200.0),
        ];
        ReferenceTrajectory::through_waypoints(&w, 50.0).unwrap()
    }

    #[test]
    fn passes_through_waypoints_at_about_cruise_speed() {
        let r = trajectory();
        // The spline interpolates its knots: f64 rounding of km coordinates
        // (6000 m x 2.2e-16 = 1.3e-12 m) is far below 1e-9.
        assert!((r.at(0.0).position - Vector3::new(0.0, 0.0, 1000.0)).norm() < 1e-9);
        assert!((r.at(r.duration()).position - Vector3::new(6000.0, 200.0, 1200.0)).norm() < 1e-9);
        for k in 0..100 {
            let speed = r.at(r.duration() * k as f64 / 100.0).velocity.norm();
            // Measured 47.2 to 54.5 m/s along this route (knot times from
            // chords at 50 m/s); the band leaves 7 m/s either side.
            assert!((40.0..62.0).contains(&speed), "speed {speed}");
        }
    }

    #[test]
    fn derivatives_are_consistent() {
        let r = trajectory();
        let t = 37.3;
        let h = 1e-4;
        let num_v = (r.at(t + h).position - r.at(t - h).position) / (2.0 * h);
        let num_a = (r.at(t + h).velocity - r.at(t - h).velocity) / (2.0 * h);
        // Central differences: rounding eps |x| / h = 2.2e-16 x 6000 m / 1e-4 s
        // = 1.3e-8 m/s for v (measured 1.3e-9), less for a (measured 3.5e-11);
        // truncation h²/6 |d³x/dt³| is smaller still. 1e-5 is far above both.
        assert!((num_v - r.at(t).velocity).norm() < 1e-5);
        assert!((num_a - r.at(t).acceleration).norm() < 1e-5);
    }

    #[test]
    fn discrete_nominal_acceleration_reproduces_the_reference() {
        let r = trajectory();
        let dt = 0.1;
        let mut worst: f64 = 0.0;
        for k in 0..500 {
            let now = r.at_tick(k, dt);
            let next = r.at_tick(k + 1, dt);
            let predicted_v = now.velocity + now.acceleration * dt;
            let predicted_p = now.position + now.velocity * dt + now.acceleration * (0.5 * dt * dt);
            // Exact by the choice of a_nom (module doc) up to f64 rounding of
            // 50 m/s; measured 0 on all 500 ticks.
            assert!((predicted_v - next.velocity).norm() < 1e-9);
            worst = worst.max((predicted_p - next.position).norm());
        }
        // The jerk term: under a millimetre per tick on this trajectory
        // (measured 5.8e-6 m at worst over 500 ticks).
        assert!(worst < 1e-3, "{worst}");
    }

    #[test]
    fn rejects_bad_waypoints() {
        assert!(ReferenceTrajectory::through_waypoints(&[Vector3::zeros()], 50.0).is_none());
        assert!(ReferenceTrajectory::through_waypoints(
            &[Vector3::zeros(), Vector3::zeros()],
            50.0
        )
        .is_none());
    }
}
