//! The whole default route in lockstep at two seeds (issue 13): the
//! estimate's covariance is honest overall and on each axis, and the fixes
//! and the estimate are as accurate as the defaults make them.

use std::process::{Command, Stdio};

use lodestar_tests::binary;
use lodestar_tests::flight::{default_scenario, num, report, run_name, scratch, succeed};

/// Seeds of this test alone (the pipeline test flies the test seed's first
/// 32 s; docs/accuracy.md measures a third seed, 8675309).
const SEEDS: [u64; 2] = [1, 2];

#[test]
fn whole_route_is_honest_on_every_axis_at_two_seeds() {
    let dir = scratch("accuracy");
    let scenario = default_scenario(&dir);
    // Both flights at once: lockstep makes each the same whatever the load.
    let children: Vec<_> = SEEDS
        .iter()
        .map(|seed| {
            Command::new(binary("lodestar"))
                .args(["run", "--mode", "lockstep", "--seed"])
                .arg(seed.to_string())
                .arg("--scenario")
                .arg(&scenario)
                .arg("--out")
                .arg(dir.join(format!("seed-{seed}")))
                .arg("--run")
                .arg(run_name(&format!("accuracy-{seed}")))
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .expect("lodestar run starts")
        })
        .collect();
    for (child, seed) in children.into_iter().zip(SEEDS) {
        succeed(
            child.wait_with_output().expect("lodestar run ends"),
            &format!("whole route, seed {seed}"),
        );
    }
    for seed in SEEDS {
        let r = report(&dir.join(format!("seed-{seed}")));
        let a = &r["accuracy"];
        // The targets for the covariance. Measured (2026-12-17):
        // ANEES 1.05 and 1.04; per axis 1.04 / 1.55 / 0.57 and
        // 1.01 / 1.67 / 0.57. z sits near the floor: one noise factor on
        // every axis (`bearing_sigma_scale`) leaves the vertical too
        // cautious (docs/accuracy.md, "The noise model").
        let anees = num(&a["anees"]);
        assert!((0.7..=1.4).contains(&anees), "seed {seed}: ANEES {anees}");
        let axes = a["nees_per_axis"].as_array().expect("nees_per_axis");
        for (axis, v) in ["x", "y", "z"].iter().zip(axes) {
            let v = num(v);
            assert!(
                (0.5..=2.0).contains(&v),
                "seed {seed}: NEES on {axis} {v} outside [0.5, 2]"
            );
        }
        // Accuracy. Measured: 2092 frames, 1981 and 1961 fixes; fix error
        // median 6.6 and 6.7 m; observed RMSE 4.78 and 4.98 m (the issue's
        // target is 3 m: not met); fix error / CRB median 1.19 and 1.20.
        // The bounds leave about 1.25x on the errors and 1.1x on the fixes,
        // and sit below the one-pass matching without a grid that preceded
        // these defaults (fix error median 9.0 m, 1862 fixes at seed 1).
        assert!(num(&a["fixes"]) >= 1800.0, "seed {seed}: {a}");
        assert!(num(&a["fix_error_median_m"]) <= 8.5, "seed {seed}: {a}");
        assert!(
            num(&a["position_rmse_observed_m"]) <= 6.25,
            "seed {seed}: {a}"
        );
        assert!(
            num(&a["fix_bound"]["ratio_median"]) <= 1.5,
            "seed {seed}: {a}"
        );
        assert_eq!(r["lost_frames"], 0, "seed {seed}: {r}");
    }
}
