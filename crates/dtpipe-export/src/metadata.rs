//! The policy's `metadata_props`: the shared contract's [`PolicyMeta`] as ONNX string entries
//! (`schemas/policy-onnx.md`).

use dtpipe_core::{PolicyMeta, RunConfig};
use tract_onnx::pb::StringStringEntryProto;

use crate::checkpoint::Checkpoint;

/// The metadata of a policy exported from `config` and `ckpt` at `opset`, sorted by key.
pub fn metadata(config: &RunConfig, ckpt: &Checkpoint, opset: i64) -> Vec<(String, String)> {
    PolicyMeta::from_run(config, ckpt.step, opset).to_props()
}

pub fn to_proto(props: &[(String, String)]) -> Vec<StringStringEntryProto> {
    props
        .iter()
        .map(|(key, value)| StringStringEntryProto {
            key: key.clone(),
            value: value.clone(),
        })
        .collect()
}
