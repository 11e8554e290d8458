//! `lodestar bench transport`, run as a process: its JSON contract, and the
//! property the pipeline is built on (a zero-copy hop does not grow with the
//! frame, a socket's does).

use lodestar_tests::lodestar;

/// Runs `lodestar bench NAME ARGS` into a fresh folder; the folder and the
/// JSON it wrote (`NAME.json`).
fn bench(name: &str, args: &[&str]) -> (std::path::PathBuf, serde_json::Value) {
    let dir = std::env::temp_dir().join(format!("lodestar-bench-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut all = vec!["bench", name, "--out", dir.to_str().unwrap()];
    all.extend_from_slice(args);
    let out = lodestar(&all);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap();
    (dir, serde_json::from_str(&text).unwrap())
}

#[test]
fn transport_benchmark_writes_its_contract_and_zero_copy_is_flat() {
    let (dir, v) = bench("transport", &["--frames", "40"]);
    let cases = v["cases"].as_array().unwrap();
    let sizes: Vec<u64> = cases.iter().map(|c| c["bytes"].as_u64().unwrap()).collect();
    assert_eq!(sizes, [65536, 307200, 2097152, 8388608]);
    for c in cases {
        for k in [
            "iceoryx2",
            "uds",
            "crossbeam",
            "iceoryx2_event",
            "iceoryx2_awake",
            "uds_awake",
            "crossbeam_awake",
        ] {
            for q in ["p50", "p99", "max"] {
                let x = c[format!("{k}_{q}_us")].as_f64().unwrap();
                assert!(x > 0.0 && x.is_finite(), "{k}_{q}_us = {x}");
            }
        }
        for k in ["iceoryx2_over_floor_p50", "iceoryx2_event_over_floor_p50"] {
            let x = c[k].as_f64().unwrap();
            assert!(x > 0.0 && x.is_finite(), "{k} = {x}");
        }
    }
    // The bare wake-ups between two processes, without a frame.
    for k in ["futex", "eventfd", "datagram"] {
        let w = &v["os_wake"][k];
        assert_eq!(w["count"].as_u64(), Some(40), "os_wake.{k}: {w}");
        assert!(w["p50_us"].as_f64().unwrap() > 0.0, "os_wake.{k}: {w}");
    }
    // At 8 MiB the socket copies the frame twice (measured: about 2 ms) while
    // the shared-memory hop stays at its wake-up cost (about 0.1 ms).
    let big = &cases[3];
    let (iox, uds) = (
        big["iceoryx2_p50_us"].as_f64().unwrap(),
        big["uds_p50_us"].as_f64().unwrap(),
    );
    assert!(
        uds > 4.0 * iox,
        "iceoryx2 {iox} us, socket {uds} us at 8 MiB"
    );
    // Flat: 128 times the bytes cost the zero-copy hop no more than twice its
    // 64 KiB time plus 100 us (measured: 124 and 142 us asleep), where one
    // copy of 8 MiB alone takes about 2 ms here; the socket, which copies,
    // grows at least fourfold (measured: 109 to 2120 us).
    let small = &cases[0];
    let p50 = |c: &serde_json::Value, k: &str| c[format!("{k}_p50_us")].as_f64().unwrap();
    assert!(
        p50(big, "iceoryx2") <= 2.0 * p50(small, "iceoryx2") + 100.0,
        "iceoryx2 grew from {} us at 64 KiB to {} us at 8 MiB",
        p50(small, "iceoryx2"),
        p50(big, "iceoryx2")
    );
    assert!(
        p50(big, "uds") >= 4.0 * p50(small, "uds"),
        "the socket did not grow: {} us at 64 KiB, {} us at 8 MiB",
        p50(small, "uds"),
        p50(big, "uds")
    );
    assert!(dir.join("transport.png").exists());
}

/// `lodestar bench deadline` on one short case: the contract's fields, the
/// end-to-end maximum against two periods, and the highest zero-miss rate.
#[test]
fn deadline_study_writes_its_contract() {
    let base = lodestar_tests::flight::scratch("deadline-bench");
    let scenario = lodestar_tests::flight::default_scenario(&base);
    let (dir, v) = bench(
        "deadline",
        &[
            "--seconds",
            "4",
            "--cases",
            "2cores-10hz",
            "--scenario",
            scenario.to_str().unwrap(),
        ],
    );
    let cases = v["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 1, "{v}");
    let c = &cases[0];
    assert_eq!(c["name"], "2cores-10hz");
    assert_eq!(c["period_us"].as_f64(), Some(100_000.0));
    let max = c["e2e_max_us"].as_f64().unwrap();
    assert!(max > 0.0 && max.is_finite(), "e2e_max_us = {max}");
    assert_eq!(
        c["e2e_max_within_two_periods"].as_bool(),
        Some(max <= 200_000.0),
        "{c}"
    );
    assert!(c["deadline_misses"].as_u64().is_some(), "{c}");
    // The machine's own pauses beside the pipeline's: a sleeper above the
    // stages wakes late by at least nothing and, on a machine that can fly
    // 10 Hz at all, by less than a period; the VM's stolen time is known
    // wherever /proc/stat says it.
    let late = c["machine_late_max_ms"].as_f64().unwrap();
    assert!((0.0..100.0).contains(&late), "machine_late_max_ms = {late}");
    if std::fs::read_to_string("/proc/stat").is_ok_and(|s| s.starts_with("cpu ")) {
        assert!(c["steal_ms"].as_f64().is_some_and(|s| s >= 0.0), "{c}");
    }
    let rate = v["max_zero_miss_rate_hz"].as_f64().unwrap();
    assert!(rate == 0.0 || rate == 10.0, "max_zero_miss_rate_hz {rate}");
    assert!(v["max_zero_miss_two_period_rate_hz"].as_f64().unwrap() <= rate);
    assert!(dir.join("deadline.png").exists());
    // An unknown case is refused by name.
    let bad = lodestar(&[
        "bench",
        "deadline",
        "--cases",
        "3cores-10hz",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("no case '3cores-10hz'"), "{err}");
}

/// `lodestar bench seeds` over two short flights: each flight's figures are
/// its own run's, and the pooled ANEES is their sample-weighted mean with
/// bounds narrower than either flight's (two flights hold more independent
/// samples than one).
#[test]
fn seed_study_pools_its_flights() {
    let base = lodestar_tests::flight::scratch("seeds-bench");
    let scenario = lodestar_tests::flight::default_scenario(&base);
    let (dir, v) = bench(
        "seeds",
        &[
            "--flights",
            "2",
            "--seed",
            "5",
            "--duration",
            "8",
            "--scenario",
            scenario.to_str().unwrap(),
        ],
    );
    let flights = v["flights"].as_array().unwrap();
    let seeds: Vec<u64> = flights
        .iter()
        .map(|f| f["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [5, 6], "{v}");
    let (mut weighted, mut samples) = (0.0, 0.0);
    for f in flights {
        let seed = f["seed"].as_u64().unwrap();
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(format!("seed-{seed}/report.json"))).unwrap(),
        )
        .unwrap();
        let a = &report["accuracy"];
        assert_eq!(report["seed"].as_u64(), Some(seed));
        assert_eq!(f["anees"], a["anees"], "seed {seed}");
        assert_eq!(f["anees_bounds95"], a["anees_bounds95"], "seed {seed}");
        // Eight seconds over the default world: fixes at nearly every frame,
        // within metres of the truth.
        assert!(f["fixes"].as_u64().unwrap() >= 70, "{f}");
        let rmse = f["position_rmse_observed_m"].as_f64().unwrap();
        assert!(rmse > 0.0 && rmse < 10.0, "{f}");
        let n = f["nees_samples"].as_f64().unwrap();
        weighted += f["anees"].as_f64().unwrap() * n;
        samples += n;
    }
    let pooled = v["pooled_anees"].as_f64().unwrap();
    assert!((pooled - weighted / samples).abs() < 1e-9, "{v}");
    let (lo, hi) = (
        v["pooled_anees_bounds95"][0].as_f64().unwrap(),
        v["pooled_anees_bounds95"][1].as_f64().unwrap(),
    );
    for f in flights {
        let (flo, fhi) = (
            f["anees_bounds95"][0].as_f64().unwrap(),
            f["anees_bounds95"][1].as_f64().unwrap(),
        );
        assert!(lo > flo && hi < fhi, "pooled {lo}-{hi}, flight {flo}-{fhi}");
    }
    for count in ["anees_on_target", "axes_on_target", "within_own_bounds"] {
        assert!(v[count].as_u64().unwrap() <= 2, "{count}: {v}");
    }
}
