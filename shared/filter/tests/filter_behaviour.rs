//! The PKF's behaviour a user relies on: late fixes land at their capture
//! time, bad bearings are rejected with a reason while the filter runs on.

use lodestar_filter::ekf::Ekf;
use lodestar_filter::ukf::Ukf;
use lodestar_filter::{
    Bearing, BearingFilter, BearingNoise, ElevationForm, Estimate, Pkf, Rejection, Timeline,
    TimelineError,
};
use lodestar_flight::MotionModel;
use nalgebra::{Matrix6, Vector3, Vector6};

fn pkf() -> Pkf {
    Pkf {
        model: MotionModel {
            dt: 0.1,
            perturbation_sigma: 0.1,
        },
        noise: BearingNoise {
            landmark_sigma: Vector3::new(3.0, 3.0, 5.0),
            tan_phi_sigma: 2e-3,
            tan_lambda_sigma: 2e-3,
        },
        elevation: ElevationForm::Paper,
    }
}

fn start() -> Estimate {
    Estimate {
        x: Vector6::new(0.0, 0.0, 1000.0, 50.0, 0.0, 0.0),
        p: Matrix6::from_diagonal(&Vector6::new(400.0, 400.0, 400.0, 4.0, 4.0, 4.0)),
    }
}

/// Exact bearings from `from` to landmarks spread under it.
fn bearings(from: &Vector3<f64>, n: usize) -> Vec<Bearing> {
    (0..n)
        .map(|i| {
            let a = i as f64 * 2.4;
            let landmark = Vector3::new(
                from.x + 300.0 * a.cos(),
                from.y + 250.0 * a.sin(),
                50.0 + 10.0 * i as f64,
            );
            Bearing::exact(from, &landmark)
        })
        .collect()
}

#[test]
fn a_late_fix_gives_the_same_estimate_as_an_on_time_fix() {
    let commands: Vec<Vector3<f64>> = (0..20)
        .map(|k| Vector3::new(0.1 * k as f64, -0.2, 0.05))
        .collect();
    let truth_at = |k: usize| Vector3::new(5.0 * k as f64 + 7.0, -3.0, 990.0);
    let fix_tick = 5;

    // On time: the fix is applied when tick 5 is current.
    let mut on_time = Timeline::new(pkf(), start(), 0, 32);
    for (k, command) in commands.iter().enumerate() {
        if k == fix_tick {
            on_time
                .correct(k as u64, &bearings(&truth_at(k), 12))
                .unwrap();
        }
        if k == 8 {
            on_time.correct(8, &bearings(&truth_at(8), 6)).unwrap();
        }
        on_time.advance(command);
    }
    // Late: the fix of tick 5 arrives at tick 11, after tick 8's own frame.
    let mut late = Timeline::new(pkf(), start(), 0, 32);
    for (k, command) in commands.iter().enumerate() {
        if k == 8 {
            late.correct(8, &bearings(&truth_at(8), 6)).unwrap();
        }
        if k == 11 {
            late.correct(fix_tick as u64, &bearings(&truth_at(fix_tick), 12))
                .unwrap();
        }
        late.advance(command);
    }
    assert_eq!(on_time.current_tick(), late.current_tick());
    let (a, b) = (on_time.current(), late.current());
    assert!(
        (a.x - b.x).amax() == 0.0 && (a.p - b.p).amax() == 0.0,
        "late {b:?} vs on time {a:?}"
    );
    // And it did change the estimate: without the fix the result differs
    // (measured 0.47; 1e-3 is far above f64 rounding of a 1000 m state).
    let mut without = Timeline::new(pkf(), start(), 0, 32);
    for (k, command) in commands.iter().enumerate() {
        if k == 8 {
            without.correct(8, &bearings(&truth_at(8), 6)).unwrap();
        }
        without.advance(command);
    }
    assert!((without.current().x - a.x).norm() > 1e-3);
}

