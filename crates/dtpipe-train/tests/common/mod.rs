//! Small datasets built in memory for the trainer's tests (and the export's parity tests).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use dtpipe_core::{Episode, PrevActionRule, RewardSpec};
use dtpipe_dataset::{BuildConfig, DEFAULT_VALID_FRACTION, InputSource, build_dataset};

pub const OBS_DIM: usize = 3;
pub const ACTION_DIM: usize = 2;

/// A deterministic episode whose action is a smooth function of its observation (so a model
/// can memorize it); successful episodes get the sparse reward at their last step.
pub fn episode(source: &str, index: usize, len: usize, success: bool, valid: bool) -> Episode {
    let phase = index as f32 * 0.7;
    let mut obs = Vec::with_capacity(len * OBS_DIM);
    let mut actions = Vec::with_capacity(len * ACTION_DIM);
    for t in 0..len {
        let x = t as f32 * 0.25 + phase;
        let o = [x.sin(), x.cos(), t as f32 / len as f32];
        obs.extend_from_slice(&o);
        actions.extend_from_slice(&[0.8 * o[0], -0.6 * o[1] * o[2]]);
    }
    let mut env_rewards = vec![0.0; len];
    let mut dones = vec![false; len];
    if success {
        env_rewards[len - 1] = 1.0;
        dones[len - 1] = true;
    }
    let mut filter_keys = vec!["train".to_owned()];
    if valid {
        filter_keys = vec!["valid".to_owned()];
    }
    Episode {
        source: source.to_owned(),
        name: format!("demo_{index}"),
        filter_keys,
        obs_dim: OBS_DIM,
        action_dim: ACTION_DIM,
        obs,
        actions,
        env_rewards,
        dones,
    }
}

/// A dataset of `n` episodes of length `len` (every 4th held out with the `valid` mask when
/// `with_valid`; every 3rd fails) with windows for `contexts`.
pub fn dataset(dir: &Path, n: usize, len: usize, contexts: &[usize], with_valid: bool) -> PathBuf {
    let episodes: Vec<Episode> = (0..n)
        .map(|i| episode("ph", i, len + i % 5, i % 3 != 2, with_valid && i % 4 == 3))
        .collect();
    build(dir, &episodes, contexts)
}

pub fn build(dir: &Path, episodes: &[Episode], contexts: &[usize]) -> PathBuf {
    build_with_rule(dir, episodes, contexts, PrevActionRule::Episode)
}

/// [`build`] with windows under the token rule `prev_action`.
pub fn build_with_rule(
    dir: &Path,
    episodes: &[Episode],
    contexts: &[usize],
    prev_action: PrevActionRule,
) -> PathBuf {
    let out = dir.join("data");
    std::fs::create_dir_all(&out).unwrap();
    // One input per source tag, in the order the episodes first name them.
    let mut tags: Vec<&str> = Vec::new();
    for e in episodes {
        if !tags.contains(&e.source.as_str()) {
            tags.push(&e.source);
        }
    }
    let inputs: Vec<InputSource> = tags
        .iter()
        .map(|&tag| {
            let demos = episodes.iter().filter(|e| e.source == tag).count();
            InputSource {
                tag: tag.into(),
                file: format!("toy-{tag}.hdf5"),
                sha256: "0".repeat(64),
                bytes: 0,
                env_args: serde_json::json!({"env_name": "Toy", "type": 1, "env_kwargs": {}}),
                demos_in_file: demos,
                demos_used: demos,
                filter_key: None,
                masks: vec!["train".into(), "valid".into()],
            }
        })
        .collect();
    let config = BuildConfig {
        contexts: contexts.to_vec(),
        obs_keys: vec![("object".into(), OBS_DIM)],
        reward: RewardSpec::default(),
        shard_rows: 64,
        seed: 0,
        prev_action,
        valid_fraction: DEFAULT_VALID_FRACTION,
    };
    build_dataset(&out, inputs, episodes, &config, &|_| {}).expect("toy dataset");
    out
}
