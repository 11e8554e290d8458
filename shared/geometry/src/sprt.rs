//! Wald's sequential probability ratio test in RANSAC's verification step
//! (Matas & Chum 2005, "Randomized RANSAC with Sequential Probability Ratio
//! Test"; Chum & Matas 2008, "Optimal Randomized RANSAC", PAMI 30(8)).
//!
//! A model is verified point by point, in random order. Each point is
//! consistent with the model (`x = 1`) or not (`x = 0`). Under `H_g` (the
//! model is good) a point is consistent with probability `ε`, the inlier
//! ratio; under `H_b` (bad model) with probability `δ`. After `j` points the
//! likelihood ratio is
//!
//! `λ_j = Π_r p(x_r | H_b) / p(x_r | H_g)`, each factor `δ/ε` for a
//! consistent point and `(1-δ)/(1-ε)` for an inconsistent one
//! (Matas & Chum 2005, eq. 1 and its recursive form),
//!
//! and the model is rejected as bad the moment `λ_j > A`. Wald's bound gives
//! the probability of rejecting a good model as `α ≤ 1/A`. The optimal `A`
//! (the one minimising the expected time of the whole RANSAC) solves
//!
//! `A* = t_M C / m_S + 1 + ln A*`, with
//! `C = (1-δ) ln((1-δ)/(1-ε)) + δ ln(δ/ε)` (Chum & Matas 2008, sec. 4,
//! the threshold and the expected information of one point under `H_b`),
//!
//! `t_M` the time to compute the models of one sample in units of one
//! point's verification and `m_S` the models per sample. It is found by the
//! fixed-point iteration `A₀ = t_M C / m_S + 1`, `A_{n+1} = A₀ + ln A_n`.
//!
//! `ε` and `δ` are not known in advance: `ε` is set from the best model so
//! far, `δ` is the mean fraction of consistent points over the rejected
//! models, and a new test is designed whenever either moves (Chum & Matas
//! 2008, Algorithm 1). Because every test rejects a good sample with
//! probability `1/A_i`, the stopping rule is the modified one of sec. 5: stop
//! once `η = Π_i (1 - P_g (1 - 1/A_i))^{k_i} ≤ 1 - p`, `k_i` the samples
//! verified under test `i` and `P_g = ε^m` with the current `ε`.
//!
//! Here a point's consistency is reported in chunks (the estimator scores in
//! vector lanes), so `λ` is compared with `A` after each chunk instead of
//! after each point: the test rejects a bad model at most one chunk later,
//! never a model that the per-point test would keep.

/// Settings of the SPRT verification.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SprtOptions {
    /// `t_M`: time to compute the models of one sample, in units of the time
    /// to verify one point against one model.
    pub model_cost: f64,
    /// `m_S` assumed until it is measured: models per sample.
    pub models_per_sample: f64,
    /// `ε₀`: the inlier ratio assumed before any model is accepted.
    pub initial_epsilon: f64,
    /// `δ₀`: the fraction of points consistent with a bad model, assumed
    /// until rejected models measure it.
    pub initial_delta: f64,
    /// A new test is designed when `δ`'s estimate moves by more than this
    /// fraction of the value the current test uses.
    pub redesign_change: f64,
    /// Least `A` used, whatever the optimum says: by Wald's bound a test
    /// rejects a good model with probability at most `1/A`.
    pub min_threshold: f64,
}

impl Default for SprtOptions {
    fn default() -> Self {
        Self {
            // P3P (Lambda Twist, with the degeneracy check and the sample draw)
            // costs about as much as verifying 100-200 points in vector lanes
            // (measured: about 0.3 µs against 2-3 ns a point).
            model_cost: 150.0,
            models_per_sample: 2.0,
            initial_epsilon: 0.1,
            initial_delta: 0.01,
            redesign_change: 0.1,
            // At most 5% of good models rejected. The optimal A for cheap
            // verification is near 8 here (12%), and PROSAC's first samples,
            // mostly good, are too valuable to lose one in eight: a lost good
            // model also counts toward δ and weakens every later test.
            min_threshold: 20.0,
        }
    }
}

