//! The image-plane shift, rotation and scale between where the prior
//! predicts landmarks and where the frame shows them, from a few matches.
//!
//! Looking down, an error of the prior's position moves every landmark's
//! pixel by nearly the same amount, an error of its heading turns them about
//! the image centre, and one of its height scales them: a similarity
//! transform of the image plane. Fitted robustly to the matches of the
//! frame's strongest features (found in the prior's wide window), it tells
//! where the rest must be to within a few pixels, so they are searched for
//! in a window set by the frame's own evidence rather than by the filter's
//! covariance. That is both cheaper and independent of the filter's error.

use nalgebra::Vector2;

/// `p = centre + a (q - centre) + t`, with `a` a rotation and scale
/// (`[[a0, -a1], [a1, a0]]`): maps a predicted pixel `q` to the observed `p`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    /// Image point the rotation and scale are about, px.
    pub centre: Vector2<f64>,
    /// `(s cos θ, s sin θ)`.
    pub a: Vector2<f64>,
    /// Shift, px.
    pub t: Vector2<f64>,
}

impl Similarity {
    /// Where `q` goes.
    pub fn apply(&self, q: &Vector2<f64>) -> Vector2<f64> {
        let d = q - self.centre;
        self.centre
            + Vector2::new(
                self.a.x * d.x - self.a.y * d.y,
                self.a.y * d.x + self.a.x * d.y,
            )
            + self.t
    }

    /// The similarity through two pairs `(q, p)`, or `None` when the
    /// predicted points coincide.
    fn through(centre: Vector2<f64>, (q1, p1): Pair, (q2, p2): Pair) -> Option<Self> {
        // Complex division: a = (p1 - p2) / (q1 - q2).
        let (dq, dp) = (q1 - q2, p1 - p2);
        let n = dq.norm_squared();
        if n < 1.0 {
            return None;
        }
        let a = Vector2::new(
            (dp.x * dq.x + dp.y * dq.y) / n,
            (dp.y * dq.x - dp.x * dq.y) / n,
        );
        let mut s = Self {
            centre,
            a,
            t: Vector2::zeros(),
        };
        s.t = p1 - s.apply(&q1);
        Some(s)
    }

    /// Least squares over `pairs` (each `(q, p)`): linear in `(a, t)`.
    /// The pairs are walked three times (an iterator that can be cloned,
    /// so the inliers need no vector of their own).
    fn least_squares<'p>(
        centre: Vector2<f64>,
        pairs: impl Iterator<Item = &'p Pair> + Clone,
    ) -> Option<Self> {
        // Centre both point sets on their means: then a = Σ conj(dq) dp / Σ |dq|².
        let n = pairs.clone().count() as f64;
        let mq = pairs.clone().map(|(q, _)| q - centre).sum::<Vector2<f64>>() / n;
        let mp = pairs.clone().map(|(_, p)| p - centre).sum::<Vector2<f64>>() / n;
        let (mut num, mut den) = (Vector2::zeros(), 0.0);
        for (q, p) in pairs {
            let (dq, dp) = (q - centre - mq, p - centre - mp);
            num += Vector2::new(dq.x * dp.x + dq.y * dp.y, dq.x * dp.y - dq.y * dp.x);
            den += dq.norm_squared();
        }
        if den < 1.0 {
            return None;
        }
        let a = num / den;
        let rotated = Vector2::new(a.x * mq.x - a.y * mq.y, a.y * mq.x + a.x * mq.y);
        Some(Self {
            centre,
            a,
            t: mp - rotated,
        })
    }
}

/// A predicted pixel and the pixel of the feature it matched.
pub type Pair = (Vector2<f64>, Vector2<f64>);

/// A fitted similarity and how well it explains its inliers.
#[derive(Clone, Copy, Debug)]
pub struct Alignment {
    /// The transform.
    pub similarity: Similarity,
    /// Pairs within the threshold.
    pub inliers: usize,
    /// Root mean square of the inliers' residuals, px.
    pub rms_px: f64,
}

/// Hypotheses tried; with half the pairs right, the chance that all of them
/// miss is 0.75^64, about 1e-8.
const HYPOTHESES: usize = 64;

