//! Bias with its interval, RMSE and ANEES with its chi-square bounds.

use nalgebra::Vector3;

/// Mean of run-level samples and its 95% interval (normal approximation:
/// the runs are independent and there are at least dozens of them).
pub fn mean_with_ci95(samples: &[Vector3<f64>]) -> (Vector3<f64>, [(f64, f64); 3]) {
    let n = samples.len() as f64;
    let mean = samples.iter().fold(Vector3::zeros(), |s, v| s + v) / n.max(1.0);
    let mut ci = [(f64::NAN, f64::NAN); 3];
    if samples.len() >= 2 {
        for (k, c) in ci.iter_mut().enumerate() {
            let var = samples
                .iter()
                .map(|v| (v[k] - mean[k]).powi(2))
                .sum::<f64>()
                / (n - 1.0);
            let half = 1.96 * (var / n).sqrt();
            *c = (mean[k] - half, mean[k] + half);
        }
    }
    (mean, ci)
}

/// 95% two-sided bounds of the ANEES over `runs` runs of a `dof`-dimensional
/// error, normalised by `dof` (Bar-Shalom, Li and Kirubarajan, sec. 5.4):
/// `N dof ANEES ~ χ²(N dof)`.
pub fn anees_bounds95(runs: usize, dof: usize) -> (f64, f64) {
    // Independent runs: one sample each.
    lodestar_stats::nees_mean_bounds95(runs, 1.0, dof)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn anees_bounds_for_200_runs() {
        let (lo, hi) = anees_bounds95(200, 3);
        // χ²(600) quantiles 533.0 and 670.8 over 600. The table's one decimal
        // is 1e-4 after dividing; 2e-3 is looser than needed, still 1% of the
        // interval's 0.23 width.
        assert!(
            (lo - 0.8884).abs() < 2e-3 && (hi - 1.1180).abs() < 2e-3,
            "{lo} {hi}"
        );
    }

    #[test]
    fn ci_of_constant_samples_is_tight() {
        let s = vec![Vector3::new(1.0, 2.0, 3.0); 10];
        let (m, ci) = mean_with_ci95(&s);
        assert_eq!(m, Vector3::new(1.0, 2.0, 3.0));
        // Zero spread: the interval is the mean itself, up to f64 rounding.
        assert!((ci[0].0 - 1.0).abs() < 1e-12 && (ci[0].1 - 1.0).abs() < 1e-12);
    }
}
