//! The policy's metadata and the graph contract checked at load. The metadata's keys, types and
//! format version are the shared contract's ([`PolicyMeta`] in `dtpipe_core::policy`, the type
//! `dtpipe export-onnx` writes); this module checks the graph's inputs and outputs against it:
//! names, element types and fixed dims.

use dtpipe_core::policy::ElementType;
pub use dtpipe_core::policy::{INPUTS, POLICY_FORMAT, POLICY_FORMAT_VERSION};
pub use dtpipe_core::{HeadKind, ObsKey, PolicyMeta};
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataType;
use tract_onnx::pb::tensor_shape_proto::dimension::Value as DimValue;

use crate::error::{Result, RuntimeError, fail, require};

/// Reads the metadata of a decoded model and checks its graph against it; an ONNX file not
/// written by `dtpipe export-onnx` (or by an older one) is refused here.
pub fn read_meta(model: &pb::ModelProto) -> Result<PolicyMeta> {
    let meta = PolicyMeta::from_props(
        model
            .metadata_props
            .iter()
            .map(|e| (e.key.as_str(), e.value.as_str())),
    )?;
    check_graph(&meta, model)?;
    Ok(meta)
}

/// The graph's inputs and outputs against the contract: names, element types and fixed dims.
fn check_graph(meta: &PolicyMeta, model: &pb::ModelProto) -> Result<()> {
    let graph = model
        .graph
        .as_ref()
        .ok_or_else(|| RuntimeError::Graph("the ONNX model has no graph".into()))?;
    let names: Vec<&str> = graph.input.iter().map(|i| i.name.as_str()).collect();
    require!(
        names == INPUTS,
        Graph,
        "graph inputs are {names:?}, the policy contract says {INPUTS:?}"
    );
    for (info, input) in graph.input.iter().zip(meta.inputs()) {
        let dt = match input.element {
            ElementType::Float => DataType::Float,
            ElementType::Bool => DataType::Bool,
        };
        check_value(info, dt, &with_batch_seq(&input.dims))?;
    }
    let outputs: Vec<&str> = graph.output.iter().map(|o| o.name.as_str()).collect();
    // Per position `[batch, seq, …]`, then (format 3 on) at the last position `[batch, …]`.
    let expected: Vec<(&str, Vec<Option<usize>>)> = meta
        .outputs()
        .into_iter()
        .map(|(n, dims)| (n, leading(2, &dims)))
        .chain(
            meta.last_outputs()
                .into_iter()
                .map(|(n, dims)| (n, leading(1, &dims))),
        )
        .collect();
    let expected_names: Vec<&str> = expected.iter().map(|(n, _)| *n).collect();
    require!(
        outputs == expected_names,
        Graph,
        "graph outputs are {outputs:?}, a {} head's in format {} are {expected_names:?}",
        meta.head.name(),
        meta.format_version
    );
    for (info, (_, dims)) in graph.output.iter().zip(&expected) {
        check_value(info, DataType::Float, dims)?;
    }
    Ok(())
}

/// `[batch, seq, dims...]` with batch and seq symbolic.
fn with_batch_seq(dims: &[usize]) -> Vec<Option<usize>> {
    leading(2, dims)
}

/// `symbolic` leading dims (batch, then seq), then `dims`.
fn leading(symbolic: usize, dims: &[usize]) -> Vec<Option<usize>> {
    std::iter::repeat_n(None, symbolic)
        .chain(dims.iter().map(|&n| Some(n)))
        .collect()
}

/// `dims`: `None` for a symbolic (or any) dim, `Some(n)` for one that must be `n`.
fn check_value(info: &pb::ValueInfoProto, dt: DataType, dims: &[Option<usize>]) -> Result<()> {
    let Some(pb::type_proto::Value::TensorType(t)) =
        info.r#type.as_ref().and_then(|t| t.value.as_ref())
    else {
        fail!(Graph, "graph value `{}` is not a tensor", info.name);
    };
    require!(
        t.elem_type == dt as i32,
        Graph,
        "graph value `{}` has element type {}, the contract says {}",
        info.name,
        DataType::try_from(t.elem_type)
            .map(|d| d.as_str_name())
            .unwrap_or("?"),
        dt.as_str_name()
    );
    let shape = t
        .shape
        .as_ref()
        .ok_or_else(|| RuntimeError::Graph(format!("graph value `{}` has no shape", info.name)))?;
    require!(
        shape.dim.len() == dims.len(),
        Graph,
        "graph value `{}` has rank {}, the contract says {}",
        info.name,
        shape.dim.len(),
        dims.len()
    );
    for (i, (got, want)) in shape.dim.iter().zip(dims).enumerate() {
        if let Some(n) = want {
            let ok = matches!(got.value, Some(DimValue::DimValue(v)) if v == *n as i64);
            require!(
                ok,
                Graph,
                "graph value `{}` dim {i} is {:?}, the metadata implies {n}",
                info.name,
                got.value
            );
        }
    }
    Ok(())
}
