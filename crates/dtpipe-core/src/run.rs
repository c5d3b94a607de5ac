//! The run directory's contract: `config.json` ([`RunConfig`]) and the names of the files in a
//! run (`schemas/run.md`). The trainer writes these types; the export and `dtpipe inspect` read
//! the same ones. Checkpoint tensors themselves are the trainer's (tch) and the export's
//! (safetensors) business.
//!
//! ```text
//! <run>/config.json                    RunConfig: rebuilds the model; names the data it came from
//! <run>/checkpoints/last.safetensors   weights + AdamW moments + trainer state, every N steps
//!                                      (with --ema-decay: the averaged weights and the iterate)
//! <run>/checkpoints/best.safetensors   the same, at the best validation loss so far
//! <run>/checkpoints/step-N.safetensors the same, kept at every `keep_every` steps (if set)
//! <run>/metrics.jsonl                  one JSON object per logged step
//! <run>/loss.png                       training and validation loss
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::config::{HeadKind, Method, ModelConfig, Normalization, TrainConfig};
use crate::error::{ContractError, ensure};
use crate::reward::RewardSpec;
use crate::token::PrevActionRule;

pub const RUN_FORMAT: &str = "dtpipe-run";
/// 2: `data.prev_action` (the token rule) and the split read from the dataset's manifest.
pub const RUN_FORMAT_VERSION: u32 = 2;
pub const CONFIG_FILE: &str = "config.json";
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const PLOT_FILE: &str = "loss.png";
pub const CHECKPOINT_DIR: &str = "checkpoints";
/// Prefix of the policy's weights inside a checkpoint (the optimizer's are `adamw.*`): what
/// validation scores, what `best` is chosen by, what the export and `load_run_model` read. With
/// a weight average (`train.ema_decay` > 0) these are the average.
pub const MODEL_PREFIX: &str = "model.";
/// Prefix of the optimizer's own iterate inside a checkpoint of a run with a weight average
/// (absent otherwise, where it is `model.*`): what a resumed run continues from.
pub const ITERATE_PREFIX: &str = "iterate.";
/// The trainer's step counter inside a checkpoint (i64).
pub const STEP_TENSOR: &str = "trainer.step";

/// The name of the checkpoint kept at `step` (`--keep-every`), as `checkpoint_path` takes it.
pub fn kept_checkpoint(step: u64) -> String {
    format!("step-{step}")
}

/// One line of `metrics.jsonl`: the trainer writes it, `dtpipe experiment` reads it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsRow {
    pub step: u64,
    /// Mean training loss over the steps since the previous line.
    pub train_loss: f64,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub val_loss: Option<f64>,
    pub lr: f64,
    /// Mean gradient norm (before clipping) since the previous line.
    pub grad_norm: f64,
    pub samples_per_s: f64,
    /// Share of wall time spent waiting for the data loader since the previous line.
    pub data_wait: f64,
    /// The machine that measured `samples_per_s` ([`crate::machine::this_machine`]); absent
    /// from rows written before dtpipe recorded it.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub machine: Option<String>,
}

/// The rows of a run's `metrics.jsonl`, oldest first (none before the first is logged).
pub fn read_metrics(run: &Path) -> Result<Vec<MetricsRow>, ContractError> {
    let path = run.join(METRICS_FILE);
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(&path).map_err(|source| ContractError::Read {
        path: path.clone(),
        source,
    })?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str(l).map_err(|source| ContractError::Parse {
                path: path.clone(),
                what: "metrics file (one JSON row per line)",
                source,
            })
        })
        .collect()
}

/// One observation key and where it sits in the concatenated obs vector.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsKey {
    pub name: String,
    pub dim: usize,
    /// Where the key starts in the concatenated `obs` vector.
    pub offset: usize,
}

/// Where the training data came from, so a run can be traced and re-checked.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataInfo {
    /// The dataset directory as given.
    pub dir: String,
    /// sha256 of its `manifest.json`.
    pub manifest_sha256: String,
    pub obs_keys: Vec<ObsKey>,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub token_dim: usize,
    pub context: usize,
    /// The token rule the dataset's windows were built with; the runtime follows it.
    pub prev_action: PrevActionRule,
    pub train_windows: u64,
    pub valid_windows: u64,
    pub train_episodes: usize,
    pub valid_episodes: usize,
    /// The manifest's split rule, as it says it.
    pub split_rule: String,
    /// filtered-bc: the lowest episode return kept.
    pub filter_threshold: Option<f32>,
    pub reward: RewardSpec,
    /// Each source's robomimic `env_args`, by source tag, in the dataset's input order (the
    /// first is the env an evaluation uses by default).
    pub env_args: serde_json::Map<String, serde_json::Value>,
}

