//! Target returns on the command line: one (`p95`, `p80`, `350`) or a sweep (`p20:p100:9`).

use std::fmt;

use anyhow::{Result, bail, ensure};
use dtpipe_runtime::{PolicyMeta, TargetReturn};

/// One target return as the user wrote it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TargetSpec {
    /// A percentile (0..=100) of the training episodes' returns.
    Percentile(u8),
    /// A fixed return.
    Value(f32),
}

impl TargetSpec {
    /// `p<NN>` (0..=100) or a finite number.
    pub fn parse(text: &str) -> Result<Self> {
        let text = text.trim();
        if let Some(p) = text.strip_prefix('p').or_else(|| text.strip_prefix('P')) {
            let p: u8 = p.parse().map_err(|_| {
                anyhow::anyhow!("target `{text}`: a percentile is p0 … p100, e.g. p95")
            })?;
            ensure!(p <= 100, "target `{text}`: a percentile is p0 … p100");
            return Ok(TargetSpec::Percentile(p));
        }
        let v: f32 = text.parse().map_err(|_| {
            anyhow::anyhow!("target `{text}` is neither a percentile (p95) nor a number")
        })?;
        ensure!(v.is_finite(), "target `{text}` is not finite");
        Ok(TargetSpec::Value(v))
    }

    pub fn to_runtime(self) -> TargetReturn {
        match self {
            TargetSpec::Percentile(p) => TargetReturn::Percentile(p),
            TargetSpec::Value(v) => TargetReturn::Fixed(v),
        }
    }

    /// The return this target means for `meta`'s policy.
    pub fn resolve(self, meta: &PolicyMeta) -> Result<f32> {
        Ok(self.to_runtime().resolve(meta)?)
    }
}

impl fmt::Display for TargetSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TargetSpec::Percentile(p) => write!(f, "p{p}"),
            TargetSpec::Value(v) => write!(f, "{v}"),
        }
    }
}

/// `FROM:TO:N`: N evenly spaced targets from FROM to TO, both percentiles (`p20:p100:9` → p20,
/// p30, …, p100; rounded to whole percentiles) or both values (`0:500:6`).
pub fn parse_sweep(text: &str) -> Result<Vec<TargetSpec>> {
    let parts: Vec<&str> = text.split(':').collect();
    ensure!(
        parts.len() == 3,
        "sweep `{text}` is not FROM:TO:N (e.g. p20:p100:9)"
    );
    let from = TargetSpec::parse(parts[0])?;
    let to = TargetSpec::parse(parts[1])?;
    let n: usize = parts[2]
        .trim()
        .parse()
        .map_err(|_| anyhow::anyhow!("sweep `{text}`: N = `{}` is not a count", parts[2]))?;
    ensure!(n >= 2, "sweep `{text}`: N must be at least 2");
    let spaced = |a: f64, b: f64| (0..n).map(move |i| a + (b - a) * i as f64 / (n - 1) as f64);
    let targets: Vec<TargetSpec> = match (from, to) {
        (TargetSpec::Percentile(a), TargetSpec::Percentile(b)) => {
            let mut ps: Vec<u8> = spaced(f64::from(a), f64::from(b))
                .map(|p| p.round() as u8)
                .collect();
            ps.dedup();
            ps.into_iter().map(TargetSpec::Percentile).collect()
        }
        (TargetSpec::Value(a), TargetSpec::Value(b)) => spaced(f64::from(a), f64::from(b))
            .map(|v| TargetSpec::Value(v as f32))
            .collect(),
        _ => bail!("sweep `{text}`: FROM and TO must both be percentiles or both be values"),
    };
    Ok(targets)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_parse_and_print_back() {
        assert_eq!(
            TargetSpec::parse("p95").unwrap(),
            TargetSpec::Percentile(95)
        );
        assert_eq!(TargetSpec::parse("p0").unwrap(), TargetSpec::Percentile(0));
        assert_eq!(
            TargetSpec::parse("412.5").unwrap(),
            TargetSpec::Value(412.5)
        );
        assert_eq!(TargetSpec::parse("p95").unwrap().to_string(), "p95");
        for bad in ["p101", "p-3", "pp", "abc", "", "inf", "NaN"] {
            assert!(TargetSpec::parse(bad).is_err(), "{bad} parsed");
        }
    }

    #[test]
    fn sweeps_are_evenly_spaced_and_inclusive() {
        let ps = parse_sweep("p20:p100:9").unwrap();
        let want: Vec<TargetSpec> = (2..=10).map(|i| TargetSpec::Percentile(i * 10)).collect();
        assert_eq!(ps, want);
        let vs = parse_sweep("0:500:6").unwrap();
        assert_eq!(vs.first(), Some(&TargetSpec::Value(0.0)));
        assert_eq!(vs.last(), Some(&TargetSpec::Value(500.0)));
        assert_eq!(vs.len(), 6);
        // Rounding to whole percentiles never repeats a target.
        assert_eq!(parse_sweep("p90:p92:10").unwrap().len(), 3);
        for bad in ["p20:p100", "p20:300:4", "p20:p100:1", "p20:p100:x"] {
            assert!(parse_sweep(bad).is_err(), "{bad} parsed");
        }
    }
}
