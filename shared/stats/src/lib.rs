//! Chi-square distribution functions.
//!
//! lodestar needs chi-square quantiles in two places: the 95% gates of the
//! paper's section 5 (2 and 3 degrees of freedom) and the ANEES consistency
//! bounds of the Monte Carlo runs (hundreds of degrees of freedom). Both come
//! from one routine: the regularized lower incomplete gamma function `P(a, x)`
//! (series for `x < a + 1`, Lentz continued fraction otherwise, as in
//! Numerical Recipes ch. 6.2), inverted by safeguarded bisection. That is
//! accurate to 1e-10 relative over the range we use and has no dependencies.
//! [`consistency`] turns them into the bounds of one flight's ANEES, whose
//! samples are correlated in time.
#![deny(missing_docs)]

pub mod consistency;
pub use consistency::{integrated_autocorrelation_time, nees_mean_bounds95};

/// Natural log of the gamma function for `x > 0` (Lanczos, g = 7, n = 9).
pub fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection formula.
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + G + 0.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Regularized lower incomplete gamma function `P(a, x)` for `a > 0`, `x >= 0`.
pub fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let ln_prefactor = a * x.ln() - x - ln_gamma(a);
    if x < a + 1.0 {
        // Series: P = e^-x x^a / Gamma(a+1) * sum x^n / ((a+1)...(a+n)).
        let mut term = 1.0 / a;
        let mut sum = term;
        let mut ap = a;
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum * ln_prefactor.exp()).min(1.0)
    } else {
        // Continued fraction for Q = 1 - P (modified Lentz).
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let delta = d * c;
            h *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        (1.0 - ln_prefactor.exp() * h).max(0.0)
    }
}

/// Chi-square cumulative distribution function with `dof` degrees of freedom.
pub fn chi2_cdf(x: f64, dof: f64) -> f64 {
    gamma_p(0.5 * dof, 0.5 * x)
}

/// Chi-square quantile: the `x` with `chi2_cdf(x, dof) = p`, for `0 < p < 1`.
///
/// Returns NaN for `p` outside `(0, 1)` or a non-positive `dof`.
pub fn chi2_quantile(p: f64, dof: f64) -> f64 {
    if !(p > 0.0 && p < 1.0 && dof > 0.0) {
        return f64::NAN;
    }
    if dof == 2.0 {
        // Exact: the 2-dof chi-square is an exponential with mean 2.
        return -2.0 * (1.0 - p).ln();
    }
    // Bracket, then bisect: the CDF is monotone, so this cannot fail.
    let mut lo = 0.0;
    let mut hi = dof.max(1.0);
    while chi2_cdf(hi, dof) < p {
        lo = hi;
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if chi2_cdf(mid, dof) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_published_tables() {
        // Values from standard chi-square tables (e.g. NIST/SEMATECH e-Handbook 1.3.6.7.4).
        let cases = [
            (0.95, 1.0, 3.841),
            (0.95, 2.0, 5.991),
            (0.95, 3.0, 7.815),
            (0.99, 3.0, 11.345),
            (0.975, 10.0, 20.483),
            (0.025, 10.0, 3.247),
            (0.975, 100.0, 129.561),
            (0.025, 100.0, 74.222),
        ];
        for (p, dof, expected) in cases {
            let q = chi2_quantile(p, dof);
            // The tables give three decimals: 5e-4 rounding, 1e-3 with margin.
            assert!(
                (q - expected).abs() < 1e-3,
                "chi2_quantile({p}, {dof}) = {q}, table says {expected}"
            );
        }
    }

    #[test]
    fn cdf_inverts_quantile_for_large_dof() {
        for dof in [3.0, 30.0, 600.0, 3000.0] {
            for p in [0.025, 0.5, 0.975] {
                let q = chi2_quantile(p, dof);
                // Bisection stops at 1e-12 relative in q: the CDF moves by
                // pdf(q) q 1e-12, under 2e-11 even at 3000 dof (pdf q is about
                // √(dof / 4π) = 15 there); 1e-9 leaves room for the CDF's own.
                assert!((chi2_cdf(q, dof) - p).abs() < 1e-9, "dof {dof} p {p}");
            }
        }
    }

    #[test]
    fn out_of_range_probability_is_nan() {
        assert!(chi2_quantile(1.0, 3.0).is_nan());
        assert!(chi2_quantile(0.0, 3.0).is_nan());
        assert!(chi2_quantile(0.5, 0.0).is_nan());
    }
}
