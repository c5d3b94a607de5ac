//! The exported graph against the trainer's tch model at the sizes policies are trained at: the
//! `small` preset at K = 20 and `large` at K = 3, Lift-shaped (19 obs dims, 7 action dims, GMM),
//! with freshly initialized weights whose LayerNorm gains and every bias are perturbed (a fresh
//! LayerNorm is the identity, which would hide a wrong fold of γ and β), and a normalization
//! that is not the identity. Both of the runtime's plans are checked: the fixed-shape one (full
//! windows, seq = K) and the symbolic one (shorter windows), with padded rows in each. A tiny
//! model with its q and k weights scaled by 4 (scores by 16) checks sharp attention, where the
//! bound is widened to what tch itself moves when its inputs move by one rounding.

use std::collections::HashMap;
use std::path::PathBuf;

use dtpipe_core::run::{DataInfo, ObsKey, RUN_FORMAT, RUN_FORMAT_VERSION, RunConfig};
use dtpipe_core::{
    HeadKind, Method, ModelConfig, Normalization, Preset, PrevActionRule, RewardSpec, TrainConfig,
};
use dtpipe_export::checkpoint::{Checkpoint, Weight};
use dtpipe_export::{ExportOptions, build_model, verify};
use dtpipe_runtime::{Policy, PolicyOptions};
use dtpipe_train::model::DecisionTransformer;
use dtpipe_train::run::model_tensors;
use prost::Message;
use tch::{Device, Kind, Tensor, nn};

const TOLERANCE: f64 = 1e-4;
const OBS_DIM: usize = 19;
const ACTION_DIM: usize = 7;

fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).contiguous().flatten(0, -1)).unwrap()
}

/// Training-like statistics: obs around 0.5 ± 0.2, actions around 0 ± 0.5, returns-to-go
/// around 300 ± 150.
fn normalization(config: &ModelConfig) -> Normalization {
    let d = config.token_dim;
    let mean = (0..d)
        .map(|i| match i {
            i if i < OBS_DIM => 0.5 - 0.03 * i as f32,
            i if i < OBS_DIM + ACTION_DIM => 0.01 * i as f32,
            _ => 300.0,
        })
        .collect();
    let std = (0..d)
        .map(|i| match i {
            i if i < OBS_DIM => 0.1 + 0.01 * i as f32,
            i if i < OBS_DIM + ACTION_DIM => 0.5,
            _ => 150.0,
        })
        .collect();
    Normalization {
        mean,
        std,
        std_floor: 1e-3,
        input_mask: vec![1.0; d],
    }
}

/// The export's view of the run: the fields of `config.json` it reads.
fn run_config(config: &ModelConfig, norm: &Normalization) -> RunConfig {
    let mut offset = 0;
    let obs_keys: Vec<ObsKey> = [
        ("robot0_eef_pos", 3),
        ("robot0_eef_quat", 4),
        ("robot0_gripper_qpos", 2),
        ("object", 10),
    ]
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
    RunConfig {
        format: RUN_FORMAT.into(),
        format_version: RUN_FORMAT_VERSION,
        dtpipe_version: "0.1.0".into(),
        method: Method::Dt,
        model: config.clone(),
        normalization: norm.clone(),
        train: TrainConfig::default(),
        data: DataInfo {
            dir: "fresh".into(),
            manifest_sha256: "00".repeat(32),
            obs_keys,
            obs_dim: config.obs_dim,
            action_dim: config.action_dim,
            token_dim: config.token_dim,
            context: config.context,
            prev_action: PrevActionRule::Episode,
            train_windows: 0,
            valid_windows: 0,
            train_episodes: 0,
            valid_episodes: 0,
            split_rule: "none".into(),
            filter_threshold: None,
            reward: RewardSpec::default(),
            env_args: serde_json::Map::new(),
        },
        target_returns: (0..=100).map(|p| 5.0 * p as f32).collect(),
        device: "cpu".into(),
        threads: 1,
    }
}

