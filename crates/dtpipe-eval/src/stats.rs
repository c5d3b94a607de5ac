//! The success rate's confidence interval.

/// z for a two-sided 95% interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval for `successes` out of `n` trials at normal quantile `z`
/// (`[0, 1]` when `n` is 0). Unlike the normal approximation it stays inside [0, 1] and is
/// not degenerate at 0 or n successes, which matters for 50-episode evaluations of policies
/// near 0% or 100%.
pub fn wilson_interval(successes: usize, n: usize, z: f64) -> [f64; 2] {
    assert!(successes <= n, "{successes} successes out of {n}");
    if n == 0 {
        return [0.0, 1.0];
    }
    let n = n as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn matches_textbook_values() {
        // 81 of 100: statsmodels' `proportion_confint(81, 100, method="wilson")` is
        // (0.7222, 0.8749).
        let [lo, hi] = wilson_interval(81, 100, Z95);
        assert!(
            (lo - 0.722_2).abs() < 1e-3 && (hi - 0.874_9).abs() < 1e-3,
            "{lo} {hi}"
        );
        // 0 of 50: the lower end is 0 and the upper end is z²/(n+z²).
        let [lo, hi] = wilson_interval(0, 50, Z95);
        assert_eq!(lo, 0.0);
        assert!((hi - Z95 * Z95 / (50.0 + Z95 * Z95)).abs() < 1e-12, "{hi}");
        // n successes mirror 0 successes.
        let [lo, hi] = wilson_interval(50, 50, Z95);
        assert!((lo - (1.0 - Z95 * Z95 / (50.0 + Z95 * Z95))).abs() < 1e-12 && hi == 1.0);
        assert_eq!(wilson_interval(0, 0, Z95), [0.0, 1.0]);
    }

    proptest! {
        #[test]
        fn contains_the_estimate_and_narrows_with_n(k in 0usize..200, extra in 0usize..200) {
            let n = k + extra;
            prop_assume!(n > 0);
            let [lo, hi] = wilson_interval(k, n, Z95);
            let p = k as f64 / n as f64;
            prop_assert!((0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi));
            prop_assert!(lo <= p + 1e-12 && p <= hi + 1e-12);
            // Four times the trials at the same rate: a narrower interval.
            let [lo4, hi4] = wilson_interval(4 * k, 4 * n, Z95);
            prop_assert!(hi4 - lo4 < hi - lo);
        }
    }
}
