//! The PoseLib comparison (`cargo bench -p lodestar-bench --bench
//! pose_vs_poselib`) on a small case: it runs PoseLib in the pinned venv,
//! writes its JSON contract, and PoseLib's fixes agree with the truth, so the
//! peer is really being called on the same problems.

use lodestar_bench::pose_vs_poselib::{run, Config, PEER_VARIANTS, VARIANTS};

#[test]
fn poselib_comparison_writes_its_contract() {
    let dir = std::env::temp_dir().join(format!("lodestar-pose-vs-poselib-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let config = Config {
        sizes: vec![500],
        outlier_ratios: vec![0.8],
        problems: 3,
        reps: 1,
        out_dir: dir.clone(),
        scratch_dir: dir.join("scratch"),
    };
    run(&config).unwrap_or_else(|e| panic!("{e}"));
    let text = std::fs::read_to_string(dir.join("pose_vs_poselib.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["poselib_version"], "2.0.5");
    assert_eq!(v["threshold_px"], 3.0);
    let cases = v["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 1);
    let case = &cases[0];
    assert_eq!(case["correspondences"], 500);
    assert_eq!(case["outlier_ratio"], 0.8);
    let names = VARIANTS
        .iter()
        .map(|v| v.name)
        .chain(PEER_VARIANTS.iter().map(|p| p.0));
    for name in names {
        let s = &case["variants"][name];
        for key in [
            "median_us",
            "centre_error_p50_m",
            "centre_error_max_m",
            "success_rate",
            "mean_iterations",
            "time_over_poselib",
            "error_over_poselib",
        ] {
            let x = s[key]
                .as_f64()
                .unwrap_or_else(|| panic!("{name}.{key} missing"));
            assert!(x.is_finite() && x >= 0.0, "{name}.{key} = {x}");
        }
        assert!(
            s["median_us"].as_f64().unwrap() > 0.0,
            "{name} took no time"
        );
        // Every variant, PoseLib's included, fixes these three frames (80%
        // outliers, 100 inliers) within the 10 m of a success.
        assert_eq!(s["success_rate"], 1.0, "{name}: {s}");
    }
    assert_eq!(case["variants"]["poselib"]["time_over_poselib"], 1.0);
}
