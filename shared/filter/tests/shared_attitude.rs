//! Bearings of one camera fix share its attitude error. Monte Carlo over
//! frames whose eight bearings are all turned by one random rotation (and
//! each by its own pixel noise): the PKF's joint update, which models the
//! shared part, must be unbiased with an honest covariance; taking the same
//! bearings one at a time as independent must not be (so the test can tell).

use lodestar_filter::{Bearing, BearingFilter, BearingNoise, ElevationForm, Estimate, Pkf};
use lodestar_flight::MotionModel;
use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

const TRIALS: usize = 400;
/// Per-axis attitude error of the fix, rad (roll, pitch large, yaw small:
/// what a nadir P3P fix gives).
const ATTITUDE_SIGMA: [f64; 3] = [3e-3, 3e-3, 1e-3];
/// Each bearing's own angular error, rad (about a pixel at f = 554 px).
const PIXEL_SIGMA: f64 = 1.8e-3;

fn pkf() -> Pkf {
    Pkf {
        model: MotionModel {
            dt: 0.1,
            perturbation_sigma: 0.1,
        },
        noise: BearingNoise {
            landmark_sigma: Vector3::new(0.01, 0.01, 0.01),
            tan_phi_sigma: 0.0,
            tan_lambda_sigma: 0.0,
        },
        elevation: ElevationForm::Range,
    }
}

fn normal3(rng: &mut impl Rng) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.sample(StandardNormal))
}

/// Standard deviations of `(tan phi, tan lambda)` of direction `d` under an
/// isotropic angular error `sigma`: `δφ = σ / cos λ`, `δλ = σ`.
fn tan_sigma(d: &Vector3<f64>, sigma: f64) -> [f64; 2] {
    let (phi, lambda) = (d.y.atan2(d.x), d.z.atan2(d.x.hypot(d.y)));
    let (cp, cl) = (phi.cos(), lambda.cos());
    [sigma / (cl * cp * cp), sigma / (cl * cl)]
}

/// Mean position NEES and mean error over the trials, for the joint update
/// (`joint`) or the bearings taken one at a time as independent.
fn monte_carlo(joint: bool) -> (f64, Vector3<f64>) {
    let filter = pkf();
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let truth = Vector3::new(100.0, -50.0, 1000.0);
    let prior_sigma = 30.0;
    let attitude = Matrix3::from_diagonal(&Vector3::from(ATTITUDE_SIGMA).map(|s| s * s));
    let (mut nees, mut mean_error) = (0.0, Vector3::zeros());
    for _ in 0..TRIALS {
        let start = truth + normal3(&mut rng) * prior_sigma;
        let prior = Estimate {
            x: Vector6::new(start.x, start.y, start.z, 0.0, 0.0, 0.0),
            p: Matrix6::from_diagonal(&Vector6::new(900.0, 900.0, 900.0, 1.0, 1.0, 1.0)),
        };
        // One rotation for the whole frame.
        let omega = Vector3::from(ATTITUDE_SIGMA).component_mul(&normal3(&mut rng));
        let turn = Rotation3::new(omega);
        let bearings: Vec<Bearing> = (0..8)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / 8.0 + 0.3;
                let landmark = Vector3::new(
                    truth.x + 280.0 * a.cos(),
                    truth.y + 210.0 * a.sin(),
                    (i * 7) as f64,
                );
                let d = (landmark - truth).normalize();
                let own = Rotation3::new(normal3(&mut rng) * PIXEL_SIGMA);
                let measured = own * (turn * d);
                let mut b = Bearing::exact(&Vector3::zeros(), &measured);
                b.landmark = landmark;
                b.tan_sigma = Some(tan_sigma(&measured, PIXEL_SIGMA));
                b
            })
            .collect();
        let c = if joint {
            filter.correct_jointly(&prior, &bearings, &attitude)
        } else {
            filter.correct(&prior, &bearings)
        };
        // Eight finite bearings of distant landmarks: none to reject.
        assert_eq!(c.accepted, 8);
        let e = c.estimate.position() - truth;
        let p = c.estimate.position_covariance();
        nees += (e.transpose() * p.try_inverse().unwrap() * e)[0] / TRIALS as f64;
        mean_error += e / TRIALS as f64;
    }
    (nees, mean_error)
}

#[test]
fn the_joint_update_is_consistent_when_bearings_share_the_attitude_error() {
    let (nees, mean_error) = monte_carlo(true);
    // The mean of 400 χ²₃ draws: 3 with a standard deviation of 0.12; a
    // first-order filter on these geometries stays within ±0.5 (measured 2.79).
    assert!(
        (2.5..=3.5).contains(&nees),
        "joint update: mean position NEES {nees:.2}, expected 3"
    );
    // Unbiased: the shared error moves the position by about 3 m (1000 m
    // times 3 mrad), so its mean over 400 frames is within 0.5 m (standard
    // error 3 / √400 = 0.15 m an axis; measured 0.16 m).
    assert!(
        mean_error.norm() < 0.5,
        "joint update: mean error {mean_error:?}"
    );
    let (independent, _) = monte_carlo(false);
    eprintln!("NEES joint {nees:.3}, mean error {mean_error:?}; independent {independent:.2}");
    // Measured NEES 42.4 taken as independent against 2.79 jointly (15x):
    // 3x tells the two updates apart with a factor of five to spare.
    assert!(
        independent > 3.0 * nees,
        "taken as independent the bearings must look overconfident: NEES {independent:.1}"
    );
}
