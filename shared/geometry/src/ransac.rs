//! RANSAC generic over an estimator (paper sec. 2; Fischler and Bolles 1981).
//!
//! The loop draws minimal samples, lets the estimator turn each into zero or
//! more models, scores every model (MSAC: the truncated quadratic cost, which
//! ranks models of equal inlier count by how well they fit), runs a local
//! optimisation on each new best model (LO-RANSAC, Chum et al. 2003) and stops
//! after `N(p) = log(1 - p) / log(1 - w^s)` samples, re-computed as the best
//! inlier ratio `w` grows (the paper's formula with sample size `s = 3`).
//!
//! Two switches serve high outlier ratios, each on its own:
//! - [`RansacOptions::sprt`]: verification by Wald's sequential test
//!   ([`crate::sprt`]), which rejects most bad models after a few tens of
//!   points, with the stopping rule that accounts for the good ones it rejects;
//! - [`Sampling::Progressive`]: PROSAC ([`crate::prosac`]) when the estimator's
//!   data are sorted by match quality, best first.
//!
//! The estimator owns the data and the threshold; this module never looks at
//! them, which is why it can be tested with a model that is a plain integer.

use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::prosac::{draw_distinct, min_nonrandom_support, ProsacSampler};
use crate::sprt::{Sprt, SprtOptions};

/// What RANSAC needs from a model family.
pub trait Estimator {
    /// A hypothesis (a pose, a line, an integer in the tests).
    type Model: Clone;
    /// Data points in a minimal sample.
    const SAMPLE_SIZE: usize;

    /// Number of data points.
    fn num_data(&self) -> usize;
    /// True when the sample cannot define a model (checked before solving).
    fn is_degenerate(&self, _sample: &[usize]) -> bool {
        false
    }
    /// Clears `models` and pushes every model the sample defines.
    fn generate_models(&mut self, sample: &[usize], models: &mut Vec<Self::Model>);
    /// Scores a model. May stop early and return any score worse than `bound`
    /// once its cost exceeds `bound.cost`.
    fn score(&self, model: &Self::Model, bound: &Score) -> Score;
    /// Scores a model as [`Estimator::score`] does while reporting each
    /// chunk of points verified to `keep` (points consistent, points in the
    /// chunk); returns `None` as soon as `keep` returns false. SPRT needs the
    /// points verified in random order: an estimator whose data are sorted
    /// must verify them in a shuffled order. The default verifies everything
    /// in one chunk.
    fn score_sequential(
        &self,
        model: &Self::Model,
        bound: &Score,
        keep: &mut dyn FnMut(usize, usize) -> bool,
    ) -> Option<Score> {
        let score = self.score(model, bound);
        keep(score.inliers, self.num_data()).then_some(score)
    }
    /// Sets `flags[i]` to whether data point `i` (sample index order) is an
    /// inlier of `model`; PROSAC's termination needs it. The default leaves
    /// `flags` empty, and PROSAC then stops by RANSAC's rule alone.
    fn inlier_flags(&self, _model: &Self::Model, flags: &mut Vec<bool>) {
        flags.clear();
    }
    /// Local optimisation of a new best model; `None` if it does not apply.
    fn local_optimize(&mut self, _model: &Self::Model, _score: &Score) -> Option<Self::Model> {
        None
    }
}

/// The MSAC score of a model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Score {
    /// Data within the threshold.
    pub inliers: usize,
    /// `Σ min(e², d²)`: lower is better.
    pub cost: f64,
}

impl Score {
    /// A score worse than any real one.
    pub const WORST: Score = Score {
        inliers: 0,
        cost: f64::INFINITY,
    };

    /// True when `self` ranks above `other`.
    pub fn is_better_than(&self, other: &Score) -> bool {
        self.cost < other.cost
    }
}

/// How RANSAC draws its minimal samples.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sampling {
    /// Every sample uniformly from all data.
    Uniform,
    /// PROSAC over data sorted best first, uniform after `growth_samples`
    /// samples (`T_N`).
    Progressive {
        /// `T_N`: samples over which the drawing set grows to all data.
        growth_samples: u64,
    },
}

