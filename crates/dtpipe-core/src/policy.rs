//! The exported policy's contract (`schemas/policy-onnx.md`): the graph's input names and the
//! `dtpipe.*` metadata properties, typed. `dtpipe export-onnx` writes [`PolicyMeta::to_props`],
//! the runtime reads [`PolicyMeta::from_props`]; neither spells a key or a format version itself.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::config::{HeadKind, Method, Schedule};
use crate::error::{ContractError, bail, ensure};
use crate::reward::RewardSpec;
use crate::run::{ObsKey, RunConfig};
use crate::token::PrevActionRule;

pub const POLICY_FORMAT: &str = "dtpipe-policy";
/// 2: `dtpipe.prev_action` (the token rule the runtime follows); the reward and schedule typed.
/// 3: the graph also has act outputs ([`HeadKind::last_outputs`]), the head at each window's
/// last valid position only.
pub const POLICY_FORMAT_VERSION: u32 = 3;
/// The oldest format version still read: a version 2 file runs the same, without act outputs.
pub const POLICY_FORMAT_OLDEST: u32 = 2;
/// Every metadata key starts with this.
pub const PROP_PREFIX: &str = "dtpipe.";
/// The graph's inputs, in order: `obs [batch, seq, S]`, `prev_action [batch, seq, A]`,
/// `rtg [batch, seq, 1]` (f32) and `pad_mask [batch, seq]` (bool, true = padding).
pub const INPUTS: [&str; 4] = ["obs", "prev_action", "rtg", "pad_mask"];

/// How the policy was trained, as its metadata records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySchedule {
    pub steps: u64,
    pub batch: usize,
    pub seed: u64,
    pub lr: f64,
    pub warmup_steps: u64,
    pub schedule: Schedule,
    /// The trainer's step at the exported checkpoint, when the checkpoint records it.
    pub checkpoint_step: Option<u64>,
    /// The weight average's decay when the policy is one (`--ema-decay`); absent: the
    /// optimizer's own weights.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ema_decay: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// What a policy's metadata says about it. Serialized (for the Python wheel's `metadata` dict)
/// with these field names; the ONNX file itself carries [`PolicyMeta::to_props`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PolicyMeta {
    pub format_version: u32,
    /// The dtpipe that exported it, and the one that trained it.
    pub dtpipe_version: String,
    pub trained_with: String,
    pub method: Method,
    pub obs_keys: Vec<ObsKey>,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// K: the most tokens the policy looks at.
    pub context: usize,
    pub head: HeadKind,
    pub modes: usize,
    pub log_std_min: f64,
    pub log_std_max: f64,
    pub use_prev_action: bool,
    /// Whether the network reads the return-to-go (false for behaviour cloning, whose RTG
    /// inputs are zeroed inside the graph: any target gives the same actions).
    pub use_rtg: bool,
    /// When a token's previous action is zero; the runtime builds its contexts by this rule.
    pub prev_action: PrevActionRule,
    /// p0, p1, …, p100 of the training episodes' returns.
    pub target_returns: Vec<f32>,
    pub reward: RewardSpec,
    /// Each source's robomimic `env_args`, by source tag, in the dataset's input order.
    pub env_args: serde_json::Map<String, serde_json::Value>,
    pub schedule: PolicySchedule,
    pub manifest_sha256: String,
    pub opset: i64,
}

impl PolicyMeta {
    /// The metadata of a policy exported from the run `config` at checkpoint step
    /// `checkpoint_step` with `opset`.
    pub fn from_run(config: &RunConfig, checkpoint_step: Option<u64>, opset: i64) -> Self {
        let (m, t) = (&config.model, &config.train);
        Self {
            format_version: POLICY_FORMAT_VERSION,
            dtpipe_version: env!("CARGO_PKG_VERSION").to_owned(),
            trained_with: config.dtpipe_version.clone(),
            method: config.method,
            obs_keys: config.data.obs_keys.clone(),
            obs_dim: m.obs_dim,
            action_dim: m.action_dim,
            context: m.context,
            head: m.head,
            modes: m.modes,
            log_std_min: m.log_std_min,
            log_std_max: m.log_std_max,
            use_prev_action: m.use_prev_action,
            use_rtg: m.use_rtg,
            prev_action: config.data.prev_action,
            target_returns: config.target_returns.clone(),
            reward: config.data.reward,
            env_args: config.data.env_args.clone(),
            schedule: PolicySchedule {
                steps: t.steps,
                batch: t.batch,
                seed: t.seed,
                lr: t.lr,
                warmup_steps: t.warmup_steps,
                schedule: t.schedule,
                checkpoint_step,
                ema_decay: t.ema_decay,
            },
            manifest_sha256: config.data.manifest_sha256.clone(),
            opset,
        }
    }

