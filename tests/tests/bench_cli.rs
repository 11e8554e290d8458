//! `lodestar bench transport`, run as a process: its JSON contract, and the
//! property the pipeline is built on (a zero-copy hop does not grow with the
//! frame, a socket's does).

use lodestar_tests::lodestar;

#[test]
fn transport_benchmark_writes_its_contract_and_zero_copy_is_flat() {
    let dir = std::env::temp_dir().join(format!("lodestar-bench-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = lodestar(&[
        "bench",
        "transport",
        "--frames",
        "40",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(dir.join("transport.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = v["cases"].as_array().unwrap();
    let sizes: Vec<u64> = cases.iter().map(|c| c["bytes"].as_u64().unwrap()).collect();
    assert_eq!(sizes, [65536, 307200, 2097152, 8388608]);
    for c in cases {
        for k in ["iceoryx2", "uds", "crossbeam"] {
            for q in ["p50", "p99"] {
                let x = c[format!("{k}_{q}_us")].as_f64().unwrap();
                assert!(x > 0.0 && x.is_finite(), "{k}_{q}_us = {x}");
            }
        }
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
