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
        // Measured (2026-12-22, matches refined through the raster's
        // bilinear, each fix checked against the prediction with its whole
        // error): ANEES 0.88 and 0.91; per axis 1.10 / 0.77 / 0.67 and
        // 0.94 / 1.01 / 0.73 (with the refinement's covariance alone in
        // that check: 0.84 and 0.91, 1.08 / 0.66 / 0.57 and 0.99 / 0.95 /
        // 0.80; refined before the bilinear: 0.93 and 0.89; unrefined, with
        // the one noise factor the model replaced: 1.04 / 1.55 / 0.57 and
        // 1.01 / 1.67 / 0.57; refined with the PKF's old landmark term,
        // z 0.41 and 0.47).
        let anees = num(&a["anees"]);
        assert!((0.7..=1.4).contains(&anees), "seed {seed}: ANEES {anees}");
        // And within the bounds an honest filter keeps over this flight's
        // length and correlation (lodestar_stats::consistency), which hold
        // 1 and are informative: measured (2026-12-22) 0.74-1.30 and
        // 0.76-1.27 around ANEES 0.88 and 0.91, the NEES correlated over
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
        // Measured (2026-12-22, matches refined, the whole-error check):
        // 2092 frames, 2044 and 2038 fixes; fix error median 2.56 and
        // 2.57 m; observed RMSE 2.06 and 2.03 m; fix error / CRB median
        // 1.03 and 1.05, 95th percentile 2.48 and 2.35. Unrefined (2026-12-19): 1981 and 1957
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
    // Measured (2026-12-19, unrefined, against that model), seed 1 / seed
    // 2: at most 5%, 14% and 29% apart on c_w, c_m and T, what one 200 s
    // flight's sampling gives (its ~70 independent stretches of the
    // persistent part); the bounds leave 1.7x on each. Measured
    // (2026-12-22, refined), seed 1 / seed 2: c_w 1.18 / 1.21, c_m
    // 0.94 / 0.88 / 0.80 and 0.86 / 0.90 / 0.89, T 2.7 / 3.1 / 2.8 and
    // 2.5 / 2.7 / 2.7 s, against 1.198, 0.90 / 0.94 / 0.92 and
    // 2.6 / 3.3 / 3.0 s shipped: at most 2%, 13% and 18% apart.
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
        let mut shipped = vec![("white_scale", 0, 0.1)];
        for axis in 0..3 {
            shipped.push(("persistent_scale", axis, 0.25));
            shipped.push(("time_constant_s", axis, 0.5));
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
                "seed {seed}: measured {got}, shipped {want}: {fit}"
            );
        }
    }
}