/// The SPRT state of one RANSAC run: the current test, the estimates of
/// `ε` and `δ`, and the history of tests for the stopping rule.
#[derive(Clone, Debug)]
pub struct Sprt {
    options: SprtOptions,
    epsilon: f64,
    delta: f64,
    log_a: f64,
    /// `ln(δ/ε)`: the log-likelihood step of a consistent point.
    step_consistent: f64,
    /// `ln((1-δ)/(1-ε))`: the step of an inconsistent point.
    step_inconsistent: f64,
    /// `(A_i, k_i)` of every test designed so far, the last is current.
    history: Vec<(f64, usize)>,
    /// Sum over rejected models of their fraction of consistent points.
    rejected_consistent_sum: f64,
    rejected_models: usize,
    /// Models and samples seen so far, for `m_S`.
    models: usize,
    samples: usize,
}

impl Sprt {
    /// A test designed from the options' `ε₀`, `δ₀`.
    pub fn new(options: SprtOptions) -> Self {
        let mut s = Self {
            options,
            epsilon: options.initial_epsilon,
            delta: options.initial_delta,
            log_a: f64::INFINITY,
            step_consistent: 0.0,
            step_inconsistent: 0.0,
            history: Vec::new(),
            rejected_consistent_sum: 0.0,
            rejected_models: 0,
            models: 0,
            samples: 0,
        };
        s.design();
        s
    }

    /// `A` of the current test.
    pub fn threshold(&self) -> f64 {
        self.log_a.exp()
    }

    /// The current estimates `(ε, δ)`.
    pub fn estimates(&self) -> (f64, f64) {
        (self.epsilon, self.delta)
    }

    /// Tests designed so far.
    pub fn tests_designed(&self) -> usize {
        self.history.len()
    }

    fn models_per_sample(&self) -> f64 {
        if self.samples >= 10 {
            (self.models as f64 / self.samples as f64).max(1.0)
        } else {
            self.options.models_per_sample
        }
    }

    /// Designs the test for the current `ε`, `δ` (Chum & Matas 2008, sec. 4).
    fn design(&mut self) {
        let (e, d) = (self.epsilon, self.delta);
        // A test needs good models to look better than bad ones; otherwise
        // it would reject everything: it is then off (A = ∞) until ε grows.
        if !(d > 0.0 && e > d && e < 1.0 && d < 1.0) {
            self.log_a = f64::INFINITY;
            self.step_consistent = 0.0;
            self.step_inconsistent = 0.0;
            self.history.push((f64::INFINITY, 0));
            return;
        }
        self.step_consistent = (d / e).ln();
        self.step_inconsistent = ((1.0 - d) / (1.0 - e)).ln();
        // C: expected log-likelihood gain of one point under H_b.
        let c = (1.0 - d) * self.step_inconsistent + d * self.step_consistent;
        let a0 = self.options.model_cost * c / self.models_per_sample() + 1.0;
        let mut a = a0;
        for _ in 0..50 {
            let next = a0 + a.ln();
            if (next - a).abs() < 1e-6 * a {
                a = next;
                break;
            }
            a = next;
        }
        let a = a.max(self.options.min_threshold).max(1.0 + f64::EPSILON);
        self.log_a = a.ln();
        self.history.push((a, 0));
    }

    /// Adds a chunk of `tested` points, `consistent` of them consistent, to
    /// the log-likelihood ratio `log_lambda`; false when the model is now
    /// rejected (`λ > A`).
    #[inline]
    pub fn keep(&self, log_lambda: &mut f64, consistent: usize, tested: usize) -> bool {
        *log_lambda += consistent as f64 * self.step_consistent
            + (tested - consistent) as f64 * self.step_inconsistent;
        *log_lambda <= self.log_a
    }

    /// Records one sample that gave `models` models to verify.
    pub fn sample_verified(&mut self, models: usize) {
        self.samples += 1;
        self.models += models;
        if let Some(last) = self.history.last_mut() {
            last.1 += 1;
        }
    }

    /// Records a rejected model that had `consistent` of `tested` points
    /// consistent; re-designs the test when `δ`'s estimate moved.
    pub fn rejected(&mut self, consistent: usize, tested: usize) {
        if tested == 0 {
            return;
        }
        self.rejected_models += 1;
        self.rejected_consistent_sum += consistent as f64 / tested as f64;
        let estimate = self.rejected_consistent_sum / self.rejected_models as f64;
        // Keep δ off zero (a test with δ = 0 would reject on the first
        // inconsistent point) and below ε/2: the few good models a test
        // rejects must not drag δ up to ε, where no model would pass any more.
        let estimate = estimate.max(1e-4).min(0.5 * self.epsilon);
        if (estimate - self.delta).abs() > self.options.redesign_change * self.delta {
            self.delta = estimate;
            self.design();
        }
    }

