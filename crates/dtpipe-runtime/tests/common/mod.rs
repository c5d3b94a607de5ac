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

pub fn config(head: &str, context: usize) -> RunConfig {
    let td = OBS_DIM + ACTION_DIM + 1;
    let mut std = vec![1.0f32; td];
    std[td - 1] = 300.0;
    let mut mean = vec![0.0f32; td];
    mean[td - 1] = 400.0;
    serde_json::from_value(serde_json::json!({
        "format": "dtpipe-run",
        "format_version": 1,
        "dtpipe_version": "0.1.0",
        "method": "dt",
        "model": {
            "obs_dim": OBS_DIM, "action_dim": ACTION_DIM, "token_dim": td, "context": context,
            "d_model": D, "d_ff": FF, "layers": LAYERS, "heads": HEADS, "head": head,
            "modes": MODES, "log_std_min": -5.0, "log_std_max": 2.0,
            "use_prev_action": true, "use_rtg": true
        },
        "normalization": {"mean": mean, "std": std, "input_mask": vec![1.0f32; td]},
        "train": {"steps": 100, "batch": 8, "seed": 0, "lr": 1e-3, "warmup_steps": 10,
                  "schedule": "constant"},
        "data": {
            "manifest_sha256": "ab".repeat(32),
            "obs_keys": [
                {"name": "robot0_eef_pos", "dim": 3, "offset": 0},
                {"name": "object", "dim": 1, "offset": 3}
            ],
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
    let c = config(head, context);
    build_model(&c, &checkpoint(&c, 1), &ExportOptions::default()).expect("export")
}

pub fn bytes(head: &str, context: usize) -> Vec<u8> {
    model(head, context).encode_to_vec()
}