impl Sampling {
    /// PROSAC with `T_N = 20000`, the samples uniform RANSAC would need at
    /// about 20% inliers and p = 0.9999 (about 1150 are needed at 20%, so the
    /// top of the ranking is well explored before the fallback).
    pub const PROGRESSIVE: Sampling = Sampling::Progressive {
        growth_samples: 20_000,
    };
}

/// How long RANSAC runs and how it draws samples.
#[derive(Clone, Copy, Debug)]
pub struct RansacOptions {
    /// Probability `p` that at least one all-inlier sample was drawn.
    pub confidence: f64,
    /// Fewest samples drawn, even when `N(p)` is smaller.
    pub min_iterations: usize,
    /// Most samples drawn, whatever `N(p)` says.
    pub max_iterations: usize,
    /// Seed of the sampler, so runs replay exactly.
    pub seed: u64,
    /// Run the estimator's local optimisation on each new best model.
    pub local_optimization: bool,
    /// Verify models with SPRT (early rejection of bad models); `None` scores
    /// every model on every point (up to MSAC's cost bound).
    pub sprt: Option<SprtOptions>,
    /// Uniform or progressive (PROSAC) sampling.
    pub sampling: Sampling,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            confidence: 0.9999,
            min_iterations: 0,
            max_iterations: 10_000,
            seed: 0x10de_57a2,
            local_optimization: true,
            sprt: Some(SprtOptions::default()),
            sampling: Sampling::Uniform,
        }
    }
}

/// What a RANSAC run found and what it cost.
#[derive(Clone, Debug)]
pub struct RansacResult<M> {
    /// The best model, `None` when no sample gave one.
    pub model: Option<M>,
    /// Its score.
    pub score: Score,
    /// Samples drawn (degenerate ones included).
    pub iterations: usize,
    /// Samples rejected as degenerate before solving.
    pub degenerate_samples: usize,
    /// Models scored.
    pub models_scored: usize,
    /// Models rejected by SPRT before all points were verified.
    pub models_rejected_early: usize,
}

/// The paper's `N(p) = log(1 - p) / log(1 - w^s)`, at least 1, capped by `max`.
pub fn required_iterations(
    confidence: f64,
    inlier_ratio: f64,
    sample_size: usize,
    max: usize,
) -> usize {
    let w_s = inlier_ratio.clamp(0.0, 1.0).powi(sample_size as i32);
    if w_s >= 1.0 - f64::EPSILON {
        return 1;
    }
    if w_s <= 0.0 {
        return max;
    }
    let n = (1.0 - confidence).ln() / (1.0 - w_s).ln();
    if n.is_finite() {
        (n.ceil().max(1.0) as usize).min(max)
    } else {
        max
    }
}

/// Where the samples come from: uniform, or PROSAC with its termination state.
enum Sampler {
    Uniform,
    Progressive {
        sampler: ProsacSampler,
        /// `n*` and `k(n*)` of PROSAC's termination, from the best model.
        stop_at: Option<(usize, u64)>,
        flags: Vec<bool>,
    },
}

/// The sample and model buffers of [`ransac_with`], kept between calls so
/// that a warm loop allocates nothing for them.
#[derive(Clone, Debug)]
pub struct RansacBuffers<M> {
    sample: Vec<usize>,
    models: Vec<M>,
}

impl<M> RansacBuffers<M> {
    /// Buffers for samples of `sample_size` points that give at most
    /// `models` models each.
    pub fn with_capacity(sample_size: usize, models: usize) -> Self {
        Self {
            sample: Vec::with_capacity(sample_size),
            models: Vec::with_capacity(models),
        }
    }
}

impl<M> Default for RansacBuffers<M> {
    fn default() -> Self {
        Self {
            sample: Vec::new(),
            models: Vec::new(),
        }
    }
}

/// Runs RANSAC over `estimator`.
pub fn ransac<E: Estimator>(estimator: &mut E, options: &RansacOptions) -> RansacResult<E::Model> {
    ransac_with(estimator, options, &mut RansacBuffers::default())
}

