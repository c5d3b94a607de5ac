//! dtpipe's ONNX export: a training run directory (`config.json` + a safetensors checkpoint) →
//! a self-describing ONNX policy (`schemas/policy-onnx.md`), built in Rust from tract-onnx's
//! protobuf types.
//!
//! The graph computes the trainer's eval-mode forward pass (normalization included, so it takes
//! raw observations, previous actions and returns-to-go) for symbolic `batch` and `seq ≤ K`, and
//! outputs the head's parameters at every position and, as its act outputs, at each window's
//! last valid position only (the last block's second, single-query pass). Its metadata carries what a runtime needs:
//! obs keys and dims, K, head, the token rule (`prev_action`), the training returns'
//! percentiles, reward spec, `env_args`.
//!
//! This crate does not link libtorch and does not run the graph (that is `dtpipe-runtime`'s
//! job), except behind the `verify` feature: [`verify`] runs the exported graph in tract against
//! the trainer's tch model, the one comparison `dtpipe export-onnx` and the parity tests share.

pub mod checkpoint;
pub mod graph;
pub mod metadata;
pub mod onnx;
#[cfg(feature = "verify")]
pub mod verify;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use dtpipe_core::{RunConfig, checkpoint_path};
use prost::Message;
use tract_onnx::pb;

pub use checkpoint::Checkpoint;
pub use graph::OPSETS;

/// The opset written unless told otherwise.
pub const DEFAULT_OPSET: i64 = 17;

#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub opset: i64,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            opset: DEFAULT_OPSET,
        }
    }
}

/// An exported policy and where it came from.
#[derive(Debug, Clone)]
pub struct Export {
    pub model: pb::ModelProto,
    pub config: RunConfig,
    pub checkpoint: PathBuf,
}

impl Export {
    /// The serialized `.onnx` file.
    pub fn to_bytes(&self) -> Vec<u8> {
        self.model.encode_to_vec()
    }
}

/// Exports the run in `run` with its checkpoint `checkpoint` (`best`, `last` or a path).
pub fn export_run(run: &Path, checkpoint: &str, opts: &ExportOptions) -> Result<Export> {
    let config = RunConfig::load(run)?;
    let path = checkpoint_path(run, checkpoint);
    if !path.exists() && matches!(checkpoint, "best" | "last") {
        anyhow::bail!(
            "{}: the run has no `{checkpoint}` checkpoint (try --checkpoint {})",
            path.display(),
            if checkpoint == "best" { "last" } else { "best" }
        );
    }
    let ckpt = Checkpoint::load(&path)?;
    let model = build_model(&config, &ckpt, opts)
        .with_context(|| format!("cannot export {}", path.display()))?;
    Ok(Export {
        model,
        config,
        checkpoint: path,
    })
}

/// The whole ONNX model: graph, opset import, IR version, producer and metadata.
pub fn build_model(
    config: &RunConfig,
    ckpt: &Checkpoint,
    opts: &ExportOptions,
) -> Result<pb::ModelProto> {
    let graph = graph::build_graph(config, ckpt, opts.opset)?;
    let props = metadata::metadata(config, ckpt, opts.opset);
    Ok(pb::ModelProto {
        ir_version: graph::ir_version(opts.opset),
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: opts.opset,
        }],
        producer_name: "dtpipe".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        domain: String::new(),
        model_version: 1,
        doc_string: format!(
            "dtpipe {} policy trained with method {}",
            config.model.head.name(),
            config.method.name()
        ),
        graph: Some(graph),
        metadata_props: metadata::to_proto(&props),
        ..Default::default()
    })
}
