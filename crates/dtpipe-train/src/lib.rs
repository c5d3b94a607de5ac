//! dtpipe's trainer: the Decision Transformer of the seed and its baselines, on tch (libtorch).
//!
//! It reads a dataset directory written by `dtpipe preprocess` (window shards + manifest),
//! trains a model whose input normalization is part of its weights, and leaves a self-describing
//! run directory: `config.json`, safetensors checkpoints with the optimizer state (so `--resume`
//! continues bit for bit), `metrics.jsonl` and a loss plot. See [`run`] for the layout.
//!
//! This is the only crate that links libtorch. It does not read HDF5, run simulators or export
//! ONNX graphs; the runtime that deploys a trained policy does not depend on it.

pub mod average;
pub mod data;
pub mod model;
pub mod optim;
pub mod plot;
pub mod random;
pub mod run;
pub mod trainer;

/// The plain config types live in the shared contract crate; re-exported for the trainer's users.
pub use dtpipe_core::config::{
    self as config, HeadKind, Method, ModelConfig, Normalization, Preset, Schedule, TrainConfig,
};
pub use model::{DecisionTransformer, HeadOutput};
pub use run::RunConfig;
pub use trainer::{
    ModelOverrides, TrainOptions, TrainReport, build_model, device_name, load_run_model, train,
};
