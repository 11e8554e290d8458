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
        // Measured (2026-12-22, the noise model measured on the position
        // the bearings give on their own, the filter's per-axis common
        // white part, the bearings' pixel noise from the residuals' degrees
        // of freedom): ANEES 1.03 and 1.07; per axis 1.14 / 0.79 / 1.03 and
        // 1.00 / 1.06 / 1.11. With the model on the fix centres' covariance
        // before it: 0.88 and 0.91, 1.10 / 0.77 / 0.67 and 0.94 / 1.01 /
        // 0.73 (z conservative: the filter takes 8 of a fix's bearings, and
        // their height is not the centre's); unrefined, with the one noise
        // factor the model replaced: 1.04 / 1.55 / 0.57 and 1.01 / 1.67 /
        // 0.57.
        let anees = num(&a["anees"]);
        assert!((0.7..=1.4).contains(&anees), "seed {seed}: ANEES {anees}");
        // And within the bounds an honest filter keeps over this flight's
        // length and correlation (lodestar_stats::consistency), which hold
        // 1 and are informative: measured (2026-12-22) 0.75-1.28 and
        // 0.77-1.26 around ANEES 1.03 and 1.07, the NEES correlated over
        // 55-65 ticks (it runs on through the gaps between the areas).
        let bounds = a["anees_bounds95"].as_array().expect("anees_bounds95");
        let (lo, hi) = (num(&bounds[0]), num(&bounds[1]));
        assert!(
            lo < 1.0 && hi > 1.0 && hi - lo < 0.8,
            "seed {seed}: bounds {lo}-{hi}"
        );
        assert!(
            (lo..=hi).contains(&anees),
            "seed {seed}: ANEES {anees} outside an honest filter's {lo}-{hi}"
        );
        let axes = a["nees_per_axis"].as_array().expect("nees_per_axis");
        for (axis, v) in ["x", "y", "z"].iter().zip(axes) {
            let v = num(v);
            assert!(
                (0.5..=2.0).contains(&v),
                "seed {seed}: NEES on {axis} {v} outside [0.5, 2]"
            );
        }
        // Accuracy: the targets, fix error median and observed
        // RMSE at most 3 m, fix error / CRB at most 1.5 at the median.
        // Measured (2026-12-22, the model above): 2092 frames, 2048 and
        // 2047 fixes; fix error median 2.58 and 2.53 m; observed RMSE 2.04
        // and 2.19 m; fix error / CRB median 1.04 and 1.05, 95th
        // percentile 2.45 and 2.49. Unrefined (2026-12-19): 1981 and 1957
        // fixes, 6.6 and 6.6 m, 4.93 and 4.83 m, 1.21 and 1.18, 2.70 and
        // 2.60, which fail these.
        assert!(num(&a["fixes"]) >= 1900.0, "seed {seed}: {a}");
        assert!(num(&a["fix_error_median_m"]) <= 3.0, "seed {seed}: {a}");
        assert!(
            num(&a["position_rmse_observed_m"]) <= 3.0,
            "seed {seed}: {a}"
        );
        let bound = &a["fix_bound"];
        assert!(num(&bound["ratio_median"]) <= 1.5, "seed {seed}: {bound}");
        assert!(num(&bound["ratio_p95"]) <= 3.0, "seed {seed}: {bound}");
        assert_eq!(r["lost_frames"], 0, "seed {seed}: {r}");
    }
    // The noise model measured on these forward flights describes the same
    // fixes as the shipped one, measured on the route flown in reverse.
    // Measured (2026-12-22, the model on the bearings' own position), seed
    // 1 / seed 2: c_w 0.88 / 0.92, c_u 0.86 / 0.78 and 0.88 / 0.70, c_m
    // 0.94 / 0.92 / 0.41 and 0.93 / 0.91 / 0.34, T 2.5 / 2.7 / 1.8 and
    // 2.5 / 2.6 / 3.4 s, check 1.51 / 1.45 / 1.66 and 1.51 / 1.44 / 1.62,
    // against 0.870, 0.89 / 0.83, 0.92 / 0.92 / 0.34, 2.6 / 3.2 / 2.2 s
    // and 1.50 / 1.48 / 1.66 shipped: at most 6%, 16%, 22% and 59% apart,
    // what one 200 s flight's sampling gives (its ~70 independent stretches
    // of the persistent part). z's persistent part is an eighth of its
    // variance (rho(1) 0.13), so its size and time are the least certain.
    // The bounds leave 1.3-2x on each; z has no common part on either.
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
        // The model the flight flew with: the scenario's default, as the
        // run resolved it.
        let config: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(format!("seed-{seed}/pipeline.json"))).unwrap(),
        )
        .unwrap();
        let flown = &config["fix_noise"];
        // (key, axis, relative tolerance)
        let mut shipped = vec![("white_scale", 0, 0.1)];
        for axis in 0..3 {
            let z = axis == 2;
            if !z {
                shipped.push(("common_scale", axis, 0.3));
            }
            shipped.push(("persistent_scale", axis, if z { 0.4 } else { 0.25 }));
            shipped.push(("time_constant_s", axis, if z { 0.8 } else { 0.5 }));
            shipped.push(("check_scale", axis, 0.1));
        }
        for (key, axis, tolerance) in shipped {
            let pick = |v: &serde_json::Value| {
                num(if v[key].is_array() {
                    &v[key][axis]
                } else {
                    &v[key]
                })
            };
            let (want, got) = (pick(flown), pick(model));
            assert!(
                (got / want - 1.0).abs() <= tolerance,
                "seed {seed}: {key}[{axis}] measured {got}, shipped {want}: {fit}"
            );
        }
        assert!(
            num(&model["common_scale"][2]) <= 0.3,
            "seed {seed}: z needs no common part beyond the bearings': {fit}"
        );
    }
}
