//! The Monte Carlo proof of the PKF's claims on the default scenario:
//! 200 flights, the PKF's bias and consistency, fig. 10's shape, and bounded
//! closed-loop tracking under wind.
//!
//! Measured, not tuned: if a filter turns out biased, the test that covers it
//! states the measured bias (see the printed table) rather than widening.

use std::sync::OnceLock;

use lodestar_montecarlo::{run_monte_carlo, MonteCarloOptions, MonteCarloReport, Scenario};

fn report() -> &'static MonteCarloReport {
    static REPORT: OnceLock<MonteCarloReport> = OnceLock::new();
    REPORT.get_or_init(|| {
        let r = run_monte_carlo(&MonteCarloOptions {
            runs: 200,
            seed: 2015,
            threads: 2,
            scenario: Scenario::default(),
            dump: None,
        })
        .expect("no dump, no I/O");
        for (name, s) in &r.filters {
            println!(
                "{name}: bias {:?} ci {:?} rmse {:.2} obs {:.2} anees {:.3} in [{:.3}, {:.3}]",
                s.bias_m.as_slice(),
                s.bias_ci95_m,
                s.rmse_m,
                s.rmse_observed_m,
                s.anees,
                s.anees_bounds95.0,
                s.anees_bounds95.1
            );
        }
        r
    })
}

fn stats(name: &str) -> &'static lodestar_montecarlo::simulate::FilterStats {
    &report()
        .filters
        .iter()
        .find(|(n, _)| *n == name)
        .expect("filter in report")
        .1
}

#[test]
fn pkf_is_unbiased_at_the_end_of_observation_periods() {
    for name in ["pkf", "pkf_range"] {
        let s = stats(name);
        for (axis, (lo, hi)) in ["x", "y", "z"].iter().zip(s.bias_ci95_m) {
            assert!(
                lo <= 0.0 && hi >= 0.0,
                "{name} {axis}: 95% interval [{lo:.3}, {hi:.3}] m excludes zero"
            );
        }
    }
}

#[test]
fn pkf_covariance_is_honest() {
    for name in ["pkf", "pkf_range"] {
        let s = stats(name);
        let (lo, hi) = s.anees_bounds95;
        assert!(
            s.anees >= lo && s.anees <= hi,
            "{name}: ANEES {:.3} outside [{lo:.3}, {hi:.3}]",
            s.anees
        );
        // Per tick the ANEES should be inside its 95% bounds about 95% of the time.
        assert!(
            s.anees_in_bounds_fraction > 0.85,
            "{name}: {:.2}",
            s.anees_in_bounds_fraction
        );
    }
}

#[test]
fn standard_deviation_grows_in_gaps_and_falls_back_in_areas() {
    let r = report();
    let sigma = &stats("pkf").sigma_profile;
    let obs = &r.reference_observed;
    // Ticks where the reference leaves an area and where it enters the next.
    let exits: Vec<usize> = (1..obs.len()).filter(|&k| obs[k - 1] && !obs[k]).collect();
    let entries: Vec<usize> = (1..obs.len()).filter(|&k| !obs[k - 1] && obs[k]).collect();
    assert!(
        exits.len() >= 3 && entries.len() >= 3,
        "{} exits {} entries",
        exits.len(),
        entries.len()
    );
    // The true path leaves and enters an area up to a second or so away from
    // the reference, so the profile is judged 2 s inside each gap.
    let margin = 20;
    for (&out, &back) in exits.iter().zip(&entries) {
        let in_area = sigma[out - 1];
        let gap_end = sigma[back - margin];
        // Monotone growth through the gap...
        assert!(
            sigma[out + margin..back - margin]
                .windows(2)
                .all(|w| w[1] >= w[0] - 1e-9),
            "sigma not monotone in the gap from tick {out}"
        );
        assert!(
            gap_end > 5.0 * in_area,
            "gap from tick {out}: sigma {in_area:.2} -> {gap_end:.2} m"
        );
        // ...and back down within 5 s of observations.
        let after = sigma[(back + 50).min(sigma.len() - 1)];
        assert!(
            after < 2.0 * in_area,
            "area from tick {back}: sigma {after:.2} m, was {in_area:.2} m"
        );
    }
}

#[test]
fn closed_loop_tracking_stays_bounded_under_wind() {
    let r = report();
    println!("tracking RMSE {:.2} m", r.tracking_rmse_m);
    // In the gaps the UAV follows an estimate that drifts by tens of metres
    // (fig. 10). Measured on these 200 flights (seed 2015, so the figure is
    // the same every run): 27.2 m. 32 m is that plus 18%, room for a
    // change that reorders floating point, not for a worse controller.
    assert!(
        r.tracking_rmse_m.is_finite() && r.tracking_rmse_m <= 32.0,
        "tracking RMSE {:.2} m (measured 27.2 m)",
        r.tracking_rmse_m
    );
}

#[test]
fn pkf_error_stays_at_what_was_measured() {
    // Measured on these 200 flights (seed 2015, deterministic): RMSE 20.2 m
    // over whole flights (most of it the drift through the observation
    // gaps), 1.22 m inside the observation areas. The bounds are 15% above
    // (room for floating-point reordering, none for a worse filter: with a
    // tenth of its process noise the PKF's observed RMSE is 1.56 m). The
    // EKF, given the same bearings, is the yardstick: the PKF may not fall
    // more than 5% behind it (measured: 3%).
    let (pkf, ekf) = (stats("pkf"), stats("ekf"));
    assert!(
        pkf.rmse_m <= 23.2,
        "PKF RMSE {:.2} m (measured 20.2 m)",
        pkf.rmse_m
    );
    assert!(
        pkf.rmse_observed_m <= 1.40,
        "PKF observed RMSE {:.3} m (measured 1.22 m)",
        pkf.rmse_observed_m
    );
    assert!(
        pkf.rmse_m <= 1.05 * ekf.rmse_m && pkf.rmse_observed_m <= 1.05 * ekf.rmse_observed_m,
        "PKF {:.2} / {:.3} m against EKF {:.2} / {:.3} m",
        pkf.rmse_m,
        pkf.rmse_observed_m,
        ekf.rmse_m,
        ekf.rmse_observed_m
    );
}

#[test]
fn two_hundred_runs_replay_exactly_from_the_seed() {
    let again = run_monte_carlo(&MonteCarloOptions {
        runs: 200,
        seed: 2015,
        threads: 1,
        scenario: Scenario::default(),
        dump: None,
    })
    .unwrap();
    let a = stats("pkf");
    let b = &again.filters[0].1;
    assert_eq!(a.bias_m, b.bias_m);
    assert_eq!(a.anees, b.anees);
}