    /// The metadata properties, keys with [`PROP_PREFIX`], sorted by key: numbers in decimal,
    /// names as plain strings, structures as JSON.
    pub fn to_props(&self) -> Vec<(String, String)> {
        let mut props: Vec<(&str, String)> = vec![
            ("format", POLICY_FORMAT.to_owned()),
            ("format_version", self.format_version.to_string()),
            ("dtpipe_version", self.dtpipe_version.clone()),
            ("trained_with", self.trained_with.clone()),
            ("method", self.method.name().to_owned()),
            ("obs_keys", json(&self.obs_keys)),
            ("obs_dim", self.obs_dim.to_string()),
            ("action_dim", self.action_dim.to_string()),
            ("context", self.context.to_string()),
            ("head", self.head.name().to_owned()),
            ("modes", self.modes.to_string()),
            ("log_std_min", self.log_std_min.to_string()),
            ("log_std_max", self.log_std_max.to_string()),
            ("use_prev_action", self.use_prev_action.to_string()),
            ("use_rtg", self.use_rtg.to_string()),
            ("prev_action", self.prev_action.name().to_owned()),
            ("target_returns", json(&self.target_returns)),
            ("reward", json(&self.reward)),
            ("env_args", json(&self.env_args)),
            ("schedule", json(&self.schedule)),
            ("manifest_sha256", self.manifest_sha256.clone()),
            ("opset", self.opset.to_string()),
        ];
        props.sort_by(|a, b| a.0.cmp(b.0));
        props
            .into_iter()
            .map(|(k, v)| (format!("{PROP_PREFIX}{k}"), v))
            .collect()
    }

