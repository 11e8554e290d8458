//! Criterion timing that keeps each sample's mean, so a benchmark can print
//! its own table (medians, ratios against a peer) and write JSON.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::rc::Rc;
use std::time::Instant;

use criterion::Criterion;

/// Per-benchmark sample means, ns per call.
pub type Samples = Rc<RefCell<BTreeMap<String, Vec<f64>>>>;

/// A fresh sample store.
pub fn samples() -> Samples {
    Rc::new(RefCell::new(BTreeMap::new()))
}

/// Times `f` (given a call counter) with criterion and records each sample's
/// mean time per call under `id`.
pub fn timed(c: &mut Criterion, samples: &Samples, id: &str, mut f: impl FnMut(usize)) {
    let store = samples.clone();
    let mut call = 0usize;
    c.bench_function(id, |b| {
        b.iter_custom(|iters| {
            let start = Instant::now();
            for _ in 0..iters {
                f(call);
                call = call.wrapping_add(1);
            }
            let elapsed = start.elapsed();
            store
                .borrow_mut()
                .entry(id.to_string())
                .or_default()
                .push(elapsed.as_nanos() as f64 / iters as f64);
            elapsed
        })
    });
}

/// Median of the values (NaN when empty).
pub fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Median sample of benchmark `id`, ns per call.
pub fn median_ns(samples: &Samples, id: &str) -> f64 {
    median(samples.borrow().get(id).map(Vec::as_slice).unwrap_or(&[]))
}

/// Writes `value` as pretty JSON to `out/bench/<name>` under the workspace.
pub fn write_json(name: &str, value: &serde_json::Value) -> std::path::PathBuf {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../out/bench");
    std::fs::create_dir_all(&dir).expect("create out/bench");
    let path = dir.join(name);
    std::fs::write(&path, serde_json::to_string_pretty(value).expect("JSON"))
        .expect("write benchmark JSON");
    path
}
