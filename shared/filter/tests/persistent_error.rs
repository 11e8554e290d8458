//! Fixes whose error persists from frame to frame (the same landmarks,
//! matched again). Monte Carlo over flights whose every frame of eight
//! bearings is seen from the true position moved by a Gauss-Markov shift,
//! and each frame turned by its own attitude error and each bearing by its
//! own pixel noise: the shift filter, which models the persistent part, must
//! be unbiased with an honest covariance; the PKF's joint update, which takes
//! each frame's error as new, must not be (so the test can tell). And frames
//! that are, besides, each seen from a position moved by a white error
//! common to their bearings (larger on some axes than the bearings' own
//! noise gives): the shift filter with that common part must stay honest,
//! and without it must not.

use lodestar_filter::{
    Bearing, BearingFilter, BearingFrame, BearingNoise, ElevationForm, Estimate, PersistentError,
    Pkf, ShiftEstimate, ShiftPkf,
};
use lodestar_flight::MotionModel;
use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

const FLIGHTS: usize = 40;
const TICKS: usize = 300;
/// Ticks before the NEES is counted: a few correlation times.
const SETTLE: usize = 100;
const ATTITUDE_SIGMA: [f64; 3] = [2e-3, 2e-3, 1e-3];
const PIXEL_SIGMA: f64 = 1.8e-3;
/// The fix's own centre sigma the persistent part is scaled to, m.
const FIX_SIGMA: [f64; 3] = [4.0, 4.0, 2.5];
/// `c_m` and `T`: the persistent part as large as the fix's own sigma,
/// lasting 4 s (what `lodestar fix-noise` measures on the default world).
const PERSISTENT: PersistentError = PersistentError {
    scale: Vector3::new(1.0, 1.0, 1.0),
    time_constant_s: Vector3::new(4.0, 4.0, 4.0),
};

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
/// isotropic angular error `sigma`.
fn tan_sigma(d: &Vector3<f64>, sigma: f64) -> [f64; 2] {
    let (phi, lambda) = (d.y.atan2(d.x), d.z.atan2(d.x.hypot(d.y)));
    let (cp, cl) = (phi.cos(), lambda.cos());
    [sigma / (cl * cp * cp), sigma / (cl * cl)]
}

/// One frame of eight bearings from `seen` (the true position plus the
/// shift, and the common error), all turned by one attitude error and each
/// by its own noise.
fn frame(rng: &mut impl Rng, seen: &Vector3<f64>) -> BearingFrame {
    let attitude = Matrix3::from_diagonal(&Vector3::from(ATTITUDE_SIGMA).map(|s| s * s));
    let turn = Rotation3::new(Vector3::from(ATTITUDE_SIGMA).component_mul(&normal3(rng)));
    let bearings = (0..8)
        .map(|i| {
            let a = i as f64 * std::f64::consts::TAU / 8.0 + 0.3;
            let landmark = Vector3::new(
                seen.x + 280.0 * a.cos(),
                seen.y + 210.0 * a.sin(),
                (i * 7) as f64,
            );
            let d = (landmark - seen).normalize();
            let measured = Rotation3::new(normal3(rng) * PIXEL_SIGMA) * (turn * d);
            let mut b = Bearing::exact(&Vector3::zeros(), &measured);
            b.landmark = landmark;
            b.tan_sigma = Some(tan_sigma(&measured, PIXEL_SIGMA));
            b
        })
        .collect();
    BearingFrame {
        bearings,
        attitude_covariance: Some(attitude),
        fix_covariance: Some(Matrix3::from_diagonal(
            &Vector3::from(FIX_SIGMA).map(|s| s * s),
        )),
    }
}

/// `c_u` of the second case: a white error common to a frame's bearings,
/// four of the frame's own sigmas across track and two along it, none in
/// height (white, so the filter averages it over many frames: it has to be
/// large to show against the persistent part).
const COMMON: Vector3<f64> = Vector3::new(2.0, 4.0, 0.0);

/// Which filter a Monte Carlo flight runs, and whether its frames carry the
/// common white error.
#[derive(Clone, Copy, PartialEq)]
enum Case {
    /// The shift filter on frames with the persistent part only.
    Shift,
    /// The PKF's joint update alone on the same frames.
    JointOnly,
    /// The shift filter modelling the common part, on frames with both.
    ShiftWithCommon,
    /// The shift filter blind to the common part, on frames with both.
    ShiftBlindToCommon,
}

