//! Per-feature summary statistics and percentiles, as recorded in manifests.

use serde::{Deserialize, Serialize};

/// Linear-interpolation percentile (numpy's default) of already **sorted** values; `q` in [0, 100].
pub fn percentile(sorted: &[f32], q: f64) -> f32 {
    assert!(!sorted.is_empty(), "percentile of no values");
    let pos = q.clamp(0.0, 100.0) / 100.0 * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let frac = pos - lo as f64;
    (f64::from(sorted[lo]) + (f64::from(sorted[hi]) - f64::from(sorted[lo])) * frac) as f32
}

/// Percentiles p0, p1, ..., p100 of `values` (any order). Empty input gives an empty vector.
pub fn percentiles_0_to_100(values: &[f32]) -> Vec<f32> {
    if values.is_empty() {
        return Vec::new();
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f32::total_cmp);
    (0..=100)
        .map(|q| percentile(&sorted, f64::from(q)))
        .collect()
}

/// Summary statistics of a vector feature, one entry per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub count: u64,
    pub mean: Vec<f64>,
    /// Population standard deviation.
    pub std: Vec<f64>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub q01: Vec<f32>,
    pub q50: Vec<f32>,
    pub q99: Vec<f32>,
}

impl FeatureStats {
    /// Statistics of row-major `[rows, dim]` data.
    pub fn from_rows(data: &[f32], dim: usize) -> Self {
        assert!(
            dim > 0 && data.len().is_multiple_of(dim),
            "data is not [rows, {dim}]"
        );
        let rows = data.len() / dim;
        let mut stats = Self {
            count: rows as u64,
            mean: Vec::with_capacity(dim),
            std: Vec::with_capacity(dim),
            min: Vec::with_capacity(dim),
            max: Vec::with_capacity(dim),
            q01: Vec::with_capacity(dim),
            q50: Vec::with_capacity(dim),
            q99: Vec::with_capacity(dim),
        };
        let mut column = Vec::with_capacity(rows);
        for d in 0..dim {
            column.clear();
            column.extend(data.iter().skip(d).step_by(dim).copied());
            let n = column.len().max(1) as f64;
            let mean = column.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
            let var = column
                .iter()
                .map(|&x| (f64::from(x) - mean).powi(2))
                .sum::<f64>()
                / n;
            stats.mean.push(mean);
            stats.std.push(var.sqrt());
            if column.is_empty() {
                for v in [
                    &mut stats.min,
                    &mut stats.max,
                    &mut stats.q01,
                    &mut stats.q50,
                    &mut stats.q99,
                ] {
                    v.push(0.0);
                }
                continue;
            }
            column.sort_by(f32::total_cmp);
            stats.min.push(column[0]);
            stats.max.push(column[column.len() - 1]);
            stats.q01.push(percentile(&column, 1.0));
            stats.q50.push(percentile(&column, 50.0));
            stats.q99.push(percentile(&column, 99.0));
        }
        stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate_like_numpy() {
        // numpy.percentile([1, 2, 3, 4], [0, 25, 50, 95, 100]) = [1, 1.75, 2.5, 3.85, 4]
        let p = percentiles_0_to_100(&[4.0, 1.0, 3.0, 2.0]);
        assert_eq!(p.len(), 101);
        assert_eq!(p[0], 1.0);
        assert!((p[25] - 1.75).abs() < 1e-6);
        assert!((p[50] - 2.5).abs() < 1e-6);
        assert!((p[95] - 3.85).abs() < 1e-6);
        assert_eq!(p[100], 4.0);
    }

    #[test]
    fn feature_stats_per_dimension() {
        let data = [1.0, 10.0, 3.0, 30.0];
        let s = FeatureStats::from_rows(&data, 2);
        assert_eq!(s.count, 2);
        assert_eq!(s.mean, vec![2.0, 20.0]);
        assert_eq!(s.std, vec![1.0, 10.0]);
        assert_eq!(s.min, vec![1.0, 10.0]);
        assert_eq!(s.max, vec![3.0, 30.0]);
        assert_eq!(s.q50, vec![2.0, 20.0]);
    }
}