/// [`ransac`] with its sample and model buffers given (and kept for the
/// next call). SPRT's history and PROSAC's state are still made per call.
pub fn ransac_with<E: Estimator>(
    estimator: &mut E,
    options: &RansacOptions,
    buffers: &mut RansacBuffers<E::Model>,
) -> RansacResult<E::Model> {
    let n = estimator.num_data();
    let s = E::SAMPLE_SIZE;
    let mut result = RansacResult {
        model: None,
        score: Score::WORST,
        iterations: 0,
        degenerate_samples: 0,
        models_scored: 0,
        models_rejected_early: 0,
    };
    if n < s || s == 0 {
        return result;
    }
    let mut rng = StdRng::seed_from_u64(options.seed);
    let RansacBuffers { sample, models } = buffers;
    sample.clear();
    sample.resize(s, 0);
    let mut required = options.max_iterations;
    let mut sprt = options.sprt.map(Sprt::new);
    let mut sampler = match options.sampling {
        Sampling::Uniform => Sampler::Uniform,
        Sampling::Progressive { growth_samples } => Sampler::Progressive {
            sampler: ProsacSampler::new(n, s, growth_samples),
            stop_at: None,
            flags: Vec::new(),
        },
    };
    let log_miss_target = (1.0 - options.confidence).ln();

    loop {
        let plain_done = match &sprt {
            // Chum & Matas 2008 sec. 5: stop once η ≤ 1 - p.
            Some(sprt) => {
                result.model.is_some()
                    && sprt.log_miss_probability(result.score.inliers as f64 / n as f64, s)
                        <= log_miss_target
            }
            None => result.iterations >= required,
        };
        // PROSAC's maximality (sec. 2.3) on n*; with SPRT each good sample
        // survives the test with probability 1 - 1/A, which the count discounts.
        let prosac_done = match &sampler {
            Sampler::Progressive {
                sampler, stop_at, ..
            } => stop_at.is_some_and(|(n_star, k)| {
                let survive = sprt.as_ref().map_or(1.0, |t| 1.0 - 1.0 / t.threshold());
                sampler.samples_within(n_star) as f64 * survive >= k as f64
            }),
            Sampler::Uniform => false,
        };
        let done = result.iterations >= options.max_iterations
            || (result.iterations >= options.min_iterations && (plain_done || prosac_done));
        if done {
            break;
        }
        result.iterations += 1;
        match &mut sampler {
            Sampler::Uniform => draw_distinct(&mut rng, n, sample),
            Sampler::Progressive { sampler, .. } => sampler.draw(&mut rng, sample),
        }
        if estimator.is_degenerate(sample) {
            result.degenerate_samples += 1;
            continue;
        }
        estimator.generate_models(sample, models);
        if let Some(sprt) = &mut sprt {
            sprt.sample_verified(models.len());
        }
        let mut improved = false;
        for model in models.iter() {
            result.models_scored += 1;
            let score = match &mut sprt {
                None => Some(estimator.score(model, &result.score)),
                Some(sprt) => {
                    let (mut log_lambda, mut consistent, mut tested) = (0.0, 0, 0);
                    let test: &Sprt = sprt;
                    let outcome = estimator.score_sequential(model, &result.score, &mut |c, t| {
                        consistent += c;
                        tested += t;
                        test.keep(&mut log_lambda, c, t)
                    });
                    if outcome.is_none() {
                        result.models_rejected_early += 1;
                        sprt.rejected(consistent, tested);
                    }
                    outcome
                }
            };
            if let Some(score) = score.filter(|s| s.is_better_than(&result.score)) {
                result.score = score;
                result.model = Some(model.clone());
                improved = true;
            }
        }
        if !improved {
            continue;
        }
        if options.local_optimization {
            let best = result.model.clone().expect("improved implies a model");
            if let Some(optimized) = estimator.local_optimize(&best, &result.score) {
                let score = estimator.score(&optimized, &Score::WORST);
                if score.is_better_than(&result.score) {
                    result.score = score;
                    result.model = Some(optimized);
                }
            }
        }
        let w = result.score.inliers as f64 / n as f64;
        required = required_iterations(options.confidence, w, s, options.max_iterations);
        if let Some(sprt) = &mut sprt {
            sprt.new_best(w);
        }
        if let Sampler::Progressive { stop_at, flags, .. } = &mut sampler {
            let beta = sprt.as_ref().map_or(0.01, |t| t.estimates().1);
            let best = result.model.as_ref().expect("improved implies a model");
            estimator.inlier_flags(best, flags);
            *stop_at = prosac_stop(flags, s, beta, options);
        }
    }
    result
}

