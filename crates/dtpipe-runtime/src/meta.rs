//! The policy's metadata (`dtpipe.*` metadata props, `schemas/policy-onnx.md`) and the graph
//! contract checked at load: input and output names, types and fixed dims.

use std::collections::HashMap;

use anyhow::{Context, Result, bail, ensure};
use serde::{Deserialize, Serialize};
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataType;
use tract_onnx::pb::tensor_shape_proto::dimension::Value as DimValue;

pub const POLICY_FORMAT: &str = "dtpipe-policy";
/// The metadata format versions this runtime reads.
pub const POLICY_FORMAT_VERSION: u32 = 1;
pub const INPUTS: [&str; 4] = ["obs", "prev_action", "rtg", "pad_mask"];

/// The policy's output distribution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeadKind {
    /// `means`, `log_stds` `[batch, seq, M, A]`, `logits` `[batch, seq, M]`.
    Gmm,
    /// `mean`, `log_std` `[batch, seq, A]`.
    Gaussian,
    /// `action` `[batch, seq, A]`, already in (−1, 1).
    Deterministic,
}

impl HeadKind {
    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name {
            "gmm" => HeadKind::Gmm,
            "gaussian" => HeadKind::Gaussian,
            "deterministic" => HeadKind::Deterministic,
            other => bail!("unknown head `{other}`"),
        })
    }

    pub fn outputs(self) -> &'static [&'static str] {
        match self {
            HeadKind::Gmm => &["means", "log_stds", "logits"],
            HeadKind::Gaussian => &["mean", "log_std"],
            HeadKind::Deterministic => &["action"],
        }
    }
}

/// One observation key and where it sits in the obs vector.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsKey {
    pub name: String,
    pub dim: usize,
    pub offset: usize,
}

/// What the policy's metadata says about it.
#[derive(Debug, Clone)]
pub struct PolicyMeta {
    pub format_version: u32,
    /// The dtpipe that exported it, and the one that trained it.
    pub dtpipe_version: String,
    pub trained_with: String,
    pub method: String,
    pub obs_keys: Vec<ObsKey>,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// K: the most tokens the policy looks at.
    pub context: usize,
    pub head: HeadKind,
    pub modes: usize,
    /// Whether the network reads the return-to-go (false for behaviour cloning, whose RTG
    /// inputs are zeroed inside the graph: any target gives the same actions).
    pub use_rtg: bool,
    /// p0, p1, …, p100 of the training episodes' returns.
    pub target_returns: Vec<f32>,
    pub reward: serde_json::Value,
    /// Each source's robomimic `env_args`, by source tag.
    pub env_args: serde_json::Value,
    pub schedule: serde_json::Value,
    pub manifest_sha256: String,
    pub opset: i64,
    /// Every `dtpipe.*` prop as written (key without the prefix).
    pub raw: HashMap<String, String>,
}

fn get<'a>(props: &'a HashMap<String, String>, key: &str) -> Result<&'a str> {
    props
        .get(key)
        .map(String::as_str)
        .with_context(|| format!("metadata `dtpipe.{key}` is missing"))
}

fn parse<T: std::str::FromStr>(props: &HashMap<String, String>, key: &str) -> Result<T>
where
    T::Err: std::fmt::Display,
{
    let text = get(props, key)?;
    text.parse()
        .map_err(|e| anyhow::anyhow!("metadata `dtpipe.{key}` = `{text}`: {e}"))
}

fn json<T: serde::de::DeserializeOwned>(props: &HashMap<String, String>, key: &str) -> Result<T> {
    serde_json::from_str(get(props, key)?)
        .with_context(|| format!("metadata `dtpipe.{key}` is not the expected JSON"))
}

