//! The run directory's tch side: checkpoints (weights, AdamW moments, trainer state) and the
//! metrics log. The layout, the file names and `config.json` ([`RunConfig`]) are the shared
//! contract in `dtpipe_core::run`, which the export reads without libtorch.
//!
//! Every file is written under a temporary name and renamed, so a crash leaves the previous
//! version, never half of a new one.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, bail};
pub use dtpipe_core::run::{
    CHECKPOINT_DIR, CONFIG_FILE, DataInfo, ITERATE_PREFIX, METRICS_FILE, MODEL_PREFIX, MetricsRow,
    PLOT_FILE, RUN_FORMAT, RUN_FORMAT_VERSION, RunConfig, STEP_TENSOR, checkpoint_path,
    kept_checkpoint, read_metrics,
};
use dtpipe_core::{replace_atomically, write_atomic};
use tch::{Kind, Tensor, nn};

use crate::average::WeightAverage;
use crate::optim::AdamW;

/// Trainer progress saved with the weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainerState {
    /// Optimizer updates done.
    pub step: u64,
    pub best_val_loss: f64,
}

/// The model's variables in name order.
pub fn model_tensors(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

/// The variables with gradients (what the optimizer steps and the average follows), in name
/// order.
pub fn trainable_tensors(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    model_tensors(vs)
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .collect()
}

/// Writes weights, optimizer state and trainer state to `path` atomically. With a weight
/// average, the average is the policy (`model.*`) and the weights of `vs` the iterate
/// (`iterate.*`).
pub fn save_checkpoint(
    path: &Path,
    vs: &nn::VarStore,
    average: Option<&WeightAverage>,
    optimizer: &AdamW,
    state: TrainerState,
) -> Result<()> {
    let cpu = |t: &Tensor| t.to_device(tch::Device::Cpu);
    let mut named: Vec<(String, Tensor)> = Vec::new();
    for (n, t) in model_tensors(vs) {
        let policy = average.and_then(|a| a.get(&n)).unwrap_or(&t);
        named.push((format!("{MODEL_PREFIX}{n}"), cpu(policy)));
        if average.is_some() {
            named.push((format!("{ITERATE_PREFIX}{n}"), cpu(&t)));
        }
    }
    named.extend(
        optimizer
            .state()
            .into_iter()
            .map(|(n, t)| (n, t.to_device(tch::Device::Cpu))),
    );
    named.push((STEP_TENSOR.into(), Tensor::from_slice(&[state.step as i64])));
    named.push((
        "trainer.best_val_loss".into(),
        Tensor::from_slice(&[state.best_val_loss]),
    ));
    replace_atomically(path, |tmp| {
        Tensor::write_safetensors(&named, tmp)
            .with_context(|| format!("cannot write {}", tmp.display()))
    })
}

/// Reads a checkpoint's tensors by name.
pub fn read_checkpoint(path: &Path) -> Result<HashMap<String, Tensor>> {
    let tensors = Tensor::read_safetensors(path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    Ok(tensors.into_iter().collect())
}

/// Copies a checkpoint's `model.*` tensors (the policy) into `vs`; every variable must be
/// there, same shape.
pub fn load_model_weights(
    vs: &mut nn::VarStore,
    tensors: &HashMap<String, Tensor>,
    path: &Path,
) -> Result<()> {
    load_weights(vs, tensors, MODEL_PREFIX, path)
}

/// Copies a checkpoint's `prefix`-named tensors into `vs` (`model.` for the policy,
/// `iterate.` for the optimizer's weights of a run with an average).
pub fn load_weights(
    vs: &mut nn::VarStore,
    tensors: &HashMap<String, Tensor>,
    prefix: &str,
    path: &Path,
) -> Result<()> {
    tch::no_grad(|| -> Result<()> {
        for (name, mut var) in model_tensors(vs) {
            let key = format!("{prefix}{name}");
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
        step: u64::try_from(get(STEP_TENSOR)?.int64_value(&[0]))?,
        best_val_loss: get("trainer.best_val_loss")?
            .to_kind(Kind::Double)
            .double_value(&[0]),
    })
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