/// `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    pub format: String,
    pub format_version: u32,
    pub dtpipe_version: String,
    pub method: Method,
    pub model: ModelConfig,
    pub normalization: Normalization,
    pub train: TrainConfig,
    pub data: DataInfo,
    /// p0, p1, ..., p100 of the returns of the episodes trained on: evaluation's target RTG
    /// (p95 by default) comes from here.
    pub target_returns: Vec<f32>,
    pub device: String,
    pub threads: usize,
}

/// The format/version header every config starts with, read before the rest so that an older
/// run gets a message that says what to do rather than a missing-field error.
#[derive(Deserialize)]
struct Header {
    format: String,
    format_version: u32,
}

impl RunConfig {
    /// Reads and checks `<run>/config.json`.
    pub fn load(run: &Path) -> Result<Self, ContractError> {
        let path = run.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| ContractError::Read {
            path: path.clone(),
            source,
        })?;
        let parse = |source| ContractError::Parse {
            path: path.clone(),
            what: "dtpipe run config",
            source,
        };
        let header: Header = serde_json::from_str(&text).map_err(parse)?;
        if header.format != RUN_FORMAT || header.format_version != RUN_FORMAT_VERSION {
            return Err(ContractError::Format {
                path,
                found: format!("{} v{}", header.format, header.format_version),
                expected: format!("{RUN_FORMAT} v{RUN_FORMAT_VERSION}"),
                remedy: "retrain it with this dtpipe (`dtpipe train`)".into(),
            });
        }
        let config: RunConfig = serde_json::from_str(&text).map_err(parse)?;
        config.validate().map_err(|e| e.in_file(&path))?;
        Ok(config)
    }

    pub fn save(&self, run: &Path) -> Result<(), ContractError> {
        let path = run.join(CONFIG_FILE);
        let text = serde_json::to_string_pretty(self).expect("a run config serializes");
        write_atomic(&path, text.as_bytes()).map_err(|source| ContractError::Write { path, source })
    }

    pub fn head(&self) -> HeadKind {
        self.model.head
    }

    /// The model, its normalization and the data record agree with each other.
    pub fn validate(&self) -> Result<(), ContractError> {
        let m = &self.model;
        m.validate()?;
        let n = &self.normalization;
        ensure!(
            n.mean.len() == m.token_dim
                && n.std.len() == m.token_dim
                && n.input_mask.len() == m.token_dim,
            "normalization has {} dims, the model's tokens {}",
            n.mean.len(),
            m.token_dim
        );
        let obs_sum: usize = self.data.obs_keys.iter().map(|k| k.dim).sum();
        ensure!(
            obs_sum == m.obs_dim,
            "obs keys add up to {obs_sum} dims, the model's obs_dim is {}",
            m.obs_dim
        );
        ensure!(
            self.target_returns.len() == 101,
            "target_returns has {} entries, expected p0..p100 (101)",
            self.target_returns.len()
        );
        Ok(())
    }
}

/// `best`, `last`, `step-N` (the run's checkpoints) or a path to a safetensors file.
pub fn checkpoint_path(run: &Path, checkpoint: &str) -> PathBuf {
    let kept = checkpoint
        .strip_prefix("step-")
        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
    if matches!(checkpoint, "best" | "last") || kept {
        run.join(CHECKPOINT_DIR)
            .join(format!("{checkpoint}.safetensors"))
    } else {
        PathBuf::from(checkpoint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_older_run_config_is_refused_with_what_to_do() {
        let dir = tempfile::tempdir().unwrap();
        let old = r#"{"format": "dtpipe-run", "format_version": 1, "method": "dt"}"#;
        std::fs::write(dir.path().join(CONFIG_FILE), old).unwrap();
        let e = RunConfig::load(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("dtpipe-run v1 is not dtpipe-run v2") && e.contains("retrain"),
            "{e}"
        );
        let e = RunConfig::load(&dir.path().join("missing"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot read"), "{e}");
    }
}