    /// Reads the metadata from an ONNX file's properties (other keys are ignored). A file not
    /// written by `dtpipe export-onnx`, or by an older one, is refused with what to do.
    pub fn from_props<'a>(
        props: impl IntoIterator<Item = (&'a str, &'a str)>,
    ) -> Result<Self, ContractError> {
        let props: HashMap<&str, &str> = props
            .into_iter()
            .filter_map(|(k, v)| k.strip_prefix(PROP_PREFIX).map(|k| (k, v)))
            .collect();
        let p = Props(&props);
        match props.get("format") {
            None => bail!(
                "not a dtpipe policy: the ONNX file has no `{PROP_PREFIX}format` metadata (export \
                 one with `dtpipe export-onnx`)"
            ),
            Some(&f) if f != POLICY_FORMAT => bail!(
                "not a dtpipe policy: `{PROP_PREFIX}format` is `{f}`, expected `{POLICY_FORMAT}`"
            ),
            Some(_) => {}
        }
        let format_version: u32 = p.parse("format_version")?;
        ensure!(
            (POLICY_FORMAT_OLDEST..=POLICY_FORMAT_VERSION).contains(&format_version),
            "policy format version {format_version} is not supported (this dtpipe reads \
             {POLICY_FORMAT_OLDEST} to {POLICY_FORMAT_VERSION}); export it again with `dtpipe \
             export-onnx` (a run trained before run format 2 must be retrained first: its windows \
             followed another token rule)"
        );
        let meta = Self {
            format_version,
            dtpipe_version: p.get("dtpipe_version")?.to_owned(),
            trained_with: p.get("trained_with")?.to_owned(),
            method: p.named("method", Method::parse)?,
            obs_keys: p.json("obs_keys")?,
            obs_dim: p.parse("obs_dim")?,
            action_dim: p.parse("action_dim")?,
            context: p.parse("context")?,
            head: p.named("head", HeadKind::parse)?,
            modes: p.parse("modes")?,
            log_std_min: p.parse("log_std_min")?,
            log_std_max: p.parse("log_std_max")?,
            use_prev_action: p.parse("use_prev_action")?,
            use_rtg: p.parse("use_rtg")?,
            prev_action: p.named("prev_action", PrevActionRule::parse)?,
            target_returns: p.json("target_returns")?,
            reward: p.json("reward")?,
            env_args: p.json("env_args")?,
            schedule: p.json("schedule")?,
            manifest_sha256: p.get("manifest_sha256")?.to_owned(),
            opset: p.parse("opset")?,
        };
        meta.validate()?;
        Ok(meta)
    }

    fn validate(&self) -> Result<(), ContractError> {
        ensure!(
            self.target_returns.len() == 101,
            "metadata `{PROP_PREFIX}target_returns` has {} entries, expected p0..p100",
            self.target_returns.len()
        );
        ensure!(self.context > 0, "metadata `{PROP_PREFIX}context` is 0");
        ensure!(
            self.head != HeadKind::Gmm || self.modes > 0,
            "metadata `{PROP_PREFIX}modes` is 0 for a GMM head"
        );
        let key_dims: usize = self.obs_keys.iter().map(|k| k.dim).sum();
        ensure!(
            key_dims == self.obs_dim,
            "metadata obs keys add up to {key_dims} dims, `{PROP_PREFIX}obs_dim` says {}",
            self.obs_dim
        );
        Ok(())
    }

    /// Names the obs dim `i` as `key[j]`.
    pub fn obs_dim_name(&self, i: usize) -> String {
        self.obs_keys
            .iter()
            .find(|k| i >= k.offset && i < k.offset + k.dim)
            .map(|k| format!("{}[{}]", k.name, i - k.offset))
            .unwrap_or_else(|| format!("obs[{i}]"))
    }

    /// The graph's per-position outputs: names and dims after `[batch, seq]`.
    pub fn outputs(&self) -> Vec<(&'static str, Vec<usize>)> {
        self.head.outputs(self.modes, self.action_dim)
    }

    /// Whether the graph has act outputs (format 3 on).
    pub fn has_last_outputs(&self) -> bool {
        self.format_version >= 3
    }

    /// The graph's act outputs after its per-position ones: names and dims after `[batch]`
    /// (none before format 3).
    pub fn last_outputs(&self) -> Vec<(&'static str, Vec<usize>)> {
        if self.has_last_outputs() {
            self.head.last_outputs(self.modes, self.action_dim)
        } else {
            Vec::new()
        }
    }

    /// The graph's inputs.
    pub fn inputs(&self) -> [GraphInput; 4] {
        graph_inputs(self.obs_dim, self.action_dim)
    }
}

/// A graph input's element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ElementType {
    Float,
    Bool,
}

/// One graph input: its name, its dims after `[batch, seq]`, its element type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GraphInput {
    pub name: &'static str,
    pub dims: Vec<usize>,
    pub element: ElementType,
}

/// The graph's inputs for S = `obs_dim` and A = `action_dim`, in [`INPUTS`] order.
pub fn graph_inputs(obs_dim: usize, action_dim: usize) -> [GraphInput; 4] {
    let float = |name, dims| GraphInput {
        name,
        dims,
        element: ElementType::Float,
    };
    [
        float(INPUTS[0], vec![obs_dim]),
        float(INPUTS[1], vec![action_dim]),
        float(INPUTS[2], vec![1]),
        GraphInput {
            name: INPUTS[3],
            dims: vec![],
            element: ElementType::Bool,
        },
    ]
}

fn json<T: Serialize + ?Sized>(value: &T) -> String {
    serde_json::to_string(value).expect("metadata serializes")
}

struct Props<'a>(&'a HashMap<&'a str, &'a str>);