#[test]
fn a_fix_older_than_the_history_or_from_the_future_is_refused() {
    let mut t = Timeline::new(pkf(), start(), 0, 4);
    for _ in 0..10 {
        t.advance(&Vector3::zeros());
    }
    let b = bearings(&Vector3::new(0.0, 0.0, 1000.0), 3);
    assert_eq!(
        t.correct(2, &b).unwrap_err(),
        TimelineError::TooOld { tick: 2, oldest: 7 }
    );
    assert_eq!(
        t.correct(11, &b).unwrap_err(),
        TimelineError::InFuture {
            tick: 11,
            current: 10
        }
    );
    assert!(t.correct(8, &b).is_ok());
}

fn all_filters() -> Vec<Box<dyn BearingFilter>> {
    let p = pkf();
    vec![
        Box::new(p),
        Box::new(Pkf {
            elevation: ElevationForm::Range,
            ..p
        }),
        Box::new(Ekf {
            model: p.model,
            noise: p.noise,
        }),
        Box::new(Ukf {
            model: p.model,
            noise: p.noise,
        }),
    ]
}

#[test]
fn nan_bearings_are_rejected_and_the_rest_used() {
    for f in all_filters() {
        let mut b = bearings(&Vector3::new(3.0, -2.0, 995.0), 5);
        b[1].phi = f64::NAN;
        b[3].landmark.z = f64::INFINITY;
        let c = f.correct(&start(), &b);
        // Five bearings, two of them non-finite.
        assert_eq!(c.accepted, 3, "{}", f.name());
        assert_eq!(
            c.rejected,
            vec![(1, Rejection::NonFinite), (3, Rejection::NonFinite)]
        );
        assert!(c.estimate.is_finite());
        // The three good bearings still inform: measured 6.9 to 10.5 m from 34.6 m.
        assert!(c.estimate.position_sigma() < start().position_sigma());
    }
}

#[test]
fn a_landmark_at_the_camera_is_rejected() {
    for f in all_filters() {
        let mut b = bearings(&Vector3::new(0.0, 0.0, 1000.0), 2);
        b[0].landmark = Vector3::new(0.2, 0.1, 1000.3);
        let c = f.correct(&start(), &b);
        // Two bearings, one from a landmark 0.37 m from the camera.
        assert_eq!(c.accepted, 1, "{}", f.name());
        assert!(
            matches!(c.rejected[0], (0, Rejection::LandmarkAtCamera { .. })),
            "{:?}",
            c.rejected
        );
    }
}

#[test]
fn a_singular_innovation_is_rejected_and_the_filter_runs_on() {
    // A perfectly known state and noise-free bearings: P^mm = 0, nothing to invert.
    let mut f = pkf();
    f.noise = BearingNoise {
        landmark_sigma: Vector3::zeros(),
        tan_phi_sigma: 0.0,
        tan_lambda_sigma: 0.0,
    };
    let exact = Estimate {
        x: start().x,
        p: Matrix6::zeros(),
    };
    let c = f.correct(&exact, &bearings(&Vector3::new(0.0, 0.0, 1000.0), 3));
    assert_eq!(c.accepted, 0);
    assert!(c
        .rejected
        .iter()
        .all(|(_, r)| *r == Rejection::SingularInnovation));
    assert_eq!(c.estimate, exact);
    // The filter keeps running: predict and correct again with real noise.
    let next = pkf().predict(
        &Estimate {
            x: exact.x,
            p: start().p,
        },
        &Vector3::zeros(),
    );
    let c = pkf().correct(&next, &bearings(&Vector3::new(5.0, 0.0, 1000.0), 4));
    // All four: with real noise nothing is singular.
    assert_eq!(c.accepted, 4);
}

#[test]
fn exact_bearings_pull_the_estimate_to_the_truth() {
    // Many noise-free bearings from the truth: the PKF converges onto it.
    let truth = Vector3::new(12.0, -8.0, 1003.0);
    for f in all_filters() {
        let mut e = start();
        for _ in 0..20 {
            e = f.correct(&e, &bearings(&truth, 10)).estimate;
        }
        let err = (e.position() - truth).norm();
        // Measured 5 to 11 mm (the UKF the largest) from a 20 m prior sigma:
        // 2 m only tells convergence from none, and could be far tighter.
        assert!(err < 2.0, "{}: error {err}", f.name());
    }
}