impl PolicyMeta {
    /// Reads the metadata of a decoded model; an ONNX file not written by `dtpipe export-onnx`
    /// is refused here.
    pub fn from_proto(model: &pb::ModelProto) -> Result<Self> {
        let props: HashMap<String, String> = model
            .metadata_props
            .iter()
            .filter_map(|e| {
                e.key
                    .strip_prefix("dtpipe.")
                    .map(|k| (k.to_owned(), e.value.clone()))
            })
            .collect();
        match props.get("format") {
            None => bail!(
                "not a dtpipe policy: the ONNX file has no `dtpipe.format` metadata (export one \
                 with `dtpipe export-onnx`)"
            ),
            Some(f) if f != POLICY_FORMAT => {
                bail!("not a dtpipe policy: `dtpipe.format` is `{f}`, expected `{POLICY_FORMAT}`")
            }
            Some(_) => {}
        }
        let format_version: u32 = parse(&props, "format_version")?;
        ensure!(
            format_version == POLICY_FORMAT_VERSION,
            "policy format version {format_version} is not supported (this runtime reads \
             {POLICY_FORMAT_VERSION})"
        );
        let meta = Self {
            format_version,
            dtpipe_version: get(&props, "dtpipe_version")?.to_owned(),
            trained_with: get(&props, "trained_with")?.to_owned(),
            method: get(&props, "method")?.to_owned(),
            obs_keys: json(&props, "obs_keys")?,
            obs_dim: parse(&props, "obs_dim")?,
            action_dim: parse(&props, "action_dim")?,
            context: parse(&props, "context")?,
            head: HeadKind::parse(get(&props, "head")?)?,
            modes: parse(&props, "modes")?,
            use_rtg: parse(&props, "use_rtg")?,
            target_returns: json(&props, "target_returns")?,
            reward: json(&props, "reward")?,
            env_args: json(&props, "env_args")?,
            schedule: json(&props, "schedule")?,
            manifest_sha256: get(&props, "manifest_sha256")?.to_owned(),
            opset: parse(&props, "opset")?,
            raw: props,
        };
        ensure!(
            meta.target_returns.len() == 101,
            "metadata `dtpipe.target_returns` has {} entries, expected p0..p100",
            meta.target_returns.len()
        );
        ensure!(meta.context > 0, "metadata `dtpipe.context` is 0");
        let key_dims: usize = meta.obs_keys.iter().map(|k| k.dim).sum();
        ensure!(
            key_dims == meta.obs_dim,
            "metadata obs keys add up to {key_dims} dims, `dtpipe.obs_dim` says {}",
            meta.obs_dim
        );
        meta.check_graph(model)?;
        Ok(meta)
    }

    /// Names the obs dim `i` as `key[j]`.
    pub fn obs_dim_name(&self, i: usize) -> String {
        self.obs_keys
            .iter()
            .find(|k| i >= k.offset && i < k.offset + k.dim)
            .map(|k| format!("{}[{}]", k.name, i - k.offset))
            .unwrap_or_else(|| format!("obs[{i}]"))
    }

    /// The graph's inputs and outputs against the contract: names, element types and fixed dims.
    fn check_graph(&self, model: &pb::ModelProto) -> Result<()> {
        let graph = model
            .graph
            .as_ref()
            .context("the ONNX model has no graph")?;
        let names: Vec<&str> = graph.input.iter().map(|i| i.name.as_str()).collect();
        ensure!(
            names == INPUTS,
            "graph inputs are {names:?}, the policy contract says {INPUTS:?}"
        );
        let (s, a, m) = (self.obs_dim, self.action_dim, self.modes);
        let expect_in: [(DataType, Vec<Option<usize>>); 4] = [
            (DataType::Float, vec![None, None, Some(s)]),
            (DataType::Float, vec![None, None, Some(a)]),
            (DataType::Float, vec![None, None, Some(1)]),
            (DataType::Bool, vec![None, None]),
        ];
        for (info, (dt, dims)) in graph.input.iter().zip(expect_in) {
            check_value(info, dt, &dims)?;
        }
        let outputs: Vec<&str> = graph.output.iter().map(|o| o.name.as_str()).collect();
        ensure!(
            outputs == self.head.outputs(),
            "graph outputs are {outputs:?}, a {:?} head's are {:?}",
            self.head,
            self.head.outputs()
        );
        let expect_out: Vec<Vec<Option<usize>>> = match self.head {
            HeadKind::Gmm => vec![
                vec![None, None, Some(m), Some(a)],
                vec![None, None, Some(m), Some(a)],
                vec![None, None, Some(m)],
            ],
            HeadKind::Gaussian => vec![vec![None, None, Some(a)]; 2],
            HeadKind::Deterministic => vec![vec![None, None, Some(a)]],
        };
        for (info, dims) in graph.output.iter().zip(expect_out) {
            check_value(info, DataType::Float, &dims)?;
        }
        Ok(())
    }
}

/// `dims`: `None` for a symbolic (or any) dim, `Some(n)` for one that must be `n`.
fn check_value(info: &pb::ValueInfoProto, dt: DataType, dims: &[Option<usize>]) -> Result<()> {
    let Some(pb::type_proto::Value::TensorType(t)) =
        info.r#type.as_ref().and_then(|t| t.value.as_ref())
    else {
        bail!("graph value `{}` is not a tensor", info.name);
    };
    ensure!(
        t.elem_type == dt as i32,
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
        .with_context(|| format!("graph value `{}` has no shape", info.name))?;
    ensure!(
        shape.dim.len() == dims.len(),
        "graph value `{}` has rank {}, the contract says {}",
        info.name,
        shape.dim.len(),
        dims.len()
    );
    for (i, (got, want)) in shape.dim.iter().zip(dims).enumerate() {
        if let Some(n) = want {
            let ok = matches!(got.value, Some(DimValue::DimValue(v)) if v == *n as i64);
            ensure!(
                ok,
                "graph value `{}` dim {i} is {:?}, the metadata implies {n}",
                info.name,
                got.value
            );
        }
    }
    Ok(())
}
