//! `manifest.json`: what a dataset directory holds, readable without dtpipe.
//! Its JSON Schema is `schemas/manifest.schema.json`.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
pub use dtpipe_core::ObsKey;
use dtpipe_core::{FeatureStats, PrevActionRule, RewardSpec};
use serde::{Deserialize, Serialize};

pub const MANIFEST_FILE: &str = "manifest.json";
pub const FORMAT: &str = "dtpipe-dataset";
/// 2: `prev_action` (the token rule of the windows) and the split's held-out episode list.
pub const FORMAT_VERSION: u32 = 2;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub dtpipe_version: String,
    pub inputs: Vec<InputInfo>,
    pub obs_keys: Vec<ObsKey>,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// obs ‖ previous action ‖ rtg.
    pub token_dim: usize,
    pub token_layout: Vec<String>,
    /// When a token's previous action is zero (in the windows, and at inference).
    pub prev_action: PrevActionRule,
    pub reward: RewardSpec,
    pub split: Split,
    pub counts: Counts,
    pub counts_per_source: BTreeMap<String, Counts>,
    /// Over the steps of the training split.
    pub stats: Stats,
    /// Per-episode returns (RTG at t = 0) over the training split.
    pub returns: Returns,
    pub seed: u64,
    pub shard_rows: usize,
    pub steps: StepsTable,
    pub windows: Vec<WindowsTable>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputInfo {
    /// The `source` tag of this input's rows.
    pub tag: String,
    /// The file's name as given (not its full path).
    pub file: String,
    pub sha256: String,
    pub bytes: u64,
    /// The file's `env_args`, parsed from its JSON string; not interpreted by preprocess.
    pub env_args: serde_json::Value,
    pub demos_in_file: usize,
    /// The demos used (all, or those in `filter_key`).
    pub demos_used: usize,
    pub filter_key: Option<String>,
    pub masks: Vec<String>,
}

/// How the held-out episodes were chosen, source by source.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SplitRule {
    /// Every source's demos carry robomimic's `valid` mask: its episodes are held out.
    Mask,
    /// No source's do: a seeded `valid_fraction` of each source's episodes.
    Fraction,
    /// Some sources carry the mask (theirs are held out), the others are drawn.
    MaskAndFraction,
}

/// One episode: its source tag and demo name.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct EpisodeRef {
    pub source: String,
    pub episode: String,
}

/// The train/valid split, decided once at preprocess: statistics and return percentiles are over
/// the training episodes, and the trainer holds out exactly `held_out`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Split {
    pub rule: SplitRule,
    /// The rule in words, naming the sources under each part.
    pub description: String,
    /// The fraction drawn from the sources without the mask (what `--valid-fraction` asked
    /// for); `None` when every source had the mask.
    pub valid_fraction: Option<f64>,
    pub train_episodes: usize,
    pub valid_episodes: usize,
    /// Sorted by (source, episode).
    pub held_out: Vec<EpisodeRef>,
}

#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    pub episodes: usize,
    pub steps: usize,
    pub successful_episodes: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub obs: FeatureStats,
    pub action: FeatureStats,
    pub rtg: FeatureStats,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReturnDistribution {
    pub episodes: usize,
    /// p0, p1, ..., p100 (linear interpolation); empty when there are no episodes.
    pub percentiles: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Returns {
    pub overall: ReturnDistribution,
    pub per_source: BTreeMap<String, ReturnDistribution>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// Relative to the dataset directory.
    pub path: String,
    pub rows: u64,
    pub bytes: u64,
    pub sha256: String,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepsTable {
    pub partitioning: Vec<String>,
    pub rows: u64,
    pub shards: Vec<Shard>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WindowsTable {
    pub k: usize,
    pub rows: u64,
    pub shards: Vec<Shard>,
}

impl Manifest {
    /// Reads `<dir>/manifest.json` and checks its format version (before the rest, so that an
    /// older dataset is told to rerun preprocess rather than shown a missing field).
    pub fn load(dir: &Path) -> Result<Self> {
        #[derive(Deserialize)]
        struct Header {
            format: String,
            format_version: u32,
        }
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let header: Header = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a dtpipe manifest", path.display()))?;
        if header.format != FORMAT || header.format_version != FORMAT_VERSION {
            bail!(
                "{}: format {} v{} is not {FORMAT} v{FORMAT_VERSION}; rerun `dtpipe preprocess` \
                 with this dtpipe to rebuild the dataset",
                path.display(),
                header.format,
                header.format_version
            );
        }
        serde_json::from_str(&text)
            .with_context(|| format!("{} is not a dtpipe manifest", path.display()))
    }

    /// The held-out episodes as a set.
    pub fn held_out(&self) -> std::collections::BTreeSet<EpisodeRef> {
        self.split.held_out.iter().cloned().collect()
    }

    pub fn windows(&self, k: usize) -> Option<&WindowsTable> {
        self.windows.iter().find(|w| w.k == k)
    }

    /// The training returns' percentile `q` (0..=100), e.g. 95 for the default target return.
    pub fn return_percentile(&self, q: usize) -> Option<f32> {
        self.returns.overall.percentiles.get(q).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_older_manifest_is_refused_with_what_to_rerun() {
        let dir = tempfile::tempdir().unwrap();
        let old = r#"{"format": "dtpipe-dataset", "format_version": 1, "split": {"rule": "x"}}"#;
        std::fs::write(dir.path().join(MANIFEST_FILE), old).unwrap();
        let e = format!("{:#}", Manifest::load(dir.path()).unwrap_err());
        assert!(
            e.contains("v1 is not dtpipe-dataset v2") && e.contains("rerun `dtpipe preprocess`"),
            "{e}"
        );
        std::fs::write(dir.path().join(MANIFEST_FILE), "{}").unwrap();
        let e = format!("{:#}", Manifest::load(dir.path()).unwrap_err());
        assert!(e.contains("is not a dtpipe manifest"), "{e}");
    }
}
