//! Policies built in memory for the runtime's tests: a run config and random weights (no
//! training, no libtorch) exported with `dtpipe-export`.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use dtpipe_export::run::{Checkpoint, RunConfig, Weight};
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
    let (obs_dim, action_dim) = (sizes.obs_dim(), sizes.action_dim);
    let td = obs_dim + action_dim + 1;
    let mut std = vec![1.0f32; td];
    std[td - 1] = 300.0;
    let mut mean = vec![0.0f32; td];
    mean[td - 1] = 400.0;
    let mut offset = 0;
    let obs_keys: Vec<serde_json::Value> = sizes
        .obs_keys
        .iter()
        .map(|&(name, dim)| {
            offset += dim;
            serde_json::json!({"name": name, "dim": dim, "offset": offset - dim})
        })
        .collect();
    serde_json::from_value(serde_json::json!({
        "format": "dtpipe-run",
        "format_version": 1,
        "dtpipe_version": "0.1.0",
        "method": "dt",
        "model": {
            "obs_dim": obs_dim, "action_dim": action_dim, "token_dim": td, "context": context,
            "d_model": sizes.d_model, "d_ff": sizes.d_ff, "layers": sizes.layers,
            "heads": sizes.heads, "head": head, "modes": sizes.modes,
            "log_std_min": -5.0, "log_std_max": 2.0,
            "use_prev_action": true, "use_rtg": true
        },
        "normalization": {"mean": mean, "std": std, "input_mask": vec![1.0f32; td]},
        "train": {"steps": 100, "batch": 8, "seed": 0, "lr": 1e-3, "warmup_steps": 10,
                  "schedule": "constant"},
        "data": {
            "manifest_sha256": "ab".repeat(32),
            "obs_keys": obs_keys,
            "reward": {"kind": "semi-sparse", "success_signal": "rewards",
                       "bonus_horizon": 500, "bonus_mode": "replace"},
            "env_args": {"ph": {"env_name": "Toy", "type": 1, "env_kwargs": {}}}
        },
        "target_returns": target_returns()
    }))
    .expect("test config")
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
    let head_out = match m.head.as_str() {
        "gmm" => m.modes * (2 * m.action_dim + 1),
        "gaussian" => 2 * m.action_dim,
        _ => m.action_dim,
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