    /// Records a new best model with inlier ratio `epsilon`; re-designs the
    /// test when it is above the one in use.
    pub fn new_best(&mut self, epsilon: f64) {
        if epsilon > self.epsilon {
            self.epsilon = epsilon;
            self.design();
        }
    }

    /// `ln η`: the log probability that every good sample so far was missed
    /// or rejected (Chum & Matas 2008, sec. 5), for a sample of `sample_size`
    /// points and the inlier ratio `epsilon` of the best model.
    pub fn log_miss_probability(&self, epsilon: f64, sample_size: usize) -> f64 {
        let p_good = epsilon.clamp(0.0, 1.0).powi(sample_size as i32);
        self.history
            .iter()
            .map(|&(a, k)| {
                let accept_good = 1.0 - 1.0 / a;
                k as f64 * (-p_good * accept_good).ln_1p()
            })
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threshold_solves_its_fixed_point_equation() {
        let options = SprtOptions {
            initial_epsilon: 0.2,
            initial_delta: 0.01,
            model_cost: 1000.0,
            ..Default::default()
        };
        let s = Sprt::new(options);
        let (e, d) = (0.2f64, 0.01f64);
        let c = (1.0 - d) * ((1.0 - d) / (1.0 - e)).ln() + d * (d / e).ln();
        let a = s.threshold();
        let rhs = 1000.0 * c / 2.0 + 1.0 + a.ln();
        assert!((a - rhs).abs() < 1e-4 * a, "A = {a}, rhs = {rhs}");
        assert!(a > options.min_threshold);
        // A cheaper model gives a smaller optimum, held at the floor.
        let cheap = Sprt::new(SprtOptions {
            model_cost: 10.0,
            ..options
        });
        // (A is kept as ln A, so it comes back to within rounding.)
        assert!((cheap.threshold() - options.min_threshold).abs() < 1e-9);
    }

    #[test]
    fn rejects_bad_models_early_and_keeps_good_ones() {
        let s = Sprt::new(SprtOptions {
            initial_epsilon: 0.15,
            initial_delta: 0.01,
            ..Default::default()
        });
        // A bad model: no point consistent: rejected within a few tens of points.
        let mut lambda = 0.0;
        let mut tested = 0;
        while s.keep(&mut lambda, 0, 1) {
            tested += 1;
            assert!(tested < 100, "never rejected");
        }
        assert!(tested < 60, "rejected after {tested} points");
        // A good model: 15% of points consistent, spread evenly: never rejected over 500.
        let mut lambda = 0.0;
        for chunk in 0..50 {
            let consistent = if chunk % 2 == 0 { 2 } else { 1 };
            assert!(s.keep(&mut lambda, consistent, 10), "chunk {chunk}");
        }
    }

    #[test]
    fn delta_follows_the_rejected_models() {
        let mut s = Sprt::new(SprtOptions::default());
        let designed = s.tests_designed();
        for _ in 0..20 {
            s.rejected(3, 100);
        }
        let (_, d) = s.estimates();
        assert!((d - 0.03).abs() < 1e-12, "δ = {d}");
        assert!(s.tests_designed() > designed);
        // Rejected models that look good do not push δ past ε/2.
        for _ in 0..200 {
            s.rejected(30, 100);
        }
        let (e, d) = s.estimates();
        assert!(d <= 0.5 * e, "δ = {d}, ε = {e}");
    }

    #[test]
    fn miss_probability_is_the_plain_one_when_no_good_model_is_rejected() {
        // With A → ∞ the modified criterion is RANSAC's own: (1 - ε^m)^k.
        let mut s = Sprt::new(SprtOptions {
            initial_epsilon: 0.5,
            initial_delta: 1e-9,
            model_cost: 1e12,
            ..Default::default()
        });
        for _ in 0..69 {
            s.sample_verified(1);
        }
        let ln_eta = s.log_miss_probability(0.5, 3);
        let plain = 69.0 * (1.0f64 - 0.125).ln();
        assert!((ln_eta - plain).abs() < 1e-6 * plain.abs());
        // With a finite A the same samples leave a larger miss probability.
        let mut t = Sprt::new(SprtOptions {
            initial_epsilon: 0.5,
            ..Default::default()
        });
        for _ in 0..69 {
            t.sample_verified(1);
        }
        assert!(t.log_miss_probability(0.5, 3) > ln_eta);
    }
}
