//! The run directory: what a training run leaves behind, readable without dtpipe.
//!
//! ```text
//! <run>/config.json                    RunConfig: rebuilds the model; names the data it came from
//! <run>/checkpoints/last.safetensors   weights + AdamW moments + trainer state, every N steps
//! <run>/checkpoints/best.safetensors   the same, at the best validation loss so far
//! <run>/metrics.jsonl                  one JSON object per logged step
//! <run>/loss.png                       training and validation loss
//! ```
//!
//! Every file is written under a temporary name and renamed, so a crash leaves the previous
//! version, never half of a new one.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use dtpipe_core::RewardSpec;
use dtpipe_dataset::manifest::ObsKey;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor, nn};

use crate::config::{Method, ModelConfig, Normalization, TrainConfig};
use crate::optim::AdamW;

pub const RUN_FORMAT: &str = "dtpipe-run";
pub const RUN_FORMAT_VERSION: u32 = 1;
pub const CONFIG_FILE: &str = "config.json";
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const PLOT_FILE: &str = "loss.png";
pub const CHECKPOINT_DIR: &str = "checkpoints";
/// Prefix of the model's weights inside a checkpoint (the optimizer's are `adamw.*`).
pub const MODEL_PREFIX: &str = "model.";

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
    pub train_windows: u64,
    pub valid_windows: u64,
    pub train_episodes: usize,
    pub valid_episodes: usize,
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

impl RunConfig {
    pub fn load(run: &Path) -> Result<Self> {
        let path = run.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let config: RunConfig = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a dtpipe run config", path.display()))?;
        if config.format != RUN_FORMAT || config.format_version != RUN_FORMAT_VERSION {
            bail!(
                "{}: format {} v{} is not {RUN_FORMAT} v{RUN_FORMAT_VERSION}",
                path.display(),
                config.format,
                config.format_version
            );
        }
        Ok(config)
    }

    pub fn save(&self, run: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)?;
        write_atomic(&run.join(CONFIG_FILE), text.as_bytes())
    }
}

/// `path`'s temporary sibling, hidden and tagged with the process id.
pub fn partial_path(path: &Path) -> PathBuf {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    path.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = partial_path(path);
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot rename to {}", path.display()))
}

/// Trainer progress saved with the weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainerState {
    /// Optimizer updates done.
    pub step: u64,
    pub best_val_loss: f64,
}

pub fn checkpoint_path(run: &Path, which: &str) -> PathBuf {
    run.join(CHECKPOINT_DIR)
        .join(format!("{which}.safetensors"))
}

/// The model's variables in name order.
pub fn model_tensors(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

/// Writes weights, optimizer state and trainer state to `path` atomically.
pub fn save_checkpoint(
    path: &Path,
    vs: &nn::VarStore,
    optimizer: &AdamW,
    state: TrainerState,
) -> Result<()> {
    let mut named: Vec<(String, Tensor)> = model_tensors(vs)
        .into_iter()
        .map(|(n, t)| (format!("{MODEL_PREFIX}{n}"), t.to_device(tch::Device::Cpu)))
        .collect();
    named.extend(
        optimizer
            .state()
            .into_iter()
            .map(|(n, t)| (n, t.to_device(tch::Device::Cpu))),
    );
    named.push((
        "trainer.step".into(),
        Tensor::from_slice(&[state.step as i64]),
    ));
    named.push((
        "trainer.best_val_loss".into(),
        Tensor::from_slice(&[state.best_val_loss]),
    ));
    let tmp = partial_path(path);
    Tensor::write_safetensors(&named, &tmp)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot rename to {}", path.display()))
}

/// Reads a checkpoint's tensors by name.
pub fn read_checkpoint(path: &Path) -> Result<HashMap<String, Tensor>> {
    let tensors = Tensor::read_safetensors(path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    Ok(tensors.into_iter().collect())
}

/// Copies a checkpoint's `model.*` tensors into `vs`; every variable must be there, same shape.
pub fn load_model_weights(
    vs: &mut nn::VarStore,
    tensors: &HashMap<String, Tensor>,
    path: &Path,
) -> Result<()> {
    tch::no_grad(|| -> Result<()> {
        for (name, mut var) in model_tensors(vs) {
            let key = format!("{MODEL_PREFIX}{name}");
            let saved = tensors
                .get(&key)
                .with_context(|| format!("{}: no tensor `{key}`", path.display()))?;
            if saved.size() != var.size() {
                bail!(
                    "{}: `{key}` is {:?}, the model's is {:?} (config and checkpoint disagree)",
                    path.display(),
                    saved.size(),
                    var.size()
                );
            }
            var.copy_(saved);
        }
        Ok(())
    })
}

pub fn load_trainer_state(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<TrainerState> {
    let get = |key: &str| {
        tensors
            .get(key)
            .with_context(|| format!("{}: no `{key}` (not a training checkpoint)", path.display()))
    };
    Ok(TrainerState {
        step: u64::try_from(get("trainer.step")?.int64_value(&[0]))?,
        best_val_loss: get("trainer.best_val_loss")?
            .to_kind(Kind::Double)
            .double_value(&[0]),
    })
}

/// One line of `metrics.jsonl`.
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
}

pub fn read_metrics(run: &Path) -> Result<Vec<MetricsRow>> {
    let path = run.join(METRICS_FILE);
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{}: line {} is not a metrics row", path.display(), i + 1))
        })
        .collect()
}

/// Appends rows to `metrics.jsonl`, flushing each so a crash loses at most one.
pub struct MetricsLog {
    file: std::io::BufWriter<std::fs::File>,
}

impl MetricsLog {
    /// Opens the log for a run at `step`: rows after `step` (from a run that went past its last
    /// checkpoint) are dropped, since the resumed run writes them again.
    pub fn open(run: &Path, step: u64) -> Result<Self> {
        let path = run.join(METRICS_FILE);
        let kept: Vec<MetricsRow> = read_metrics(run)?
            .into_iter()
            .filter(|r| r.step <= step)
            .collect();
        let mut text = String::new();
        for row in &kept {
            text.push_str(&serde_json::to_string(row)?);
            text.push('\n');
        }
        write_atomic(&path, text.as_bytes())?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        Ok(Self {
            file: std::io::BufWriter::new(file),
        })
    }

    pub fn append(&mut self, row: &MetricsRow) -> Result<()> {
        serde_json::to_writer(&mut self.file, row)?;
        self.file.write_all(b"\n")?;
        self.file.flush()?;
        Ok(())
    }
}
