//! RANSAC generic over an estimator (paper sec. 2; Fischler and Bolles 1981).
//!
//! The loop draws minimal samples, lets the estimator turn each into zero or
//! more models, scores every model (MSAC: the truncated quadratic cost, which
//! ranks models of equal inlier count by how well they fit), runs a local
//! optimisation on each new best model (LO-RANSAC, Chum et al. 2003) and stops
//! after `N(p) = log(1 - p) / log(1 - w^s)` samples, re-computed as the best
//! inlier ratio `w` grows (the paper's formula with sample size `s = 3`).
//!
//! The estimator owns the data and the threshold; this module never looks at
//! them, which is why it can be tested with a model that is a plain integer.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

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
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            confidence: 0.9999,
            min_iterations: 0,
            max_iterations: 10_000,
            seed: 0x10de_57a2,
            local_optimization: true,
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

/// Runs RANSAC over `estimator`.
pub fn ransac<E: Estimator>(estimator: &mut E, options: &RansacOptions) -> RansacResult<E::Model> {
    let n = estimator.num_data();
    let s = E::SAMPLE_SIZE;
    let mut result = RansacResult {
        model: None,
        score: Score::WORST,
        iterations: 0,
        degenerate_samples: 0,
        models_scored: 0,
    };
    if n < s || s == 0 {
        return result;
    }
    let mut rng = StdRng::seed_from_u64(options.seed);
    let mut sample = vec![0usize; s];
    let mut models = Vec::new();
    let mut required = options.max_iterations;

    while result.iterations < required.max(options.min_iterations)
        && result.iterations < options.max_iterations
    {
        result.iterations += 1;
        draw_sample(&mut rng, n, &mut sample);
        if estimator.is_degenerate(&sample) {
            result.degenerate_samples += 1;
            continue;
        }
        estimator.generate_models(&sample, &mut models);
        let mut improved = false;
        for model in &models {
            result.models_scored += 1;
            let score = estimator.score(model, &result.score);
            if score.is_better_than(&result.score) {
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
    }
    result
}

/// Fills `sample` with distinct indices below `n` (rejection sampling: `s` is tiny).
fn draw_sample(rng: &mut StdRng, n: usize, sample: &mut [usize]) {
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
        fn local_optimize(&mut self, model: &i64, _score: &Score) -> Option<i64> {
            self.lo_calls += 1;
            Some(*model)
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
        let r = ransac(&mut est, &RansacOptions::default());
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
            ransac(&mut est, &RansacOptions::default()).iterations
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
            ..Default::default()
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
}
