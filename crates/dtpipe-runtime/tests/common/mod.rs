//! Policies built in memory for the runtime's tests: a run config and random weights (no
//! training, no libtorch) exported with `dtpipe-export`.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use dtpipe_core::run::{DataInfo, ObsKey, RUN_FORMAT, RUN_FORMAT_VERSION, RunConfig};
use dtpipe_core::{
    HeadKind, Method, ModelConfig, Normalization, Preset, PrevActionRule, RewardSpec, TrainConfig,
};
use dtpipe_export::checkpoint::{Checkpoint, Weight};
use dtpipe_export::{ExportOptions, build_model};
use dtpipe_runtime::rng::Rng;
use prost::Message;
use tract_onnx::pb;

pub const OBS_DIM: usize = 4;
pub const ACTION_DIM: usize = 2;
pub const D: usize = 16;
pub const FF: usize = 32;
pub const LAYERS: usize = 2;
pub const HEADS: usize = 2;
pub const MODES: usize = 3;

/// p_i = 10 · i, so percentile i's target is easy to check.
pub fn target_returns() -> Vec<f32> {
    (0..=100).map(|i| 10.0 * i as f32).collect()
}

/// A network's sizes, and the obs keys whose dims add up to its obs dim.
#[derive(Debug, Clone)]
pub struct Sizes {
    pub obs_keys: Vec<(&'static str, usize)>,
    pub action_dim: usize,
    pub d_model: usize,
    pub d_ff: usize,
    pub layers: usize,
    pub heads: usize,
    pub modes: usize,
}

impl Sizes {
    /// The tests' toy network.
    pub fn toy() -> Self {
        Self {
            obs_keys: vec![("robot0_eef_pos", 3), ("object", 1)],
            action_dim: ACTION_DIM,
            d_model: D,
            d_ff: FF,
            layers: LAYERS,
            heads: HEADS,
            modes: MODES,
        }
    }

