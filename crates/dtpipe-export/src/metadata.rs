//! The policy's `metadata_props`: everything a runtime or an evaluator needs besides the graph,
//! as strings (numbers in decimal, structures as JSON). Documented in `schemas/policy-onnx.md`.

use anyhow::{Result, ensure};
use serde_json::json;
use tract_onnx::pb::StringStringEntryProto;

use crate::run::{Checkpoint, RunConfig};

pub const POLICY_FORMAT: &str = "dtpipe-policy";
pub const POLICY_FORMAT_VERSION: u32 = 1;

/// Every key starts with this.
pub const PREFIX: &str = "dtpipe.";

/// The metadata of a policy exported from `config` and `ckpt` at `opset`, sorted by key.
pub fn metadata(
    config: &RunConfig,
    ckpt: &Checkpoint,
    opset: i64,
) -> Result<Vec<(String, String)>> {
    let m = &config.model;
    ensure!(
        config.target_returns.len() == 101,
        "config.json: target_returns has {} entries, expected p0..p100 (101)",
        config.target_returns.len()
    );
    let schedule = json!({
        "steps": config.train.steps,
        "batch": config.train.batch,
        "seed": config.train.seed,
        "lr": config.train.lr,
        "warmup_steps": config.train.warmup_steps,
        "schedule": config.train.schedule,
        "checkpoint_step": ckpt.step,
    });
    let mut props: Vec<(&str, String)> = vec![
        ("format", POLICY_FORMAT.to_owned()),
        ("format_version", POLICY_FORMAT_VERSION.to_string()),
        ("dtpipe_version", env!("CARGO_PKG_VERSION").to_owned()),
        ("trained_with", config.dtpipe_version.clone()),
        ("method", config.method.clone()),
        ("obs_keys", serde_json::to_string(&config.data.obs_keys)?),
        ("obs_dim", m.obs_dim.to_string()),
        ("action_dim", m.action_dim.to_string()),
        ("context", m.context.to_string()),
        ("head", config.head()?.name().to_owned()),
        ("modes", m.modes.to_string()),
        ("log_std_min", m.log_std_min.to_string()),
        ("log_std_max", m.log_std_max.to_string()),
        ("use_prev_action", m.use_prev_action.to_string()),
        ("use_rtg", m.use_rtg.to_string()),
        (
            "target_returns",
            serde_json::to_string(&config.target_returns)?,
        ),
        ("reward", serde_json::to_string(&config.data.reward)?),
        ("env_args", serde_json::to_string(&config.data.env_args)?),
        ("schedule", serde_json::to_string(&schedule)?),
        ("manifest_sha256", config.data.manifest_sha256.clone()),
        ("opset", opset.to_string()),
    ];
    props.sort_by(|a, b| a.0.cmp(b.0));
    Ok(props
        .into_iter()
        .map(|(k, v)| (format!("{PREFIX}{k}"), v))
        .collect())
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
