//! Brute-force descriptor matching of some of a photo's features against a
//! set of landmarks: each feature's two nearest landmarks (for the ratio
//! test). Hamming distances on 64-bit words with POPCNT for binary
//! descriptors (ORB, AKAZE), L2 on floats for SIFT. OpenCV's `BFMatcher`
//! (`knnMatch`) took about ten times longer here on the same sets.

use lodestar_features::{DescriptorFamily, Features};
use lodestar_mapdb::MapDatabase;
use opencv::prelude::*;

/// A feature's nearest and second-nearest landmark.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Nearest {
    /// Row of the feature in the photo's features.
    pub feature: usize,
    /// Map index of the nearest landmark.
    pub landmark: usize,
    /// Distance to it.
    pub d1: f32,
    /// Distance to the second nearest (infinite when there is none).
    pub d2: f32,
}

impl Nearest {
    /// Nearest over second-nearest distance (0 for a lone candidate).
    pub fn ratio(&self) -> f32 {
        if self.d2.is_finite() && self.d2 > 0.0 {
            self.d1 / self.d2
        } else {
            0.0
        }
    }
}

/// Descriptors as little-endian 64-bit words, zero-padded to `words` each.
fn to_words(bytes: &[u8], words: usize) -> Vec<u64> {
    let mut out = vec![0u64; words];
    for (w, chunk) in out.iter_mut().zip(bytes.chunks(8)) {
        let mut b = [0u8; 8];
        b[..chunk.len()].copy_from_slice(chunk);
        *w = u64::from_le_bytes(b);
    }
    out
}

/// Hamming distances of `q` to every descriptor of `train` (`q.len()` words each).
#[inline(always)]
fn hamming_row(q: &[u64], train: &[u64], out: &mut [u32]) {
    for (d, t) in out.iter_mut().zip(train.chunks_exact(q.len())) {
        *d = q.iter().zip(t).map(|(a, b)| (a ^ b).count_ones()).sum();
    }
}

/// [`hamming_row`] with the POPCNT instruction (x86-64 CPUs since 2008; the
/// baseline target lacks it and `count_ones` is then a dozen instructions).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
fn hamming_row_popcnt(q: &[u64], train: &[u64], out: &mut [u32]) {
    hamming_row(q, train, out)
}

fn hamming_rows(q: &[u64], train: &[u64], out: &mut [u32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU has POPCNT (checked just above).
        unsafe { hamming_row_popcnt(q, train, out) };
        return;
    }
    hamming_row(q, train, out)
}

#[inline(always)]
fn l2_squared(a: &[f32], b: &[f32]) -> f32 {
    // Eight partial sums, so the compiler can keep them in vector lanes.
    let mut acc = [0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for k in 0..8 {
            let d = x[k] - y[k];
            acc[k] += d * d;
        }
    }
    acc.iter().sum()
}

/// Squared L2 distances of `q` to every 128-float descriptor of `train`.
#[inline(always)]
fn l2_row(q: &[f32], train: &[f32], out: &mut [f32]) {
    for (d, t) in out.iter_mut().zip(train.chunks_exact(128)) {
        *d = l2_squared(q, t);
    }
}

/// [`l2_row`] in AVX2 lanes with fused multiply-add, where the CPU has them.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn l2_row_avx2(q: &[f32], train: &[f32], out: &mut [f32]) {
    l2_row(q, train, out)
}

fn l2_rows(q: &[f32], train: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        unsafe { l2_row_avx2(q, train, out) };
        return;
    }
    l2_row(q, train, out)
}

/// The two nearest of `candidates` (map indices) for each feature row in `rows`.
pub(crate) fn nearest(
    map: &MapDatabase,
    features: &Features,
    rows: &[usize],
    candidates: &[usize],
) -> opencv::Result<Vec<Nearest>> {
    let family = map.family();
    let bytes = family.bytes();
    let mut found: Vec<(f32, f32, usize)> = vec![(f32::INFINITY, f32::INFINITY, 0); rows.len()];
    let mut visit = |r: usize, k: usize, d: f32| {
        let e = &mut found[r];
        if d < e.0 {
            *e = (d, e.0, k);
        } else if d < e.1 {
            e.1 = d;
        }
    };
    if family == DescriptorFamily::Sift {
        let frame = features.descriptors.data_typed::<f32>()?;
        let train: Vec<f32> = candidates
            .iter()
            .flat_map(|&i| map.descriptors[i * bytes..(i + 1) * bytes].chunks_exact(4))
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        let mut distances = vec![0f32; candidates.len()];
        for (r, &f) in rows.iter().enumerate() {
            l2_rows(&frame[f * 128..(f + 1) * 128], &train, &mut distances);
            for (k, &d) in distances.iter().enumerate() {
                visit(r, k, d);
            }
        }
    } else {
        let frame = features.descriptors.data_bytes()?;
        let words = bytes.div_ceil(8);
        let train: Vec<u64> = candidates
            .iter()
            .flat_map(|&i| to_words(&map.descriptors[i * bytes..(i + 1) * bytes], words))
            .collect();
        let mut distances = vec![0u32; candidates.len()];
        for (r, &f) in rows.iter().enumerate() {
            let q = to_words(&frame[f * bytes..(f + 1) * bytes], words);
            hamming_rows(&q, &train, &mut distances);
            for (k, &d) in distances.iter().enumerate() {
                visit(r, k, d as f32);
            }
        }
    }
    let sift = family == DescriptorFamily::Sift;
    Ok(found
        .iter()
        .enumerate()
        .filter(|(_, e)| e.0.is_finite())
        .map(|(r, &(d1, d2, k))| {
            let (d1, d2) = if sift {
                (d1.sqrt(), d2.sqrt())
            } else {
                (d1, d2)
            };
            Nearest {
                feature: rows[r],
                landmark: candidates[k],
                d1,
                d2,
            }
        })
        .collect())
}

