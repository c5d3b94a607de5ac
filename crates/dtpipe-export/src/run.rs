//! The parts of a run directory the export reads: `config.json` (the fields documented in
//! `schemas/run.md`, deserialized here with our own structs so that this crate does not depend on
//! the trainer and its libtorch) and a safetensors checkpoint's `model.*` tensors.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

pub const RUN_FORMAT: &str = "dtpipe-run";
pub const RUN_FORMAT_VERSION: u32 = 1;
/// Prefix of the network's tensors in a checkpoint.
pub const MODEL_PREFIX: &str = "model.";

/// `config.json`, the fields the export needs (unknown fields are ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct RunConfig {
    pub format: String,
    pub format_version: u32,
    pub dtpipe_version: String,
    pub method: String,
    pub model: ModelSpec,
    pub normalization: NormalizationSpec,
    pub train: TrainSpec,
    pub data: DataSpec,
    pub target_returns: Vec<f32>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ModelSpec {
    pub obs_dim: usize,
    pub action_dim: usize,
    pub token_dim: usize,
    pub context: usize,
    pub d_model: usize,
    pub d_ff: usize,
    pub layers: usize,
    pub heads: usize,
    /// `gmm`, `gaussian` or `deterministic`.
    pub head: String,
    pub modes: usize,
    pub log_std_min: f64,
    pub log_std_max: f64,
    pub use_prev_action: bool,
    pub use_rtg: bool,
}

#[derive(Debug, Clone, Deserialize)]
pub struct NormalizationSpec {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub input_mask: Vec<f32>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainSpec {
    pub steps: u64,
    pub batch: usize,
    pub seed: u64,
    pub lr: f64,
    pub warmup_steps: u64,
    pub schedule: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ObsKey {
    pub name: String,
    pub dim: usize,
    pub offset: usize,
}

#[derive(Debug, Clone, Deserialize)]
pub struct DataSpec {
    pub manifest_sha256: String,
    pub obs_keys: Vec<ObsKey>,
    /// The manifest's reward spec, carried through as is.
    pub reward: serde_json::Value,
    /// Each source's robomimic `env_args`, by source tag, in the dataset's input order (the
    /// first is the env an evaluation uses by default).
    pub env_args: serde_json::Map<String, serde_json::Value>,
}

/// The head kinds the export knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Head {
    Gmm,
    Gaussian,
    Deterministic,
}

impl Head {
    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name {
            "gmm" => Head::Gmm,
            "gaussian" => Head::Gaussian,
            "deterministic" => Head::Deterministic,
            other => bail!("unknown head `{other}` (expected gmm, gaussian or deterministic)"),
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Head::Gmm => "gmm",
            Head::Gaussian => "gaussian",
            Head::Deterministic => "deterministic",
        }
    }
}

impl RunConfig {
    pub fn load(run: &Path) -> Result<Self> {
        let path = run.join("config.json");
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
        config
            .validate()
            .with_context(|| format!("{}", path.display()))?;
        Ok(config)
    }

    pub fn head(&self) -> Result<Head> {
        Head::parse(&self.model.head)
    }

    fn validate(&self) -> Result<()> {
        let m = &self.model;
        ensure!(
            m.token_dim == m.obs_dim + m.action_dim + 1,
            "token_dim {} is not obs_dim {} + action_dim {} + 1",
            m.token_dim,
            m.obs_dim,
            m.action_dim
        );
        ensure!(
            m.context > 0 && m.d_model > 0 && m.layers > 0 && m.heads > 0,
            "context, d_model, layers and heads must all be positive"
        );
        ensure!(
            m.d_model.is_multiple_of(m.heads),
            "d_model {} is not divisible by heads {}",
            m.d_model,
            m.heads
        );
        let head = self.head()?;
        ensure!(
            head != Head::Gmm || m.modes > 0,
            "a GMM head needs at least one mode"
        );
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
        Ok(())
    }
}

/// `best`, `last` (the run's checkpoints) or a path to a safetensors file.
pub fn checkpoint_path(run: &Path, checkpoint: &str) -> PathBuf {
    match checkpoint {
        "best" | "last" => run
            .join("checkpoints")
            .join(format!("{checkpoint}.safetensors")),
        other => PathBuf::from(other),
    }
}

/// One f32 tensor: shape and row-major values.
#[derive(Debug, Clone)]
pub struct Weight {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A checkpoint's `model.*` tensors (prefix stripped) and the trainer's step, when present.
#[derive(Debug)]
pub struct Checkpoint {
    pub path: PathBuf,
    pub tensors: HashMap<String, Weight>,
    pub step: Option<u64>,
}

impl Checkpoint {
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path)
            .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        let st = SafeTensors::deserialize(&bytes)
            .with_context(|| format!("{} is not a safetensors file", path.display()))?;
        let mut tensors = HashMap::new();
        let mut step = None;
        for (name, view) in st.tensors() {
            if name == "trainer.step" && view.dtype() == Dtype::I64 && view.data().len() == 8 {
                let raw: [u8; 8] = view.data().try_into().expect("8 bytes");
                step = u64::try_from(i64::from_le_bytes(raw)).ok();
                continue;
            }
            let Some(short) = name.strip_prefix(MODEL_PREFIX) else {
                continue;
            };
            if view.dtype() != Dtype::F32 {
                bail!(
                    "{}: `{name}` is {:?}, expected F32",
                    path.display(),
                    view.dtype()
                );
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let shape = view.shape().to_vec();
            ensure!(
                shape.iter().product::<usize>() == data.len(),
                "{}: `{name}` has {} values for shape {shape:?}",
                path.display(),
                data.len()
            );
            tensors.insert(short.to_owned(), Weight { shape, data });
        }
        if tensors.is_empty() {
            bail!(
                "{}: no `{MODEL_PREFIX}*` tensors (not a dtpipe checkpoint)",
                path.display()
            );
        }
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
            step,
        })
    }

    /// The tensor `name` (without `model.`), which must have `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&Weight> {
        let w = self.tensors.get(name).with_context(|| {
            format!("{}: no tensor `{MODEL_PREFIX}{name}`", self.path.display())
        })?;
        if w.shape != shape {
            bail!(
                "{}: `{MODEL_PREFIX}{name}` is {:?}, the config says {shape:?} (config and \
                 checkpoint disagree)",
                self.path.display(),
                w.shape
            );
        }
        if let Some(bad) = w.data.iter().find(|v| !v.is_finite()) {
            bail!(
                "{}: `{MODEL_PREFIX}{name}` holds a non-finite value ({bad})",
                self.path.display()
            );
        }
        Ok(w)
    }
}
