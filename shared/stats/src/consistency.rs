//! How far one flight's time-averaged NEES may stray from 1 when the filter
//! is honest.
//!
//! Bar-Shalom's ANEES bounds (`N n ANEES ~ χ²(N n)`) are for `N`
//! independent Monte Carlo runs. The NEES along one flight is not a set of
//! independent samples: the estimate's error at one tick is most of its
//! error at the next, for as long as the filter remembers (seconds on
//! lodestar's routes). Its time average then has the spread of `n / τ`
//! independent samples, `τ` the integrated autocorrelation time of the NEES
//! sequence, so a 60 s flight at 10 Hz is worth some 25 samples, not 600,
//! and its ANEES has a correspondingly wide interval (docs/accuracy.md,
//! "What one flight's ANEES can say").

/// The window of [`integrated_autocorrelation_time`]: the sum stops at the
/// first lag `M` with `M ≥ SOKAL_WINDOW τ(M)` (Sokal's choice of 5 keeps the
/// truncation bias below `e⁻⁵` for an exponential autocorrelation).
pub const SOKAL_WINDOW: f64 = 5.0;

/// The integrated autocorrelation time `τ = 1 + 2 Σ_{L=1}^{M} ρ(L)` of a
/// series, in samples, with Sokal's automatic window `M` ([`SOKAL_WINDOW`];
/// A. Sokal, "Monte Carlo methods in statistical mechanics", 1997, sec. 3):
/// how many consecutive samples carry one independent sample's worth. At
/// least 1; NaN when the series has fewer than 2 samples, a non-finite
/// sample or no spread.
///
/// Estimated from a series only some tens of `τ` long, it is low by 10-35%
/// (the window cuts the tail), which the bounds' coverage test measures.
pub fn integrated_autocorrelation_time(x: &[f64]) -> f64 {
    let n = x.len();
    if n < 2 || !x.iter().all(|v| v.is_finite()) {
        return f64::NAN;
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    let c0 = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
    if c0 <= 0.0 {
        return f64::NAN;
    }
    let mut tau = 1.0;
    for lag in 1..n / 2 {
        let c = x[lag..]
            .iter()
            .zip(x)
            .map(|(a, b)| (a - mean) * (b - mean))
            .sum::<f64>()
            / n as f64;
        tau += 2.0 * c / c0;
        if lag as f64 >= SOKAL_WINDOW * tau {
            break;
        }
    }
    tau.max(1.0)
}

/// 95% two-sided bounds of the time average of a `dof`-dimensional NEES,
/// normalised by `dof`, over `samples` samples whose integrated
/// autocorrelation time is `tau`: `dof n_eff ANEES ~ χ²(dof n_eff)`, with
/// `n_eff = samples / tau` (Satterthwaite's approximation of a correlated
/// sum by a chi-square of as many degrees of freedom as it has independent
/// ones). `tau = 1` gives Bar-Shalom's bounds for independent runs. NaN
/// bounds when there is nothing to bound.
pub fn nees_mean_bounds95(samples: usize, tau: f64, dof: usize) -> (f64, f64) {
    let n = samples as f64 / tau.max(1.0) * dof as f64;
    if n.is_nan() || n <= 0.0 {
        return (f64::NAN, f64::NAN);
    }
    (
        crate::chi2_quantile(0.025, n) / n,
        crate::chi2_quantile(0.975, n) / n,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A seeded Gaussian source (xorshift64* and Box-Muller), so that the
    /// tests need no dependency and give the same figures every run.
    struct Normal(u64);

    impl Normal {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let r = self.0.wrapping_mul(0x2545_f491_4f6c_dd1d);
            ((r >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }

        fn sample(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
        }

        /// A unit-variance AR(1) series `x_k = φ x_{k-1} + √(1-φ²) e_k`.
        fn ar1(&mut self, n: usize, phi: f64) -> Vec<f64> {
            let mut x = self.sample();
            (0..n)
                .map(|_| {
                    x = phi * x + (1.0 - phi * phi).sqrt() * self.sample();
                    x
                })
                .collect()
        }

        /// A 3-dof NEES normalised by its dof, each component AR(1) with `phi`: its
        /// autocorrelation is `φ^(2L)`, so `τ = (1 + φ²) / (1 - φ²)`.
        fn nees(&mut self, n: usize, phi: f64) -> Vec<f64> {
            let axes: Vec<Vec<f64>> = (0..3).map(|_| self.ar1(n, phi)).collect();
            (0..n)
                .map(|k| axes.iter().map(|a| a[k] * a[k]).sum::<f64>() / 3.0)
                .collect()
        }
    }

    #[test]
    fn autocorrelation_time_of_known_series() {
        let mut g = Normal(0x9e37_79b9_7f4a_7c15);
        // Independent samples: τ = 1.
        let white: Vec<f64> = (0..20_000).map(|_| g.sample()).collect();
        let t = integrated_autocorrelation_time(&white);
        assert!((1.0..1.15).contains(&t), "{t}");
        // AR(1), φ = 0.9: τ = (1 + φ) / (1 - φ) = 19. Over 200,000 samples
        // the estimate's own spread is a few percent; the window's bias on
        // an exponential autocorrelation is e⁻⁵.
        let t = integrated_autocorrelation_time(&g.ar1(200_000, 0.9));
        assert!((t / 19.0 - 1.0).abs() < 0.1, "{t}");
        assert!(integrated_autocorrelation_time(&[1.0; 10]).is_nan());
        assert!(integrated_autocorrelation_time(&[1.0, f64::NAN, 2.0]).is_nan());
    }

    #[test]
    fn independent_bounds_are_bar_shalom_s() {
        // χ²(600) quantiles 533.0 and 670.8 over 600 (200 runs, 3 dof).
        let (lo, hi) = nees_mean_bounds95(200, 1.0, 3);
        assert!(
            (lo - 0.8884).abs() < 2e-3 && (hi - 1.1180).abs() < 2e-3,
            "{lo} {hi}"
        );
        assert!(nees_mean_bounds95(0, 1.0, 3).0.is_nan());
    }

    /// What a user relies on: an honest filter's flight falls inside its
    /// bounds 95% of the time. The NEES here is as correlated as a 60 s
    /// lockstep flight's (τ 19.5 ticks against the 23 measured on seed
    /// 8675309) and as long (600 ticks), `τ` estimated from each series
    /// itself. A short series underestimates `τ`, so the coverage is a few
    /// points under 95% (89-93% in a study of 300 series per case); below
    /// 85% or above 99% the bounds would mislead.
    #[test]
    fn bounds_cover_an_honest_flight_at_their_level() {
        let mut g = Normal(0x2545_f491_4f6c_dd1d);
        for (phi, n) in [(0.0, 600), (0.95, 600), (0.95, 2000)] {
            let runs = 300;
            let covered = (0..runs)
                .filter(|_| {
                    let nees = g.nees(n, phi);
                    let tau = integrated_autocorrelation_time(&nees);
                    let mean = nees.iter().sum::<f64>() / n as f64;
                    let (lo, hi) = nees_mean_bounds95(n, tau, 3);
                    lo <= mean && mean <= hi
                })
                .count();
            let coverage = covered as f64 / runs as f64;
            assert!(
                (0.85..=0.99).contains(&coverage),
                "φ {phi}, n {n}: {coverage}"
            );
        }
    }
}
