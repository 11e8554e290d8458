//! The default scenario, like the paper's section 8: about 50 m/s with
//! substantial climbs and descents, observation areas with gaps between them,
//! landmark errors of a few metres.

use lodestar_filter::BearingNoise;
use lodestar_flight::{AccelerationLimits, MotionModel, ReferenceTrajectory};
use nalgebra::{Vector3, Vector6};
use serde_json::json;

/// A ground region where the map has landmarks (the paper's template areas).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObservationArea {
    /// West and east edges, m.
    pub x: (f64, f64),
    /// South and north edges, m.
    pub y: (f64, f64),
}

impl ObservationArea {
    /// True when `p` is over the area.
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        p.x >= self.x.0 && p.x <= self.x.1 && p.y >= self.y.0 && p.y <= self.y.1
    }
}

/// Everything a Monte Carlo flight needs.
#[derive(Clone, Debug)]
pub struct Scenario {
    /// Tick, s.
    pub dt: f64,
    /// Cruise speed of the reference, m/s.
    pub speed: f64,
    /// Reference waypoints, m.
    pub waypoints: Vec<Vector3<f64>>,
    /// Where landmarks can be seen.
    pub areas: Vec<ObservationArea>,
    /// Landmarks seen per frame inside an area.
    pub landmarks_per_frame: usize,
    /// A frame every this many ticks.
    pub frame_every: usize,
    /// Half field of view of the nadir camera, degrees.
    pub half_fov_deg: f64,
    /// Relief of the terrain the landmarks lie on, m.
    pub relief: f64,
    /// The perturbation `W`: standard deviation per tick of each velocity component, m/s.
    pub perturbation_sigma: f64,
    /// Airframe acceleration limits.
    pub limits: AccelerationLimits,
    /// The bearing error model.
    pub noise: BearingNoise,
    /// Standard deviations of the initial estimate: 3 positions (m), 3 velocities (m/s).
    pub initial_sigma: Vector6<f64>,
}

impl Default for Scenario {
    fn default() -> Self {
        let waypoints = vec![
            Vector3::new(0.0, 0.0, 1000.0),
            Vector3::new(2500.0, 600.0, 1300.0),
            Vector3::new(5000.0, -400.0, 900.0),
            Vector3::new(7500.0, 300.0, 1250.0),
            Vector3::new(10_000.0, 0.0, 1000.0),
        ];
        let mut s = Self {
            dt: 0.1,
            speed: 50.0,
            waypoints,
            areas: Vec::new(),
            landmarks_per_frame: 8,
            frame_every: 1,
            half_fov_deg: 30.0,
            relief: 300.0,
            perturbation_sigma: 0.1,
            limits: AccelerationLimits::symmetric(8.0, 5.0),
            noise: BearingNoise {
                landmark_sigma: Vector3::new(3.0, 3.0, 5.0),
                tan_phi_sigma: 2e-3,
                tan_lambda_sigma: 2e-3,
            },
            initial_sigma: Vector6::new(20.0, 20.0, 20.0, 2.0, 2.0, 2.0),
        };
        // Four 1.2 km square areas on the route (about 24 s of flight each)
        // with gaps of about 30 s between them; the flight starts inside the first.
        s.areas = [10.0, 65.0, 120.0, 175.0]
            .iter()
            .map(|&t| s.area_around_reference(t, 600.0))
            .collect();
        s
    }
}

impl Scenario {
    /// The motion model of eq. 2.
    pub fn model(&self) -> MotionModel {
        MotionModel {
            dt: self.dt,
            perturbation_sigma: self.perturbation_sigma,
        }
    }

    /// The reference trajectory.
    pub fn reference(&self) -> ReferenceTrajectory {
        ReferenceTrajectory::through_waypoints(&self.waypoints, self.speed)
            .expect("scenario waypoints are valid")
    }

    /// Ticks of the whole flight.
    pub fn ticks(&self) -> usize {
        (self.reference().duration() / self.dt).floor() as usize
    }

    /// The square of half side `half` m centred under the reference at `t` s.
    pub fn area_around_reference(&self, t: f64, half: f64) -> ObservationArea {
        let p = self.reference().at(t).position;
        ObservationArea {
            x: (p.x - half, p.x + half),
            y: (p.y - half, p.y + half),
        }
    }

    /// The parameters as `config.json` states them.
    pub fn to_json(&self) -> serde_json::Value {
        let v = |v: &Vector3<f64>| json!([v.x, v.y, v.z]);
        json!({
            "dt": self.dt,
            "speed_mps": self.speed,
            "waypoints": self.waypoints.iter().map(v).collect::<Vec<_>>(),
            "observation_areas": self.areas.iter().map(|a| json!({"x": [a.x.0, a.x.1], "y": [a.y.0, a.y.1]})).collect::<Vec<_>>(),
            "landmarks_per_frame": self.landmarks_per_frame,
            "frame_every_ticks": self.frame_every,
            "half_fov_deg": self.half_fov_deg,
            "terrain_relief_m": self.relief,
            "wind": {"perturbation_sigma_mps_per_tick": self.perturbation_sigma,
                     "model": "W = (0,0,0,Wx,Wy,Wz), white, N(0, sigma^2) per tick (eq. 2)"},
            "acceleration_limits": {"min": v(&self.limits.min), "max": v(&self.limits.max)},
            "landmark_error_sigma_m": v(&self.noise.landmark_sigma),
            "tan_phi_sigma": self.noise.tan_phi_sigma,
            "tan_lambda_sigma": self.noise.tan_lambda_sigma,
            "measurement_model": "tan(phi) = dy/dx - e_phi, tan(lambda) = dz/hypot(dx,dy) - e_lambda, d = true landmark - true position, true landmark = map landmark + e_xyz (eq. 3)",
            "initial_sigma": self.initial_sigma.iter().collect::<Vec<_>>(),
        })
    }
}
