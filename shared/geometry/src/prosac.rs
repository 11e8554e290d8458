//! PROSAC: progressive sampling from data sorted by match quality (Chum &
//! Matas 2005, "Matching with PROSAC - Progressive Sample Consensus").
//!
//! The data are sorted best first. RANSAC would draw `T_N` samples from all
//! `N` points; of those, `T_n = T_N Π_{i=0}^{m-1} (n-i)/(N-i)` (sec. 2.2)
//! would on average lie wholly within the top `n`. PROSAC draws the same
//! samples in the order of the best point they contain, so the top-ranked
//! points are tried first. With `T_{n+1} = T_n (n+1)/(n+1-m)` and the
//! integer schedule `T'_{n+1} = T'_n + ⌈T_{n+1} - T_n⌉`, `T'_m = 1`
//! (the growth function), sample `t` is drawn from the top `n_t` points
//! where `n_t` is the smallest `n` with `T'_n ≥ t`: the `n_t`-th point plus
//! `m - 1` points drawn at random from the `n_t - 1` above it. Once `t`
//! passes `T'_N` every sample is drawn uniformly from all `N`: PROSAC falls
//! back to RANSAC, so a useless ordering costs at most the samples spent
//! before that.
//!
//! Termination (sec. 2.3) is RANSAC's, applied to every prefix: with `I_n`
//! the inliers of the best model among the top `n`, stop once some `n*`
//! whose support is not random (`I_n* ≥ I_min(n*)`, the non-randomness test)
//! has had at least `k(n*) = ln(1-p) / ln(1 - (I_n*/n*)^m)` samples drawn
//! wholly within it (maximality). `n* = N` is RANSAC's own criterion.

use rand::rngs::StdRng;
use rand::Rng;

/// The progressive sampler of one RANSAC run.
#[derive(Clone, Debug)]
pub struct ProsacSampler {
    n_total: usize,
    m: usize,
    /// `T'_n` for `n = 0..=N` (only `n >= m` is used).
    schedule: Vec<u64>,
    /// Current prefix size `n_t`.
    n: usize,
    /// Samples drawn.
    t: u64,
    /// Samples drawn with each prefix size (`drawn[N]` holds the uniform ones too).
    drawn: Vec<u64>,
}

impl ProsacSampler {
    /// A sampler over `n_total` sorted points, samples of `m`, with `T_N =
    /// growth_samples` (after which sampling is uniform).
    pub fn new(n_total: usize, m: usize, growth_samples: u64) -> Self {
        let mut schedule = vec![0u64; n_total + 1];
        if n_total >= m && m > 0 {
            // T_m = T_N Π (m-i)/(N-i), then T_{n+1} = T_n (n+1)/(n+1-m).
            let mut t_n = growth_samples as f64;
            for i in 0..m {
                t_n *= (m - i) as f64 / (n_total - i) as f64;
            }
            let mut t_prime = 1u64;
            schedule[m] = t_prime;
            for n in m..n_total {
                let t_next = t_n * (n + 1) as f64 / (n + 1 - m) as f64;
                t_prime += (t_next - t_n).ceil().max(0.0) as u64;
                schedule[n + 1] = t_prime;
                t_n = t_next;
            }
        }
        Self {
            n_total,
            m,
            schedule,
            n: m.min(n_total),
            t: 0,
            drawn: vec![0; n_total + 1],
        }
    }

    /// Samples drawn so far.
    pub fn samples_drawn(&self) -> u64 {
        self.t
    }

    /// Samples drawn so far that lie wholly within the top `n` points.
    pub fn samples_within(&self, n: usize) -> u64 {
        self.drawn[..=n.min(self.n_total)].iter().sum()
    }

    /// Fills `sample` with the next sample's distinct indices (into the sorted data).
    pub fn draw(&mut self, rng: &mut StdRng, sample: &mut [usize]) {
        debug_assert_eq!(sample.len(), self.m);
        self.t += 1;
        while self.n < self.n_total && self.t > self.schedule[self.n] {
            self.n += 1;
        }
        self.drawn[self.n] += 1;
        if self.t > self.schedule[self.n] {
            // Past T'_N: uniform over all N.
            draw_distinct(rng, self.n_total, sample);
        } else {
            // The n-th point and m - 1 from the n - 1 above it.
            let n = self.n;
            draw_distinct(rng, n - 1, &mut sample[..self.m - 1]);
            sample[self.m - 1] = n - 1;
        }
    }
}

