//! `lodestar montecarlo`, run as a process: docs/design.md's JSON and dump contract.

use lodestar_tests::lodestar;
use serde_json::Value;

#[test]
fn montecarlo_prints_the_contract_and_dumps_the_files() {
    let dir = std::env::temp_dir().join(format!("lodestar-mc-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let dump = dir.join("dump");
    let plots = dir.join("plots");
    let out = lodestar(&[
        "montecarlo",
        "--runs",
        "6",
        "--seed",
        "7",
        "--dump",
        dump.to_str().unwrap(),
        "--plots",
        plots.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let v: Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    assert_eq!(v["runs"], 6);
    assert_eq!(v["seed"], 7);
    for name in ["pkf", "ekf", "ukf"] {
        let f = &v["filters"][name];
        assert_eq!(f["bias_m"].as_array().unwrap().len(), 3, "{name}");
        let ci = f["bias_ci95_m"].as_array().unwrap();
        assert_eq!(ci.len(), 3);
        // Each axis's interval is [low, high].
        for pair in ci {
            let pair = pair.as_array().unwrap();
            assert!(pair[0].as_f64().unwrap() <= pair[1].as_f64().unwrap());
        }
        for key in ["rmse_m", "rmse_observed_m", "anees"] {
            assert!(f[key].as_f64().unwrap().is_finite(), "{name}.{key}");
        }
        assert_eq!(f["anees_bounds95"].as_array().unwrap().len(), 2);
    }
    let header = |file: &str| {
        let text = std::fs::read_to_string(dump.join(file)).unwrap();
        let mut lines = text.lines();
        (lines.next().unwrap().to_string(), lines.count())
    };
    let (h, truth_rows) = header("truth.csv");
    assert_eq!(h, "run,t,x,y,z,vx,vy,vz,ax,ay,az");
    let (h, measurement_rows) = header("measurements.csv");
    assert_eq!(h, "run,t,lx,ly,lz,phi,lambda");
    let (h, estimate_rows) = header("estimates.csv");
    assert_eq!(h, "run,t,filter,x,y,z,vx,vy,vz,pxx,pyy,pzz");
    // 6 runs of the default 209 s route at 10 Hz: 12,552 rows (measured);
    // 1000 a run catches a dump that stops early or keeps only some runs.
    assert!(truth_rows > 6 * 1000);
    // Landmarks are seen in 47% of ticks here: 47,136 rows, 3.8 a tick.
    assert!(
        measurement_rows > truth_rows,
        "8 landmarks per observed tick"
    );
    assert_eq!(estimate_rows, truth_rows * 4, "four filters per tick");
    let config: Value =
        serde_json::from_str(&std::fs::read_to_string(dump.join("config.json")).unwrap()).unwrap();
    for key in [
        "dt",
        "wind",
        "landmark_error_sigma_m",
        "tan_phi_sigma",
        "tan_lambda_sigma",
    ] {
        assert!(!config[key].is_null(), "config.json lacks {key}");
    }
    for png in ["tracking.png", "error.png", "sigma.png"] {
        let bytes = std::fs::read(plots.join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn montecarlo_rejects_bad_arguments() {
    let out = lodestar(&["montecarlo", "--runs", "1"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--runs 1"));
    let out = lodestar(&["montecarlo", "--runs", "4", "--tan-sigma=-1", "--no-plots"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--tan-sigma"));
}
