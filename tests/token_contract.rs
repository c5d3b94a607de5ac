//! The token contract across stages: every episode of a preprocessed steps table, replayed
//! step by step through the runtime's episode context, gives at each step a model input
//! bit-identical to the valid tokens of the `windows/k=K` row that covers the same steps (the
//! row starting at the context's oldest step), for K = 1, 3, 20, under both previous-action
//! rules, on robomimic files through `dtpipe preprocess` and on short episodes (shorter than K).

mod common;

use std::collections::HashMap;
use std::path::Path;

use common::{lift_all, preprocess};
use dtpipe_core::{Episode, PrevActionRule, RewardSpec};
use dtpipe_dataset::read::{StepRows, WindowRows, read_steps, read_windows};
use dtpipe_dataset::{BuildConfig, InputSource, Manifest, build_dataset};
use dtpipe_runtime::{ActionSelection, ContextSpec, EpisodeContext};

const CONTEXTS: [usize; 3] = [1, 3, 20];
const RULES: [PrevActionRule; 2] = [PrevActionRule::Episode, PrevActionRule::Window];

/// One episode's steps from the steps table, in step order.
struct StepsOf {
    obs: Vec<Vec<f32>>,
    actions: Vec<Vec<f32>>,
    rewards: Vec<f32>,
    rtg0: f32,
}

fn episodes_of(dir: &Path, m: &Manifest) -> Vec<((String, String), StepsOf)> {
    let (s, a) = (m.obs_dim, m.action_dim);
    let mut out: Vec<((String, String), StepsOf)> = Vec::new();
    for shard in &m.steps.shards {
        let source = shard.path.split('/').nth(1).unwrap();
        let source = source.trim_start_matches("source=").to_owned();
        let rows: StepRows = read_steps(&dir.join(&shard.path)).unwrap();
        for i in 0..rows.t.len() {
            let id = (source.clone(), rows.episode[i].clone());
            if rows.t[i] == 0 {
                out.push((
                    id.clone(),
                    StepsOf {
                        obs: vec![],
                        actions: vec![],
                        rewards: vec![],
                        rtg0: rows.rtg[i],
                    },
                ));
            }
            let (last_id, ep) = out.last_mut().expect("episodes start at t = 0");
            assert_eq!(*last_id, id, "steps of an episode are contiguous");
            assert_eq!(rows.t[i] as usize, ep.obs.len(), "steps in order");
            ep.obs.push(rows.obs[i * s..(i + 1) * s].to_vec());
            ep.actions.push(rows.action[i * a..(i + 1) * a].to_vec());
            ep.rewards.push(rows.reward[i]);
        }
    }
    out
}

/// Replays every episode through an [`EpisodeContext`] and compares its input at every step
/// with the window row starting at the context's oldest step. Returns how many steps were
/// compared and how many oldest tokens carried a non-zero previous action.
fn replay(dir: &Path, k: usize, rule: PrevActionRule) -> (usize, usize) {
    let m = Manifest::load(dir).unwrap();
    assert_eq!(m.prev_action, rule);
    let (s, a) = (m.obs_dim, m.action_dim);
    let d = m.token_dim;
    let mut windows = WindowRows::default();
    for shard in &m.windows(k).expect("windows for K").shards {
        let rows = read_windows(&dir.join(&shard.path)).unwrap();
        windows.episode.extend(rows.episode);
        windows.source.extend(rows.source);
        windows.t.extend(rows.t);
        windows.tokens.extend(rows.tokens);
        windows.pad_mask.extend(rows.pad_mask);
    }
    let row_of: HashMap<(String, String, i32), usize> = (0..windows.t.len())
        .map(|i| {
            let key = (
                windows.source[i].clone(),
                windows.episode[i].clone(),
                windows.t[i],
            );
            (key, i)
        })
        .collect();

    let spec = ContextSpec {
        context: k,
        obs_dim: s,
        action_dim: a,
        prev_action: rule,
    };
    let (mut compared, mut carried) = (0, 0);
    for ((source, episode), steps) in episodes_of(dir, &m) {
        let mut ctx = EpisodeContext::from_spec(spec, steps.rtg0, ActionSelection::Mode, 0);
        for t in 0..steps.obs.len() {
            ctx.push(&steps.obs[t]);
            let input = ctx.model_input();
            let len = ctx.len();
            assert_eq!(len, (t + 1).min(k));
            let start = t + 1 - len;
            let row = row_of[&(source.clone(), episode.clone(), start as i32)];
            let tokens = &windows.tokens[row * k * d..(row + 1) * k * d];
            for j in 0..len {
                let token = &tokens[j * d..(j + 1) * d];
                let at = format!("{source}/{episode} step {t} K={k} {rule}: position {j}");
                assert!(!windows.pad_mask[row * k + j], "{at} is padding");
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&input.obs[j * s..(j + 1) * s]),
                    bits(&token[..s]),
                    "{at}: obs"
                );
                assert_eq!(
                    bits(&input.prev_action[j * a..(j + 1) * a]),
                    bits(&token[s..s + a]),
                    "{at}: previous action"
                );
                assert_eq!(input.rtg[j].to_bits(), token[s + a].to_bits(), "{at}: RTG");
                assert!(!input.pad_mask[j]);
            }
            if len == k && t >= k && token_is_nonzero(&input.prev_action[..a]) {
                carried += 1;
            }
            compared += 1;
            ctx.record_action(&steps.actions[t]);
            ctx.observe_reward(steps.rewards[t]).unwrap();
        }
    }
    (compared, carried)
}