/// Rows of the `n` strongest features (all when there are fewer).
pub(crate) fn strongest(features: &Features, n: usize) -> Vec<usize> {
    let mut rows: Vec<usize> = (0..features.len()).collect();
    rows.sort_by(|&a, &b| features.responses[b].total_cmp(&features.responses[a]));
    rows.truncate(n);
    rows
}

#[cfg(test)]
mod tests {
    use super::*;
    use lodestar_features::{match_descriptors, DetectorKind, MatchOptions};
    use lodestar_mapdb::Landmark;
    use nalgebra::{Vector2, Vector3};
    use opencv::core::{Mat, Scalar};

    /// A map and a photo's features with pseudo-random descriptors of `kind`.
    fn problem(kind: DetectorKind, landmarks: usize, features: usize) -> (MapDatabase, Features) {
        let family = kind.family();
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut descriptor = || -> Vec<u8> {
            match family {
                // SIFT values are floats in 0..255.
                DescriptorFamily::Sift => (0..128)
                    .flat_map(|_| ((next() % 256) as f32).to_le_bytes())
                    .collect(),
                _ => (0..family.bytes()).map(|_| next() as u8).collect(),
            }
        };
        let map_descriptors: Vec<u8> = (0..landmarks).flat_map(|_| descriptor()).collect();
        let frame: Vec<u8> = (0..features).flat_map(|_| descriptor()).collect();
        let mut mat = Mat::new_rows_cols_with_default(
            features as i32,
            family.columns(),
            family.mat_type(),
            Scalar::all(0.0),
        )
        .unwrap();
        mat.data_bytes_mut().unwrap().copy_from_slice(&frame);
        let map = MapDatabase {
            detector: kind,
            world_fingerprint: 0,
            landmarks: vec![
                Landmark {
                    position: Vector3::zeros(),
                    response: 1.0,
                };
                landmarks
            ],
            descriptors: map_descriptors,
            cell_size: 100.0,
            grid_origin: (0.0, 0.0),
            grid_size: (1, 1),
            cell_starts: vec![0, landmarks as u32],
            georef: None,
        };
        let features = Features {
            points: vec![Vector2::zeros(); features],
            responses: (0..features).map(|i| i as f32).collect(),
            descriptors: mat,
            family,
        };
        (map, features)
    }

    #[test]
    fn nearest_agrees_with_opencv_bfmatcher() {
        for kind in [DetectorKind::Orb, DetectorKind::Akaze, DetectorKind::Sift] {
            let (map, features) = problem(kind, 300, 40);
            let all: Vec<usize> = (0..map.landmarks.len()).collect();
            let rows: Vec<usize> = (0..features.len()).collect();
            let ours = nearest(&map, &features, &rows, &all).unwrap();
            let train = map.descriptor_mat(&all).unwrap();
            // Ratio 1.01: every feature's nearest, as OpenCV's knnMatch gives it.
            let theirs = match_descriptors(
                &features.descriptors,
                features.family,
                &train,
                map.family(),
                &MatchOptions {
                    ratio: 1.01,
                    mutual: false,
                },
            )
            .unwrap();
            assert_eq!(ours.len(), theirs.len(), "{kind:?}");
            for (o, t) in ours.iter().zip(&theirs) {
                assert_eq!(o.feature, t.query);
                // OpenCV accumulates SIFT's L2 in another order: 1e-4 relative.
                assert!(
                    (o.d1 - t.distance).abs() <= 1e-4 * t.distance.max(1.0),
                    "{kind:?}: {} against {}",
                    o.d1,
                    t.distance
                );
                assert!((o.ratio() - t.ratio).abs() <= 1e-4, "{kind:?}");
                // Ties aside, the same landmark.
                if o.d1 < o.d2 {
                    assert_eq!(o.landmark, t.train, "{kind:?}");
                }
            }
        }
    }

    #[test]
    fn strongest_takes_the_highest_responses() {
        let (_, features) = problem(DetectorKind::Orb, 3, 10);
        assert_eq!(strongest(&features, 3), vec![9, 8, 7]);
        assert_eq!(strongest(&features, 50).len(), 10);
    }
}