/// The similarity that most `pairs` agree with to within `threshold_px`
/// (RANSAC over two-pair samples, then least squares on the inliers), or
/// `None` when fewer than `min_inliers` agree. Deterministic: the samples
/// come from a fixed sequence.
pub fn align(
    centre: Vector2<f64>,
    pairs: &[Pair],
    threshold_px: f64,
    min_inliers: usize,
) -> Option<Alignment> {
    if pairs.len() < min_inliers.max(2) {
        return None;
    }
    let t2 = threshold_px * threshold_px;
    let count = |s: &Similarity| {
        pairs
            .iter()
            .filter(|(q, p)| (s.apply(q) - p).norm_squared() <= t2)
            .count()
    };
    // xorshift64: a fixed, cheap sample sequence.
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = |n: usize| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % n as u64) as usize
    };
    let mut best: Option<(usize, Similarity)> = None;
    for _ in 0..HYPOTHESES {
        let (i, j) = (next(pairs.len()), next(pairs.len()));
        if i == j {
            continue;
        }
        let Some(s) = Similarity::through(centre, pairs[i], pairs[j]) else {
            continue;
        };
        let n = count(&s);
        if best.is_none_or(|(m, _)| n > m) {
            best = Some((n, s));
        }
    }
    let (_, mut s) = best?;
    // Two rounds of least squares on the inliers of the last estimate.
    for _ in 0..2 {
        let current = s;
        let inliers = pairs
            .iter()
            .filter(move |(q, p)| (current.apply(q) - p).norm_squared() <= t2);
        if inliers.clone().count() < min_inliers.max(3) {
            return None;
        }
        s = Similarity::least_squares(centre, inliers)?;
    }
    let (inliers, sum_sq) = pairs
        .iter()
        .map(|(q, p)| (s.apply(q) - p).norm_squared())
        .filter(|&r2| r2 <= t2)
        .fold((0usize, 0.0), |(n, sum), r2| (n + 1, sum + r2));
    if inliers < min_inliers {
        return None;
    }
    let rms_px = (sum_sq / inliers as f64).sqrt();
    Some(Alignment {
        similarity: s,
        inliers,
        rms_px,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth() -> Similarity {
        let (s, th) = (1.02f64, 0.03f64);
        Similarity {
            centre: Vector2::new(320.0, 240.0),
            a: Vector2::new(s * th.cos(), s * th.sin()),
            t: Vector2::new(25.0, -40.0),
        }
    }

    /// Forty right pairs with up to half a pixel of noise among sixty wrong
    /// ones: the fit finds the forty and the transform to a tenth of a pixel.
    #[test]
    fn finds_the_transform_among_more_wrong_pairs_than_right_ones() {
        let s = truth();
        let mut pairs = Vec::new();
        for k in 0..100 {
            let q = Vector2::new((k * 37 % 640) as f64, (k * 53 % 480) as f64);
            let p = if k % 5 < 2 {
                let noise = Vector2::new(
                    ((k * 7) % 11) as f64 / 10.0 - 0.5,
                    ((k * 3) % 11) as f64 / 10.0 - 0.5,
                );
                s.apply(&q) + noise
            } else {
                Vector2::new((k * 91 % 640) as f64, (k * 17 % 480) as f64)
            };
            pairs.push((q, p));
        }
        let a = align(s.centre, &pairs, 3.0, 8).expect("aligned");
        assert!((40..=42).contains(&a.inliers), "{} inliers", a.inliers);
        assert!(a.rms_px < 0.6, "rms {}", a.rms_px);
        for q in [Vector2::new(0.0, 0.0), Vector2::new(640.0, 480.0)] {
            let e = (a.similarity.apply(&q) - s.apply(&q)).norm();
            assert!(e < 0.3, "corner off by {e} px");
        }
    }

    #[test]
    fn too_few_agreeing_pairs_give_no_alignment() {
        let s = truth();
        let mut pairs: Vec<Pair> = (0..5)
            .map(|k| {
                let q = Vector2::new(100.0 * k as f64, 50.0 * k as f64 + 10.0);
                (q, s.apply(&q))
            })
            .collect();
        pairs.extend((0..20).map(|k| {
            (
                Vector2::new((k * 31 % 640) as f64, (k * 29 % 480) as f64),
                Vector2::new((k * 13 % 640) as f64, (k * 71 % 480) as f64),
            )
        }));
        assert!(align(s.centre, &pairs, 3.0, 8).is_none());
    }
}
