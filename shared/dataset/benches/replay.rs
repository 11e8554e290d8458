//! What replay costs the source stage per frame, over reading the same
//! frame files from the page cache: `cargo bench -p lodestar-dataset
//! --bench replay -- DIR` with DIR a recorded dataset (`lodestar record`).
//!
//! Passes over every frame, after one pass that warms the page cache: the
//! file's bytes alone (`std::fs::read`); the replay read on the caller's
//! thread (decode and, when `camera.yaml` has distortion, undistort), as is
//! and with a k1 = -0.2 lens forced on; and what the source stage pays per
//! tick, the frame taken from the [`Prefetcher`] that decoded it during the
//! previous tick (paced at 10 Hz, as is and with the lens). Prints p50, p99
//! and max of each and the p99 the source's take adds over the file read
//! (target: at most 2 ms).

use std::time::Instant;

use hdrhistogram::Histogram;
use lodestar_dataset::{Dataset, FrameRef, Prefetcher};

fn summary(name: &str, h: &Histogram<u64>) {
    println!(
        "{name:<28} p50 {:>8.3} ms  p99 {:>8.3} ms  max {:>8.3} ms  ({} frames)",
        h.value_at_quantile(0.5) as f64 / 1e6,
        h.value_at_quantile(0.99) as f64 / 1e6,
        h.max() as f64 / 1e6,
        h.len()
    );
}

fn replay_pass(d: &Dataset) -> Histogram<u64> {
    let mut reader = d.reader().expect("frame reader");
    let mut buf = vec![0u8; d.pixels()];
    let mut h = Histogram::<u64>::new(3).unwrap();
    for i in 0..d.frames.len() {
        let start = Instant::now();
        if reader.read(i, &mut buf).is_ok() {
            h.record(start.elapsed().as_nanos() as u64).unwrap();
        }
    }
    h
}

/// The source's view: one take a tick, the prefetcher decoding meanwhile.
fn prefetch_pass(d: &Dataset) -> Histogram<u64> {
    let order: Vec<usize> = (0..d.frames.len()).collect();
    let mut frames = Prefetcher::new(d.reader().expect("frame reader"), order, d.pixels(), 2);
    frames.start();
    let mut buf = vec![0u8; d.pixels()];
    let mut h = Histogram::<u64>::new(3).unwrap();
    let mut slowest = Vec::new();
    for i in 0..d.frames.len() {
        std::thread::sleep(std::time::Duration::from_millis(100));
        let start = Instant::now();
        if frames.take(i, &mut buf).is_ok() {
            let ns = start.elapsed().as_nanos() as u64;
            h.record(ns).unwrap();
            slowest.push((ns, i));
        }
    }
    slowest.sort_unstable_by(|a, b| b.cmp(a));
    let named: Vec<String> = slowest
        .iter()
        .take(3)
        .map(|(ns, i)| format!("frame {i} {:.3} ms", *ns as f64 / 1e6))
        .collect();
    println!("  slowest takes: {}", named.join(", "));
    h
}

fn main() {
    let Some(dir) = std::env::args().skip(1).find(|a| !a.starts_with("--")) else {
        eprintln!("usage: cargo bench -p lodestar-dataset --bench replay -- DATASET_DIR");
        std::process::exit(2);
    };
    lodestar_dataset::decode_on_the_calling_thread().expect("OpenCV threads");
    let d = Dataset::load(std::path::Path::new(&dir), 0.1)
        .unwrap_or_else(|e| panic!("dataset {dir}: {e}"));
    let files: Vec<_> = d
        .frames
        .iter()
        .filter_map(|f| match &f.frame {
            FrameRef::File(p) => Some(p.clone()),
            FrameRef::Video(_) => None,
        })
        .collect();
    assert!(
        !files.is_empty(),
        "the bench reads image files, not a video"
    );
    for p in &files {
        let _ = std::fs::read(p); // warm the page cache
    }
    let mut read = Histogram::<u64>::new(3).unwrap();
    for p in &files {
        let start = Instant::now();
        if let Ok(bytes) = std::fs::read(p) {
            std::hint::black_box(&bytes);
            read.record(start.elapsed().as_nanos() as u64).unwrap();
        }
    }
    let replay = replay_pass(&d);
    let mut lens = d.clone();
    lens.calibration.distortion = [-0.2, 0.05, 0.0, 0.0, 0.0];
    let distorted = replay_pass(&lens);
    let taken = prefetch_pass(&d);
    let taken_lens = prefetch_pass(&lens);
    summary("file read (page cache)", &read);
    summary("replay read (as recorded)", &replay);
    summary("replay read, k1 = -0.2 lens", &distorted);
    summary("source take, prefetched", &taken);
    summary("source take, prefetched, lens", &taken_lens);
    let p99 = |h: &Histogram<u64>| h.value_at_quantile(0.99) as f64 / 1e6;
    println!(
        "the source's take adds {:.3} ms at p99 over the file read ({:.3} ms with the lens); target at most 2 ms",
        p99(&taken) - p99(&read),
        p99(&taken_lens) - p99(&read)
    );
}