/// Mean position NEES (after [`SETTLE`]) and mean error over every flight.
fn monte_carlo(case: Case) -> (f64, Vector3<f64>) {
    let plain = pkf();
    let with_common = matches!(case, Case::ShiftWithCommon | Case::ShiftBlindToCommon);
    let filter = ShiftPkf {
        pkf: plain,
        persistent: PERSISTENT,
        common: if case == Case::ShiftWithCommon {
            COMMON
        } else {
            Vector3::zeros()
        },
    };
    let model = plain.model;
    let a = (-model.dt / 4.0f64).exp();
    let level = Vector3::from(FIX_SIGMA).component_mul(&PERSISTENT.scale);
    let common = if with_common {
        Vector3::from(FIX_SIGMA).component_mul(&COMMON)
    } else {
        Vector3::zeros()
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let (mut nees, mut mean_error, mut count) = (0.0, Vector3::zeros(), 0.0);
    for _ in 0..FLIGHTS {
        let mut truth = Vector6::new(0.0, 0.0, 1000.0, 40.0, 5.0, 0.0);
        let mut b = level.component_mul(&normal3(&mut rng));
        let sigma0 = Vector6::new(20.0, 20.0, 20.0, 2.0, 2.0, 2.0);
        let start = Estimate {
            x: truth + sigma0.map(|s| s * rng.sample::<f64, _>(StandardNormal)),
            p: Matrix6::from_diagonal(&sigma0.component_mul(&sigma0)),
        };
        let (mut plain_state, mut shift_state) = (start, ShiftEstimate::new(&start));
        for k in 0..TICKS {
            let position = truth.fixed_rows::<3>(0).into_owned();
            let u = common.component_mul(&normal3(&mut rng));
            let f = frame(&mut rng, &(position + b + u));
            let estimate = if case == Case::JointOnly {
                plain_state = plain.correct_frame(&plain_state, &f).estimate;
                plain_state
            } else {
                shift_state = filter.correct_frame(&shift_state, &f).estimate;
                shift_state.estimate()
            };
            if k >= SETTLE {
                let e = estimate.position() - position;
                let p = estimate.position_covariance();
                nees += (e.transpose() * p.try_inverse().unwrap() * e)[0];
                mean_error += e;
                count += 1.0;
            }
            // The true UAV, its wind and the shift move on one tick.
            truth = model.step(&truth, &Vector3::zeros());
            for i in 3..6 {
                truth[i] += model.perturbation_sigma * rng.sample::<f64, _>(StandardNormal);
            }
            b = b * a + level.component_mul(&normal3(&mut rng)) * (1.0 - a * a).sqrt();
            shift_state = filter.predict(&shift_state, &Vector3::zeros());
            plain_state = plain.predict(&plain_state, &Vector3::zeros());
        }
    }
    (nees / count, mean_error / count)
}

#[test]
fn the_shift_filter_is_consistent_when_fix_errors_persist() {
    let (nees, mean_error) = monte_carlo(Case::Shift);
    let (joint, _) = monte_carlo(Case::JointOnly);
    eprintln!("NEES shift {nees:.3}, mean error {mean_error:?}; joint update alone {joint:.2}");
    // The mean of χ²₃ over 40 flights of 200 ticks whose errors are
    // correlated over ~40 ticks (the shift's 4 s): about 200 independent
    // draws, so 3 with a standard deviation of ~0.2; ±0.6 is three of them.
    assert!(
        (2.4..=3.6).contains(&nees),
        "shift filter: mean position NEES {nees:.2}, expected 3"
    );
    // Unbiased: the shift is 4 m an axis; over ~200 independent stretches
    // its mean is within 1 m.
    assert!(
        mean_error.norm() < 1.0,
        "shift filter: mean error {mean_error:?}"
    );
    // Taken as new at every frame the persistent error is averaged away by
    // the filter and its covariance is overconfident by the factor the
    // filter's memory gives; 2x tells the two apart.
    assert!(
        joint > 2.0 * nees,
        "the joint update alone must look overconfident: NEES {joint:.1}"
    );
}

#[test]
fn the_shift_filter_is_consistent_when_a_frame_shares_a_white_error() {
    let (nees, mean_error) = monte_carlo(Case::ShiftWithCommon);
    let (blind, _) = monte_carlo(Case::ShiftBlindToCommon);
    eprintln!(
        "NEES with the common part {nees:.3}, mean error {mean_error:?}; blind to it {blind:.2}"
    );
    // As above: ~200 independent draws of a mean 3, standard deviation ~0.2.
    assert!(
        (2.4..=3.6).contains(&nees),
        "shift filter with the common part: mean position NEES {nees:.2}, expected 3"
    );
    assert!(
        mean_error.norm() < 1.0,
        "shift filter with the common part: mean error {mean_error:?}"
    );
    // Blind to it, the filter takes each frame as far surer than it is
    // (measured: 5.2); 4 is well past the bounds above.
    assert!(
        blind > 4.0,
        "the filter blind to the common part must look overconfident: NEES {blind:.1}"
    );
}
