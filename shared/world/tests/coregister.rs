//! Co-registration on the real Sentinel-2 pair that ships in
//! `data/sentinel2-brandenburg/`: its README measured the camera side
//! (2016-05-29) about (+0.65, -1.95) px off the template (2016-06-08) by
//! phase correlation over four cloud-free windows, 0.4-0.7 and 1.9-2.4 px
//! between them. The import must find that shift, and after resampling the
//! camera side by it the residual shift must be gone.

use std::path::PathBuf;

use lodestar_world::coregister::{apply_shift, measure_shift};
use lodestar_world::read_geotiff;

#[test]
fn finds_and_removes_the_sentinel2_pairs_shift() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/sentinel2-brandenburg");
    let t = read_geotiff::<f32>(&dir.join("ref_20160608.tif")).unwrap();
    let c = read_geotiff::<f32>(&dir.join("tgt_20160529.tif")).unwrap();
    let s = measure_shift(&t, &c).unwrap();
    println!("shift {:?} over {} windows", s.shift, s.windows.len());
    // The clouds cover the east half: still well over the README's four windows.
    assert!(s.windows.len() >= 4, "{} windows", s.windows.len());
    // 0.15 px: the README's windows spread by 0.3 px; its median is the reference.
    assert!((s.shift.0 - 0.65).abs() < 0.15, "{:?}", s.shift);
    assert!((s.shift.1 + 1.95).abs() < 0.15, "{:?}", s.shift);
    let aligned = apply_shift(&c, s.shift);
    let r = measure_shift(&t, &aligned).unwrap();
    println!("after resampling: residual {:?}", r.shift);
    // Resampled by its own estimate, the pair is aligned to a tenth of a
    // pixel (1 m on the ground), against the 2 px (20 m) it started with.
    assert!(r.shift.0.hypot(r.shift.1) < 0.1, "{:?}", r.shift);
    // Aligned, the windows correlate better (normalized cross-correlation;
    // the README: 0.845 to 0.894 in one window).
    let w = t.width;
    let ncc = |cam: &lodestar_world::Raster<f32>| {
        let mut total = 0.0;
        for win in &s.windows {
            let (c0, r0) = win.at;
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for row in r0 + 4..r0 + 508 {
                for col in c0 + 4..c0 + 508 {
                    a.push(t.data[row * w + col] as f64);
                    b.push(cam.data[row * w + col] as f64);
                }
            }
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
            let (ma, mb) = (mean(&a), mean(&b));
            let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
            for (x, y) in a.iter().zip(&b) {
                sab += (x - ma) * (y - mb);
                saa += (x - ma) * (x - ma);
                sbb += (y - mb) * (y - mb);
            }
            total += sab / (saa * sbb).sqrt();
        }
        total / s.windows.len() as f64
    };
    let (before, after) = (ncc(&c), ncc(&aligned));
    println!("mean correlation of the windows {before:.3} -> {after:.3}");
    assert!(after > before + 0.01, "{before} -> {after}");
}
