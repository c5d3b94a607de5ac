//! Loading a policy into an optimized tract plan and running its raw forward pass.

use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use tract_onnx::pb;
use tract_onnx::prelude::*;

use crate::meta::PolicyMeta;

/// The graph's inputs for a batch of windows, row-major: `obs` `[batch, seq, S]`, `prev_action`
/// `[batch, seq, A]`, `rtg` `[batch, seq]`, `pad_mask` `[batch, seq]` (true = padded; padding
/// on the right).
#[derive(Debug, Clone, PartialEq)]
pub struct ForwardInput {
    pub batch: usize,
    pub seq: usize,
    pub obs: Vec<f32>,
    pub prev_action: Vec<f32>,
    pub rtg: Vec<f32>,
    pub pad_mask: Vec<bool>,
}

/// One named output tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// The head's parameters at every position, in the graph's output order.
#[derive(Debug, Clone, PartialEq)]
pub struct Outputs(pub Vec<Output>);

impl Outputs {
    pub fn get(&self, name: &str) -> Result<&Output> {
        self.0
            .iter()
            .find(|o| o.name == name)
            .with_context(|| format!("the policy has no output `{name}`"))
    }
}

type Plan = Arc<TypedRunnableModel>;

/// A loaded policy: its metadata and an optimized tract plan with symbolic batch and seq.
pub struct Policy {
    meta: PolicyMeta,
    plan: Plan,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy").field("meta", &self.meta).finish()
    }
}

impl Policy {
    /// Reads `path` (an ONNX file from `dtpipe export-onnx`), checks its metadata and contract
    /// and builds the plan.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("{}", path.display()))
    }

    /// The same from the file's bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let onnx = tract_onnx::onnx();
        let proto: pb::ModelProto = onnx
            .proto_model_for_read(&mut &bytes[..])
            .map_err(|e| anyhow::anyhow!("not an ONNX model: {e}"))?;
        let meta = PolicyMeta::from_proto(&proto)?;
        let model = onnx
            .model_for_proto_model(&proto)
            .map_err(|e| anyhow::anyhow!("tract cannot load the graph: {e:?}"))?;
        let plan = model
            .into_optimized()
            .and_then(|m| m.into_runnable())
            .map_err(|e| anyhow::anyhow!("tract cannot optimize the graph: {e:?}"))?;
        Ok(Self { meta, plan })
    }

    pub fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    /// Runs the graph on a batch of windows.
    pub fn forward(&self, input: &ForwardInput) -> Result<Outputs> {
        let (b, l) = (input.batch, input.seq);
        let (s, a) = (self.meta.obs_dim, self.meta.action_dim);
        ensure!(b > 0 && l > 0, "empty batch ({b} × {l})");
        ensure!(
            l <= self.meta.context,
            "{l} tokens per window, the policy's context is K = {}",
            self.meta.context
        );
        ensure!(
            input.obs.len() == b * l * s
                && input.prev_action.len() == b * l * a
                && input.rtg.len() == b * l
                && input.pad_mask.len() == b * l,
            "inputs do not match batch {b} × seq {l} (obs {}, prev_action {}, rtg {}, pad_mask {})",
            input.obs.len(),
            input.prev_action.len(),
            input.rtg.len(),
            input.pad_mask.len()
        );
        let tensors: TVec<TValue> = tvec![
            Tensor::from_shape(&[b, l, s], &input.obs)?.into(),
            Tensor::from_shape(&[b, l, a], &input.prev_action)?.into(),
            Tensor::from_shape(&[b, l, 1], &input.rtg)?.into(),
            Tensor::from_shape(&[b, l], &input.pad_mask)?.into(),
        ];
        let result = self
            .plan
            .run(tensors)
            .map_err(|e| anyhow::anyhow!("tract failed to run the policy: {e:?}"))?;
        let names = self.meta.head.outputs();
        if result.len() != names.len() {
            bail!(
                "the plan returned {} outputs, expected {}",
                result.len(),
                names.len()
            );
        }
        let outputs = names
            .iter()
            .zip(result.iter())
            .map(|(name, t)| {
                let data = t
                    .try_as_plain_ram()
                    .and_then(|v| v.as_slice::<f32>().map(<[f32]>::to_vec))
                    .map_err(|e| anyhow::anyhow!("output `{name}`: {e}"))?;
                Ok(Output {
                    name: (*name).to_owned(),
                    shape: t.shape().to_vec(),
                    data,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Outputs(outputs))
    }
}