/// PROSAC's termination target `(n*, k(n*))` for the best model's inlier
/// flags in sorted order (sec. 2.3): among the prefixes whose support passes
/// the non-randomness test (`ψ = 0.05`), the one needing the fewest samples.
fn prosac_stop(
    flags: &[bool],
    s: usize,
    beta: f64,
    options: &RansacOptions,
) -> Option<(usize, u64)> {
    let mut best: Option<(usize, u64)> = None;
    let mut support = 0usize;
    for (i, &inlier) in flags.iter().enumerate() {
        support += usize::from(inlier);
        let prefix = i + 1;
        if prefix < s + 1 || !inlier {
            continue;
        }
        let k = required_iterations(
            options.confidence,
            support as f64 / prefix as f64,
            s,
            options.max_iterations,
        ) as u64;
        if best.is_some_and(|(_, kb)| kb <= k) {
            continue;
        }
        if support >= min_nonrandom_support(prefix, s, beta, 0.05) {
            best = Some((prefix, k));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    //! RANSAC logic with a mock estimator whose model is a plain integer:
    //! the data are integers, a model is one value, inliers equal it.
    use super::*;

    struct IntegerEstimator {
        data: Vec<i64>,
        lo_calls: usize,
    }

    impl Estimator for IntegerEstimator {
        type Model = i64;
        const SAMPLE_SIZE: usize = 1;

        fn num_data(&self) -> usize {
            self.data.len()
        }
        fn is_degenerate(&self, sample: &[usize]) -> bool {
            self.data[sample[0]] < 0
        }
        fn generate_models(&mut self, sample: &[usize], models: &mut Vec<i64>) {
            models.clear();
            models.push(self.data[sample[0]]);
        }
        fn score(&self, model: &i64, _bound: &Score) -> Score {
            let inliers = self.data.iter().filter(|&&d| d == *model).count();
            Score {
                inliers,
                cost: (self.data.len() - inliers) as f64,
            }
        }
        fn inlier_flags(&self, model: &i64, flags: &mut Vec<bool>) {
            flags.clear();
            flags.extend(self.data.iter().map(|d| d == model));
        }
        fn local_optimize(&mut self, model: &i64, _score: &Score) -> Option<i64> {
            self.lo_calls += 1;
            Some(*model)
        }
    }

    /// Plain RANSAC: no SPRT, uniform sampling.
    fn plain() -> RansacOptions {
        RansacOptions {
            sprt: None,
            ..Default::default()
        }
    }

    fn data_with_inlier_ratio(inliers: usize, outliers: usize) -> Vec<i64> {
        let mut d: Vec<i64> = (0..outliers as i64).map(|i| 1000 + i).collect();
        d.extend(std::iter::repeat_n(7, inliers));
        d
    }

    #[test]
    fn finds_the_majority_value_and_stops_early() {
        let mut est = IntegerEstimator {
            data: data_with_inlier_ratio(50, 50),
            lo_calls: 0,
        };
        let r = ransac(&mut est, &plain());
        assert_eq!(r.model, Some(7));
        // The 50 copies of 7, and none of the 50 distinct outliers.
        assert_eq!(r.score.inliers, 50);
        // N(0.9999) for w = 0.5, s = 1 is 14: the loop stops there, not at max_iterations.
        assert_eq!(r.iterations, required_iterations(0.9999, 0.5, 1, 10_000));
        // Local optimisation runs on every new best model: at least the first.
        assert!(est.lo_calls >= 1);
    }

    #[test]
    fn more_inliers_need_fewer_iterations() {
        let run = |inl: usize| {
            let mut est = IntegerEstimator {
                data: data_with_inlier_ratio(inl, 100 - inl),
                lo_calls: 0,
            };
            ransac(&mut est, &plain()).iterations
        };
        assert!(run(90) < run(50));
        assert!(run(50) < run(20));
    }

    #[test]
    fn all_degenerate_samples_give_no_model() {
        let mut est = IntegerEstimator {
            data: vec![-1; 10],
            lo_calls: 0,
        };
        let opts = RansacOptions {
            max_iterations: 50,
            ..plain()
        };
        let r = ransac(&mut est, &opts);
        assert!(r.model.is_none());
        // Every one of the max_iterations samples is degenerate.
        assert_eq!(r.degenerate_samples, 50);
    }

    #[test]
    fn required_iterations_matches_the_paper() {
        // Paper sec. 2: w = 1/2, N(0.9999) ≈ 69.
        assert_eq!(required_iterations(0.9999, 0.5, 3, 100_000), 69);
        // All inliers: one sample suffices; none: N is infinite, capped at the maximum.
        assert_eq!(required_iterations(0.99, 1.0, 3, 100), 1);
        assert_eq!(required_iterations(0.99, 0.0, 3, 100), 100);
    }

    #[test]
    fn same_seed_replays_exactly() {
        let mk = || IntegerEstimator {
            data: data_with_inlier_ratio(30, 70),
            lo_calls: 0,
        };
        let (mut a, mut b) = (mk(), mk());
        let ra = ransac(&mut a, &RansacOptions::default());
        let rb = ransac(&mut b, &RansacOptions::default());
        assert_eq!(ra.iterations, rb.iterations);
        assert_eq!(ra.models_scored, rb.models_scored);
    }

    #[test]
    fn sprt_rejects_bad_models_early_and_stops_no_sooner_than_plain_ransac() {
        let mk = || IntegerEstimator {
            data: data_with_inlier_ratio(20, 80),
            lo_calls: 0,
        };
        let plain_run = ransac(&mut mk(), &plain());
        let mut est = mk();
        let r = ransac(&mut est, &RansacOptions::default());
        assert_eq!(r.model, Some(7));
        assert_eq!(r.score.inliers, 20);
        // Almost every model is an outlier value (1 consistent point of 100):
        // SPRT rejects those before the end of the data.
        assert!(
            r.models_rejected_early * 10 >= r.models_scored * 7,
            "{} of {} rejected early",
            r.models_rejected_early,
            r.models_scored
        );
        // Good samples may be rejected (probability 1/A each), so the
        // modified stopping rule asks for at least as many samples.
        assert!(r.iterations >= plain_run.iterations);
        // ... but not wildly more: 1/A is small once ε is known.
        assert!(r.iterations <= 2 * plain_run.iterations + 5);
    }

    #[test]
    fn prosac_exploits_a_good_ranking_and_survives_a_bad_one() {
        // 15% inliers. Good ranking: the inliers first; bad: the inliers last.
        let mut good: Vec<i64> = std::iter::repeat_n(7, 30).collect();
        good.extend((0..170).map(|i| 1000 + i));
        let mut bad = good.clone();
        bad.reverse();
        // T_N = 2000: with one-point samples each of the 200 points leads
        // 10 samples, then sampling is uniform, well within max_iterations.
        let opts = RansacOptions {
            sampling: Sampling::Progressive {
                growth_samples: 2000,
            },
            ..plain()
        };
        let uniform = ransac(
            &mut IntegerEstimator {
                data: good.clone(),
                lo_calls: 0,
            },
            &plain(),
        );
        let ranked = ransac(
            &mut IntegerEstimator {
                data: good,
                lo_calls: 0,
            },
            &opts,
        );
        assert_eq!(ranked.model, Some(7));
        // The first sample is the top point, an inlier; the prefix n* = 30 is
        // all inliers, so PROSAC's maximality is met at once.
        assert!(
            ranked.iterations * 5 <= uniform.iterations,
            "PROSAC {} against uniform {}",
            ranked.iterations,
            uniform.iterations
        );
        let reversed = ransac(
            &mut IntegerEstimator {
                data: bad,
                lo_calls: 0,
            },
            &opts,
        );
        assert_eq!(reversed.model, Some(7));
        assert_eq!(reversed.score.inliers, 30);
    }
}