impl Props<'_> {
    fn get(&self, key: &str) -> Result<&str, ContractError> {
        self.0
            .get(key)
            .copied()
            .ok_or_else(|| ContractError::Metadata {
                key: key.into(),
                problem: "is missing".into(),
            })
    }

    fn bad(key: &str, text: &str, why: impl std::fmt::Display) -> ContractError {
        ContractError::Metadata {
            key: key.into(),
            problem: format!("= `{text}`: {why}"),
        }
    }

    fn parse<T: std::str::FromStr>(&self, key: &str) -> Result<T, ContractError>
    where
        T::Err: std::fmt::Display,
    {
        let text = self.get(key)?;
        text.parse().map_err(|e| Self::bad(key, text, e))
    }

    fn named<T>(&self, key: &str, parse: impl Fn(&str) -> Option<T>) -> Result<T, ContractError> {
        let text = self.get(key)?;
        parse(text).ok_or_else(|| Self::bad(key, text, "not a known name"))
    }

    fn json<T: serde::de::DeserializeOwned>(&self, key: &str) -> Result<T, ContractError> {
        let text = self.get(key)?;
        serde_json::from_str(text).map_err(|e| Self::bad(key, text, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ModelConfig, Normalization, Preset, TrainConfig};
    use crate::run::{DataInfo, RUN_FORMAT, RUN_FORMAT_VERSION};

    fn run_config() -> RunConfig {
        let model = ModelConfig::new(Preset::Tiny, 3, 2, 4, HeadKind::Gmm);
        RunConfig {
            format: RUN_FORMAT.into(),
            format_version: RUN_FORMAT_VERSION,
            dtpipe_version: "0.0.0".into(),
            method: Method::Dt,
            normalization: Normalization::identity(&model),
            model,
            train: TrainConfig::default(),
            data: DataInfo {
                dir: "data".into(),
                manifest_sha256: "ab".into(),
                obs_keys: vec![ObsKey {
                    name: "object".into(),
                    dim: 3,
                    offset: 0,
                }],
                obs_dim: 3,
                action_dim: 2,
                token_dim: 6,
                context: 4,
                prev_action: PrevActionRule::Window,
                train_windows: 10,
                valid_windows: 2,
                train_episodes: 2,
                valid_episodes: 1,
                split_rule: "mask".into(),
                filter_threshold: None,
                reward: RewardSpec::default(),
                env_args: serde_json::Map::new(),
            },
            target_returns: (0..=100).map(|p| p as f32).collect(),
            device: "cpu".into(),
            threads: 1,
        }
    }

    #[test]
    fn properties_round_trip() {
        let meta = PolicyMeta::from_run(&run_config(), Some(30), 17);
        let props = meta.to_props();
        assert!(props.windows(2).all(|w| w[0].0 < w[1].0), "sorted by key");
        assert!(props.contains(&("dtpipe.prev_action".into(), "window".into())));
        let back =
            PolicyMeta::from_props(props.iter().map(|(k, v)| (k.as_str(), v.as_str()))).unwrap();
        assert_eq!(back, meta);
    }

    #[test]
    fn older_or_foreign_files_are_refused_with_what_to_do() {
        let meta = PolicyMeta::from_run(&run_config(), None, 17);
        let mut props = meta.to_props();
        let read = |props: &[(String, String)]| {
            PolicyMeta::from_props(props.iter().map(|(k, v)| (k.as_str(), v.as_str())))
                .unwrap_err()
                .to_string()
        };
        for (k, v) in props.iter_mut() {
            if k == "dtpipe.format_version" {
                *v = "1".into();
            }
        }
        let e = read(&props);
        assert!(
            e.contains("version 1 is not supported") && e.contains("export-onnx"),
            "{e}"
        );
        props.retain(|(k, _)| k != "dtpipe.format");
        assert!(read(&props).contains("not a dtpipe policy"));
        let mut props = meta.to_props();
        props.retain(|(k, _)| k != "dtpipe.prev_action");
        assert!(read(&props).contains("`dtpipe.prev_action` is missing"));
    }

    #[test]
    fn version_2_files_read_without_act_outputs_and_newer_ones_are_refused() {
        let meta = PolicyMeta::from_run(&run_config(), None, 17);
        assert!(meta.has_last_outputs());
        assert_eq!(meta.last_outputs().len(), meta.outputs().len());
        let with_version = |version: &str| {
            let props: Vec<(String, String)> = meta
                .to_props()
                .into_iter()
                .map(|(k, v)| match k.as_str() {
                    "dtpipe.format_version" => (k, version.to_owned()),
                    _ => (k, v),
                })
                .collect();
            PolicyMeta::from_props(props.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        };
        let old = with_version("2").unwrap();
        assert!(!old.has_last_outputs());
        assert!(old.last_outputs().is_empty());
        assert_eq!(old.outputs(), meta.outputs());
        let e = with_version("4").unwrap_err().to_string();
        assert!(e.contains("version 4 is not supported"), "{e}");
    }
}
