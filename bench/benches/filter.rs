//! Filter benchmark (issue: PKF and control): one correction with 1, 10 and
//! 50 landmarks and one prediction, for the PKF (paper and range forms,
//! and the range form's joint update of a camera fix's bearings with their
//! shared attitude error) and the EKF and UKF baselines. Target: a 50-landmark PKF correction under
//! 50 µs. Prints a table and writes `out/bench/filter.json`.

use std::hint::black_box;
use std::time::Duration;

use criterion::Criterion;
use lodestar_bench::timing::{median_ns, samples, timed, write_json};
use lodestar_filter::ekf::Ekf;
use lodestar_filter::ukf::Ukf;
use lodestar_filter::{
    Bearing, BearingFilter, BearingFrame, BearingNoise, ElevationForm, Estimate, Pkf,
};
use lodestar_flight::MotionModel;
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use serde_json::json;

fn bearings(n: usize) -> Vec<Bearing> {
    let from = Vector3::new(10.0, -5.0, 1000.0);
    (0..n)
        .map(|i| {
            let a = i as f64 * 2.39996;
            let r = 40.0 + 500.0 * ((i as f64 + 0.5) / n as f64).sqrt();
            let landmark = Vector3::new(r * a.cos(), r * a.sin(), 100.0 + (i % 7) as f64 * 20.0);
            Bearing::exact(&from, &landmark)
        })
        .collect()
}

fn main() {
    let model = MotionModel {
        dt: 0.1,
        perturbation_sigma: 0.1,
    };
    let noise = BearingNoise {
        landmark_sigma: Vector3::new(3.0, 3.0, 5.0),
        tan_phi_sigma: 2e-3,
        tan_lambda_sigma: 2e-3,
    };
    let prior = Estimate {
        x: Vector6::new(0.0, 0.0, 1000.0, 50.0, 0.0, 0.0),
        p: Matrix6::from_diagonal(&Vector6::new(400.0, 400.0, 400.0, 4.0, 4.0, 4.0)),
    };
    let filters: Vec<Box<dyn BearingFilter>> = vec![
        Box::new(Pkf {
            model,
            noise,
            elevation: ElevationForm::Paper,
        }),
        Box::new(Pkf {
            model,
            noise,
            elevation: ElevationForm::Range,
        }),
        Box::new(Ekf { model, noise }),
        Box::new(Ukf { model, noise }),
    ];
    let samples = samples();
    let mut c = Criterion::default()
        .sample_size(30)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1))
        .configure_from_args();
    let counts = [1usize, 10, 50];
    for f in &filters {
        for &n in &counts {
            let b = bearings(n);
            timed(
                &mut c,
                &samples,
                &format!("correct/{}/{n}", f.name()),
                |_| {
                    black_box(f.correct(black_box(&prior), black_box(&b)));
                },
            );
        }
    }
    // The joint update of one fix: the bearings and the fix's attitude covariance.
    let joint = Pkf {
        model,
        noise,
        elevation: ElevationForm::Range,
    };
    const JOINT: &str = "pkf_range_joint";
    for &n in &counts {
        let frame = BearingFrame {
            bearings: bearings(n),
            attitude_covariance: Some(Matrix3::from_diagonal(&Vector3::new(9e-6, 9e-6, 1e-6))),
            fix_covariance: None,
        };
        timed(&mut c, &samples, &format!("correct/{JOINT}/{n}"), |_| {
            black_box(joint.correct_frame(black_box(&prior), black_box(&frame)));
        });
    }
    let accel = Vector3::new(0.5, -0.2, 0.1);
    timed(&mut c, &samples, "predict", |_| {
        black_box(filters[0].predict(black_box(&prior), black_box(&accel)));
    });

    println!(
        "\n{:<16} {:>12} {:>12} {:>12}",
        "filter", "1 landmark", "10", "50"
    );
    let mut table = serde_json::Map::new();
    let names = filters.iter().map(|f| f.name()).chain([JOINT]);
    for name in names {
        let t: Vec<f64> = counts
            .iter()
            .map(|n| median_ns(&samples, &format!("correct/{name}/{n}")))
            .collect();
        println!(
            "{:<16} {:>9.2} µs {:>9.2} µs {:>9.2} µs",
            name,
            t[0] / 1e3,
            t[1] / 1e3,
            t[2] / 1e3
        );
        table.insert(
            name.to_string(),
            json!({"correct_1_us": t[0] / 1e3, "correct_10_us": t[1] / 1e3, "correct_50_us": t[2] / 1e3}),
        );
    }
    let predict_us = median_ns(&samples, "predict") / 1e3;
    println!("predict      {predict_us:>9.3} µs");
    let path = write_json(
        "filter.json",
        &json!({"correct": table, "predict_us": predict_us}),
    );
    println!("wrote {}", path.display());
}