/// Fills `sample` with distinct indices below `n` (rejection sampling: `sample` is tiny).
pub(crate) fn draw_distinct(rng: &mut StdRng, n: usize, sample: &mut [usize]) {
    for k in 0..sample.len() {
        loop {
            let candidate = rng.random_range(0..n);
            if !sample[..k].contains(&candidate) {
                sample[k] = candidate;
                break;
            }
        }
    }
}

/// `I_min(n)` of the non-randomness test (PROSAC sec. 2.3): the least support
/// that a model from a sample of `m` within the top `n` reaches by chance with
/// probability under `psi`, when a random point is consistent with a wrong
/// model with probability `beta`. The binomial tail `Σ_{i≥j} C(n-m, i-m)
/// β^{i-m} (1-β)^{n-i+m}` is summed exactly, from the top down.
pub fn min_nonrandom_support(n: usize, m: usize, beta: f64, psi: f64) -> usize {
    if n <= m {
        return n;
    }
    let trials = n - m;
    let beta = beta.clamp(1e-12, 1.0 - 1e-12);
    // Counts more than 10 standard deviations above the mean carry a
    // probability far below any ψ in use: start the walk there, at
    // ln P(k_hi) = ln C(trials, k_hi) + k_hi ln β + (trials - k_hi) ln(1 - β).
    let mean = trials as f64 * beta;
    let sd = (mean * (1.0 - beta)).sqrt();
    let k_hi = ((mean + 10.0 * sd + 10.0).ceil() as usize).min(trials);
    let ln_choose: f64 = (0..k_hi)
        .map(|j| ((trials - j) as f64 / (j + 1) as f64).ln())
        .sum();
    let mut ln_p = ln_choose + k_hi as f64 * beta.ln() + (trials - k_hi) as f64 * (1.0 - beta).ln();
    // Walk down with P(k-1)/P(k) = k (1-β) / ((trials-k+1) β).
    let ratio_ln = ((1.0 - beta) / beta).ln();
    let mut tail = 0.0f64;
    let mut k = k_hi;
    loop {
        tail += ln_p.exp();
        if tail >= psi {
            // k is the first count whose tail reaches ψ: I_min is one above.
            return (m + k + 1).min(n);
        }
        if k == 0 {
            return m;
        }
        ln_p += (k as f64).ln() - ((trials - k + 1) as f64).ln() + ratio_ln;
        k -= 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn growth_starts_at_the_top_and_ends_uniform() {
        let mut s = ProsacSampler::new(100, 3, 2000);
        let mut rng = StdRng::seed_from_u64(1);
        let mut sample = [0usize; 3];
        // The first sample is the top three.
        s.draw(&mut rng, &mut sample);
        let mut first = sample;
        first.sort();
        assert_eq!(first, [0, 1, 2]);
        // Early samples stay near the top; every sample has distinct indices.
        let mut max_early = 0;
        for _ in 0..50 {
            s.draw(&mut rng, &mut sample);
            assert!(sample[0] != sample[1] && sample[0] != sample[2] && sample[1] != sample[2]);
            max_early = max_early.max(*sample.iter().max().unwrap());
        }
        assert!(max_early < 60, "early samples reached index {max_early}");
        // After T_N samples, the whole set is used, the bottom included.
        let mut seen_bottom = false;
        for _ in 0..5000 {
            s.draw(&mut rng, &mut sample);
            seen_bottom |= sample.iter().any(|&i| i >= 95);
        }
        assert!(seen_bottom);
        assert_eq!(s.samples_within(100), s.samples_drawn());
    }

    #[test]
    fn schedule_matches_the_expected_counts() {
        // T'_N ≈ T_N: the growth schedule spends T_N samples before uniform sampling.
        let s = ProsacSampler::new(500, 3, 20_000);
        let last = s.schedule[500];
        assert!((19_500..=21_000).contains(&last), "T'_N = {last}");
        assert!(s.schedule.windows(2).skip(3).all(|w| w[1] >= w[0]));
    }

    #[test]
    fn non_random_support_grows_with_n_and_beta() {
        let a = min_nonrandom_support(100, 3, 0.01, 0.05);
        let b = min_nonrandom_support(500, 3, 0.01, 0.05);
        let c = min_nonrandom_support(500, 3, 0.05, 0.05);
        assert!(a < b && b < c, "{a} {b} {c}");
        // Binomial(497, 0.01): mean 4.97; the 5% tail starts near 9.
        assert!((3 + 8..=3 + 11).contains(&b), "I_min = {b}");
    }
}
