//! The whole default route in lockstep at two seeds (issue 13): the
//! estimate's covariance is honest overall and on each axis with the noise
//! model measured on another flight, and the fixes and the estimate are as
//! accurate as the defaults make them.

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
        // The targets for the covariance, from the noise model
        // `lodestar fix-noise` measured on the route flown in reverse (the
        // fixes' persistent error a state of the filter, no tuned factor).
        // Measured (2026-12-19): ANEES 0.95 and 0.82; per axis
        // 1.03 / 0.82 / 0.86 and 0.91 / 0.82 / 0.79 (with the one noise
        // factor it replaced: 1.04 / 1.55 / 0.57 and 1.01 / 1.67 / 0.57).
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
        // Accuracy. Measured (2026-12-19): 2092 frames, 1981 and 1957
        // fixes; fix error median 6.6 and 6.6 m; observed RMSE 4.93 and
        // 4.83 m (the target is 3 m: not met); fix error / CRB
        // median 1.21 and 1.18, 95th percentile 2.70 and 2.60. The bounds
        // leave about 1.3x on the errors and the fixes' ratio, and sit
        // below the one-pass matching without a grid that preceded these
        // defaults (fix error median 9.0 m, 1862 fixes at seed 1).
        assert!(num(&a["fixes"]) >= 1800.0, "seed {seed}: {a}");
        assert!(num(&a["fix_error_median_m"]) <= 8.5, "seed {seed}: {a}");
        assert!(
            num(&a["position_rmse_observed_m"]) <= 6.0,
            "seed {seed}: {a}"
        );
        let bound = &a["fix_bound"];
        assert!(num(&bound["ratio_median"]) <= 1.5, "seed {seed}: {bound}");
        assert!(num(&bound["ratio_p95"]) <= 3.5, "seed {seed}: {bound}");
        assert_eq!(r["lost_frames"], 0, "seed {seed}: {r}");
    }
    // The noise model measured on these forward flights describes the same
    // fixes as the shipped one, measured on the route flown in reverse.
    // Measured (2026-12-19), seed 1 / seed 2: c_w 1.28 / 1.23, c_m
    // 0.92 / 1.02 / 0.92 and 0.82 / 0.96 / 0.89, T 3.2 / 3.1 / 3.6 and
    // 3.1 / 3.7 / 3.2 s, against 1.216, 0.81 / 0.95 / 0.94 and
    // 2.5 / 3.9 / 3.2 s shipped: at most 5%, 14% and 29% apart, what one
    // 200 s flight's sampling gives (its ~70 independent stretches of the
    // persistent part). The bounds leave 1.7x on each.
    for seed in SEEDS {
        let out = dir.join(format!("fix-noise-{seed}"));
        let run = Command::new(binary("lodestar"))
            .args(["fix-noise", "--trace"])
            .arg(dir.join(format!("seed-{seed}/trace.csv")))
            .arg("--out")
            .arg(&out)
            .output()
            .expect("lodestar fix-noise starts");
        let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
        succeed(run, &format!("fix-noise of seed {seed}"));
        assert!(stdout.starts_with("[fix_noise]\n"), "{stdout}");
        let fit: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("fix_noise.json")).unwrap())
                .unwrap();
        let model = &fit["fix_noise"];
        let shipped = [
            (1.216, &model["white_scale"], 0.1),
            (0.806, &model["persistent_scale"][0], 0.25),
            (0.948, &model["persistent_scale"][1], 0.25),
            (0.937, &model["persistent_scale"][2], 0.25),
            (2.48, &model["time_constant_s"][0], 0.5),
            (3.93, &model["time_constant_s"][1], 0.5),
            (3.18, &model["time_constant_s"][2], 0.5),
        ];
        for (want, got, tolerance) in shipped {
            let got = num(got);
            assert!(
                (got / want - 1.0).abs() <= tolerance,
                "seed {seed}: measured {got}, shipped {want}: {fit}"
            );
        }
    }
}