/// `qkv_gain` multiplies every block's q/k/v weights: large gains make the attention scores
/// span far more than `exp` can take without the row max subtracted.
fn check(preset: Preset, k: usize, qkv_gain: f64) {
    // libtorch's generator is per process: one model at a time, so each sees the same draws.
    dtpipe_train::random::with_seed(7, || check_seeded(preset, k, qkv_gain));
}

fn check_seeded(preset: Preset, k: usize, qkv_gain: f64) {
    let config = ModelConfig::new(preset, OBS_DIM, ACTION_DIM, k, HeadKind::Gmm);
    let norm = normalization(&config);
    let vs = nn::VarStore::new(Device::Cpu);
    let model = DecisionTransformer::new(&vs.root(), &config, &norm).expect("model");
    let mut tensors = HashMap::new();
    tch::no_grad(|| {
        for (name, mut t) in model_tensors(&vs) {
            if !name.starts_with("normalizer.")
                && (name.ends_with(".bias") || name.contains(".ln_") || name.starts_with("ln_"))
            {
                let _ = t.g_add_(&(t.randn_like() * 0.2));
            }
            if name.ends_with("attention.qkv.weight") {
                // The q and k rows only: scores grow by qkv_gain², values stay as they were.
                let d = config.d_model as i64;
                let _ = t.narrow(0, 0, 2 * d).g_mul_scalar_(qkv_gain);
            }
            tensors.insert(
                name,
                Weight {
                    shape: t.size().iter().map(|&d| d as usize).collect(),
                    data: to_vec(&t),
                },
            );
        }
    });
    let ckpt = Checkpoint {
        path: PathBuf::from("fresh.safetensors"),
        tensors,
        step: None,
    };
    let proto = build_model(
        &run_config(&config, &norm),
        &ckpt,
        &ExportOptions::default(),
    )
    .expect("export");
    let policy = Policy::from_bytes_with(&proto.encode_to_vec(), PolicyOptions::default())
        .expect("policy loads");
    // (seq, lens): full windows (the fixed-shape plan), then shorter ones (the symbolic plan).
    let mut cases = vec![(k, vec![k, 1, k.div_ceil(2)])];
    if k > 2 {
        cases.push((k - 2, vec![k - 2, 2]));
    }
    for (seq, lens) in cases {
        let windows = verify::random_windows(&norm, OBS_DIM, ACTION_DIM, seq, &lens).unwrap();
        let c = verify::compare(&model, &policy, &windows).expect("tract forward");
        // How far tch moves by itself when its inputs move by 2e-7 relative (about one f32
        // rounding): sharp attention amplifies rounding, and no runtime can beat that.
        let nudged =
            tch::no_grad(|| model.forward(&(&windows.tokens * (1.0 + 2e-7)), &windows.pad, false));
        let sensitivity = verify::worst_difference(&c.reference, |name| {
            nudged
                .named()
                .into_iter()
                .find(|(n, _)| *n == name)
                .map(|(_, t)| to_vec(t))
        })
        .unwrap()
        .relative;
        let tolerance = TOLERANCE.max(3.0 * sensitivity);
        let worst = c.worst.relative;
        assert!(
            worst <= tolerance,
            "{preset:?}, K = {k}, seq {seq}, lens {lens:?}: worst |tract − tch| / max(1, |tch|) \
             = {worst:.2e} > {tolerance:.1e} (tch's own sensitivity {sensitivity:.1e}; {})",
            c.worst
        );
    }
    assert_eq!(
        policy.fixed_batch_sizes(),
        vec![3],
        "the full windows ran on a fixed plan"
    );
}

#[test]
fn small_at_k20_matches_tch() {
    check(Preset::Small, 20, 1.0);
}

#[test]
fn large_at_k3_matches_tch() {
    check(Preset::Large, 3, 1.0);
}

#[test]
fn sharp_attention_matches_tch() {
    check(Preset::Tiny, 20, 4.0);
}