fn token_is_nonzero(v: &[f32]) -> bool {
    v.iter().any(|&x| x != 0.0)
}

fn check_both_rules(build: impl Fn(&Path, PrevActionRule)) {
    for rule in RULES {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("data");
        build(&dir, rule);
        for k in CONTEXTS {
            let (compared, carried) = replay(&dir, k, rule);
            assert!(compared > 0);
            // The rules differ exactly at a full context's oldest token: `episode` carries the
            // real a_{t−K} there, `window` zero (K = 1: every token is the oldest).
            match rule {
                PrevActionRule::Episode => assert!(carried > 0, "K={k}: no carried action"),
                PrevActionRule::Window => assert_eq!(carried, 0, "K={k}"),
            }
        }
    }
}

#[test]
fn runtime_contexts_rebuild_the_preprocessed_windows_of_robomimic_files() {
    let tmp = tempfile::tempdir().unwrap();
    let [ph, mh, mg] = lift_all(tmp.path());
    check_both_rules(|dir, rule| {
        let extra = ["--context", "1,3,20", "--prev-action", rule.name()];
        preprocess(&[&ph, &mh, &mg], dir, &extra);
    });
}

/// Episodes of lengths 1, 2, 5, 19, 20 and 23 (most shorter than K = 20), a few successful.
fn short_episodes() -> Vec<Episode> {
    [1usize, 2, 5, 19, 20, 23]
        .iter()
        .enumerate()
        .map(|(i, &len)| {
            let mut env_rewards = vec![0.0; len];
            if i % 2 == 1 {
                env_rewards[len - 1] = 1.0;
            }
            Episode {
                source: if i < 3 { "ph" } else { "mg" }.into(),
                name: format!("demo_{i}"),
                filter_keys: vec![],
                obs_dim: 2,
                action_dim: 2,
                obs: (0..len * 2).map(|x| (x as f32 * 0.37).sin()).collect(),
                actions: (0..len * 2)
                    .map(|x| 0.5 + (x as f32 * 0.11).cos() / 4.0)
                    .collect(),
                env_rewards,
                dones: vec![false; len],
            }
        })
        .collect()
}

#[test]
fn runtime_contexts_rebuild_the_windows_of_episodes_shorter_than_k() {
    let episodes = short_episodes();
    check_both_rules(|dir, rule| {
        std::fs::create_dir_all(dir).unwrap();
        let input = |tag: &str| InputSource {
            tag: tag.into(),
            file: format!("{tag}.hdf5"),
            sha256: "0".repeat(64),
            bytes: 0,
            env_args: serde_json::json!({"env_name": "Toy"}),
            demos_in_file: 3,
            demos_used: 3,
            filter_key: None,
            masks: vec![],
        };
        let config = BuildConfig {
            contexts: CONTEXTS.to_vec(),
            obs_keys: vec![("object".into(), 2)],
            reward: RewardSpec::default(),
            shard_rows: 16,
            seed: 3,
            prev_action: rule,
            valid_fraction: 0.2,
        };
        build_dataset(
            dir,
            vec![input("ph"), input("mg")],
            &episodes,
            &config,
            &|_| {},
        )
        .unwrap();
    });
}