    /// A Lift-shaped network (19 obs dims, 7 action dims, 5 GMM modes) of the trainer's preset
    /// `preset` (`tiny`, `small` or `large`; the sizes of `dtpipe-train`'s `Preset::sizes`).
    pub fn lift(preset: &str) -> Self {
        let (d_model, d_ff, layers, heads) = match preset {
            "tiny" => (32, 64, 2, 2),
            "small" => (200, 800, 3, 8),
            "large" => (512, 2048, 4, 8),
            other => panic!("unknown preset {other}"),
        };
        Self {
            obs_keys: vec![
                ("robot0_eef_pos", 3),
                ("robot0_eef_quat", 4),
                ("robot0_gripper_qpos", 2),
                ("object", 10),
            ],
            action_dim: 7,
            d_model,
            d_ff,
            layers,
            heads,
            modes: 5,
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_keys.iter().map(|k| k.1).sum()
    }
}

pub fn config(head: &str, context: usize) -> RunConfig {
    config_sized(&Sizes::toy(), head, context)
}

pub fn config_sized(sizes: &Sizes, head: &str, context: usize) -> RunConfig {
    config_with_rule(sizes, head, context, PrevActionRule::Episode)
}

/// A run config of `sizes` with `head` (`gmm`, `gaussian`, `deterministic`), K = `context`
/// and windows under the token rule `prev_action`: the trainer's defaults elsewhere, a
/// normalization that shifts and scales the RTG, and p_i = 10 · i as target returns.
pub fn config_with_rule(
    sizes: &Sizes,
    head: &str,
    context: usize,
    prev_action: PrevActionRule,
) -> RunConfig {
    let (obs_dim, action_dim) = (sizes.obs_dim(), sizes.action_dim);
    let head = HeadKind::parse(head).expect("a head name");
    let mut model = ModelConfig::new(Preset::Tiny, obs_dim, action_dim, context, head);
    (
        model.d_model,
        model.d_ff,
        model.layers,
        model.heads,
        model.modes,
    ) = (
        sizes.d_model,
        sizes.d_ff,
        sizes.layers,
        sizes.heads,
        sizes.modes,
    );
    let mut normalization = Normalization::identity(&model);
    let td = model.token_dim;
    normalization.std[td - 1] = 300.0;
    normalization.mean[td - 1] = 400.0;
    let mut offset = 0;
    let obs_keys: Vec<ObsKey> = sizes
        .obs_keys
        .iter()
        .map(|&(name, dim)| {
            offset += dim;
            ObsKey {
                name: name.into(),
                dim,
                offset: offset - dim,
            }
        })
        .collect();
    let mut env_args = serde_json::Map::new();
    env_args.insert(
        "ph".into(),
        serde_json::json!({"env_name": "Toy", "type": 1, "env_kwargs": {}}),
    );
    RunConfig {
        format: RUN_FORMAT.into(),
        format_version: RUN_FORMAT_VERSION,
        dtpipe_version: "0.1.0".into(),
        method: Method::Dt,
        normalization,
        train: TrainConfig {
            steps: 100,
            batch: 8,
            lr: 1e-3,
            warmup_steps: 10,
            ..TrainConfig::default()
        },
        data: DataInfo {
            dir: "toy".into(),
            manifest_sha256: "ab".repeat(32),
            obs_keys,
            obs_dim,
            action_dim,
            token_dim: td,
            context,
            prev_action,
            train_windows: 100,
            valid_windows: 10,
            train_episodes: 10,
            valid_episodes: 1,
            split_rule: "toy".into(),
            filter_threshold: None,
            reward: RewardSpec::default(),
            env_args,
        },
        model,
        target_returns: target_returns(),
        device: "cpu".into(),
        threads: 1,
    }
}

fn random(rng: &mut Rng, shape: &[usize], scale: f64) -> Weight {
    let n = shape.iter().product();
    Weight {
        shape: shape.to_vec(),
        data: (0..n).map(|_| (rng.normal() * scale) as f32).collect(),
    }
}

/// Random weights of the shapes `config` implies (LayerNorm gains near 1).
pub fn checkpoint(config: &RunConfig, seed: u64) -> Checkpoint {
    let m = &config.model;
    let (td, d, ff, k) = (m.token_dim, m.d_model, m.d_ff, m.context);
    let head_out = match m.head {
        HeadKind::Gmm => m.modes * (2 * m.action_dim + 1),
        HeadKind::Gaussian => 2 * m.action_dim,
        HeadKind::Deterministic => m.action_dim,
    };
    let mut rng = Rng::new(seed);
    let mut t = HashMap::new();
    let n = &config.normalization;
    t.insert(
        "normalizer.mean".into(),
        Weight {
            shape: vec![td],
            data: n.mean.clone(),
        },
    );
    t.insert(
        "normalizer.inv_std_masked".into(),
        Weight {
            shape: vec![td],
            data: n
                .std
                .iter()
                .zip(&n.input_mask)
                .map(|(s, m)| m / s)
                .collect(),
        },
    );
    let linear =
        |t: &mut HashMap<String, Weight>, rng: &mut Rng, name: &str, o: usize, i: usize| {
            t.insert(
                format!("{name}.weight"),
                random(rng, &[o, i], 1.0 / (i as f64).sqrt()),
            );
            t.insert(format!("{name}.bias"), random(rng, &[o], 0.1));
        };
    let layer_norm = |t: &mut HashMap<String, Weight>, rng: &mut Rng, name: &str| {
        let mut w = random(rng, &[d], 0.1);
        w.data.iter_mut().for_each(|v| *v += 1.0);
        t.insert(format!("{name}.weight"), w);
        t.insert(format!("{name}.bias"), random(rng, &[d], 0.1));
    };
    linear(&mut t, &mut rng, "embedding.input", d, td);
    linear(&mut t, &mut rng, "embedding.output", d, d);
    t.insert("embedding.position".into(), random(&mut rng, &[k, d], 0.5));
    for b in 0..m.layers {
        let p = format!("blocks.{b}");
        layer_norm(&mut t, &mut rng, &format!("{p}.ln_attention"));
        linear(&mut t, &mut rng, &format!("{p}.attention.qkv"), 3 * d, d);
        linear(&mut t, &mut rng, &format!("{p}.attention.proj"), d, d);
        layer_norm(&mut t, &mut rng, &format!("{p}.ln_ff"));
        linear(&mut t, &mut rng, &format!("{p}.ff_in"), ff, d);
        linear(&mut t, &mut rng, &format!("{p}.ff_out"), d, ff);
    }
    layer_norm(&mut t, &mut rng, "ln_final");
    linear(&mut t, &mut rng, "head.linear", head_out, d);
    Checkpoint {
        path: PathBuf::from("random.safetensors"),
        tensors: t,
        step: Some(100),
    }
}

pub fn model(head: &str, context: usize) -> pb::ModelProto {
    model_sized(&Sizes::toy(), head, context)
}

pub fn model_sized(sizes: &Sizes, head: &str, context: usize) -> pb::ModelProto {
    let c = config_sized(sizes, head, context);
    build_model(&c, &checkpoint(&c, 1), &ExportOptions::default()).expect("export")
}

pub fn bytes(head: &str, context: usize) -> Vec<u8> {
    model(head, context).encode_to_vec()
}

/// A toy GMM policy of K = `context` under the token rule `prev_action`.
pub fn bytes_with_rule(context: usize, prev_action: PrevActionRule) -> Vec<u8> {
    let c = config_with_rule(&Sizes::toy(), "gmm", context, prev_action);
    build_model(&c, &checkpoint(&c, 1), &ExportOptions::default())
        .expect("export")
        .encode_to_vec()
}
