//! What chooses the actions: an exported policy (one batched forward pass for every live
//! episode) or the scripted collection controllers (the env's reference score).

use anyhow::{Context, Result, bail, ensure};
use dtpipe_envs::controllers::{self, Controller, Skill, Task};
use dtpipe_envs::{Info, Obs};
use dtpipe_runtime::{
    ActionSelection, EpisodeContext, EpisodeOptions, Policy, PolicyMeta, TargetReturn,
};

/// One episode of an evaluation, as an agent sees it at its start.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeStart {
    /// Index of the episode in the evaluation (its row in the report).
    pub job: usize,
    /// The env seed; an agent's own randomness is derived from it.
    pub seed: u64,
    /// The return-to-go the episode starts from; NaN where the agent conditions on none (the
    /// scripted agent, a policy trained without returns).
    pub target_return: f32,
}

/// Chooses actions for the episodes running in the evaluation's slots.
pub trait Agent {
    /// Starts an episode in `slot` (replacing whatever ran there) from its first observation.
    fn begin(&mut self, slot: usize, start: EpisodeStart, obs: &Obs, info: &Info) -> Result<()>;
    /// The next action of every episode in `slots` (distinct), each at its current observation.
    fn act(&mut self, slots: &[usize], obs: &[&Obs]) -> Result<Vec<Vec<f64>>>;
    /// The shaped reward the episode in `slot` received for its last action.
    fn observe(&mut self, slot: usize, reward: f32) -> Result<()>;
    /// The return-to-go the episode in `slot` would carry next, if the agent conditions on one.
    fn rtg(&self, slot: usize) -> Option<f32>;
}

/// How the policy's obs vector is cut from the env's obs dict.
#[derive(Debug, Clone)]
pub struct ObsLayout {
    keys: Vec<(String, usize)>,
    dim: usize,
}

impl ObsLayout {
    /// The policy's keys, checked against the env's keys and dims (from `make`).
    pub fn new(
        meta: &PolicyMeta,
        env_keys: &std::collections::BTreeMap<String, usize>,
    ) -> Result<Self> {
        let mut problems = Vec::new();
        for key in &meta.obs_keys {
            match env_keys.get(&key.name) {
                None => problems.push(format!(
                    "`{}` ({}) is not an obs of the env",
                    key.name, key.dim
                )),
                Some(&d) if d != key.dim => problems.push(format!(
                    "`{}` has {} values in the env, {} in the policy",
                    key.name, d, key.dim
                )),
                Some(_) => {}
            }
        }
        if !problems.is_empty() {
            let env: Vec<String> = env_keys.iter().map(|(k, d)| format!("{k} {d}")).collect();
            bail!(
                "the policy's observations do not match the env: {}; the env has {}",
                problems.join("; "),
                env.join(", ")
            );
        }
        let mut keys: Vec<_> = meta.obs_keys.iter().collect();
        keys.sort_by_key(|k| k.offset);
        Ok(Self {
            keys: keys.iter().map(|k| (k.name.clone(), k.dim)).collect(),
            dim: meta.obs_dim,
        })
    }

    /// The policy's observation vector.
    pub fn flatten(&self, obs: &Obs) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(self.dim);
        for (name, dim) in &self.keys {
            let values = obs
                .get(name)
                .with_context(|| format!("the env sent no `{name}` observation"))?;
            ensure!(
                values.len() == *dim,
                "the env's `{name}` has {} values, the policy expects {dim}",
                values.len()
            );
            out.extend(values.iter().map(|&v| v as f32));
        }
        Ok(out)
    }
}

/// The seed of the policy's action sampling in the episode with env seed `env_seed`.
fn sampling_seed(env_seed: u64) -> u64 {
    let mut x = env_seed ^ 0x5EED_0FAC_7510_A5E5;
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// An exported policy run through `dtpipe-runtime`.
pub struct PolicyAgent<'p> {
    policy: &'p Policy,
    layout: ObsLayout,
    selection: ActionSelection,
    episodes: Vec<Option<EpisodeContext>>,
    /// Time spent in forward passes (what "policy ms per step" reports).
    pub forward_time: std::time::Duration,
    pub forward_calls: u64,
}

impl<'p> PolicyAgent<'p> {
    pub fn new(
        policy: &'p Policy,
        layout: ObsLayout,
        selection: ActionSelection,
        slots: usize,
    ) -> Self {
        Self {
            policy,
            layout,
            selection,
            episodes: (0..slots).map(|_| None).collect(),
            forward_time: Default::default(),
            forward_calls: 0,
        }
    }
}

impl Agent for PolicyAgent<'_> {
    fn begin(&mut self, slot: usize, start: EpisodeStart, _obs: &Obs, _info: &Info) -> Result<()> {
        // A policy that does not read returns still carries an RTG input (zeroed in its graph).
        let target = if self.policy.meta().use_rtg {
            start.target_return
        } else {
            0.0
        };
        self.episodes[slot] = Some(self.policy.episode(EpisodeOptions {
            target: TargetReturn::Fixed(target),
            selection: self.selection,
            seed: sampling_seed(start.seed),
        })?);
        Ok(())
    }

    fn act(&mut self, slots: &[usize], obs: &[&Obs]) -> Result<Vec<Vec<f64>>> {
        let flat: Vec<Vec<f32>> = obs
            .iter()
            .map(|o| self.layout.flatten(o))
            .collect::<Result<_>>()?;
        // act_batch steps a contiguous slice: move the live episodes out and back.
        let mut live: Vec<EpisodeContext> = slots
            .iter()
            .map(|&s| {
                self.episodes[s]
                    .take()
                    .with_context(|| format!("no episode in slot {s}"))
            })
            .collect::<Result<_>>()?;
        let views: Vec<&[f32]> = flat.iter().map(Vec::as_slice).collect();
        let started = std::time::Instant::now();
        let result = self.policy.act_batch(&mut live, &views);
        self.forward_time += started.elapsed();
        self.forward_calls += 1;
        for (&s, ep) in slots.iter().zip(live) {
            self.episodes[s] = Some(ep);
        }
        let actions = result?;
        Ok(actions
            .into_iter()
            .map(|a| a.into_iter().map(f64::from).collect())
            .collect())
    }

    fn observe(&mut self, slot: usize, reward: f32) -> Result<()> {
        self.episodes[slot]
            .as_mut()
            .with_context(|| format!("no episode in slot {slot}"))?
            .observe_reward(reward)?;
        Ok(())
    }

    fn rtg(&self, slot: usize) -> Option<f32> {
        if !self.policy.meta().use_rtg {
            return None;
        }
        self.episodes[slot].as_ref().map(EpisodeContext::rtg)
    }
}

/// The scripted stage-machine controllers `dtpipe collect` uses, at one skill preset.
pub struct ScriptedAgent {
    task: Task,
    skill: Skill,
    controllers: Vec<Option<Box<dyn Controller>>>,
}

impl ScriptedAgent {
    /// `preset` is a collection skill (`ph`, `mh-better`, …, `mg-4`).
    pub fn new(task: Task, preset: &str, slots: usize) -> Result<Self> {
        Ok(Self {
            task,
            skill: controllers::preset(task, preset)?,
            controllers: (0..slots).map(|_| None).collect(),
        })
    }
}

impl Agent for ScriptedAgent {
    fn begin(&mut self, slot: usize, start: EpisodeStart, obs: &Obs, info: &Info) -> Result<()> {
        self.controllers[slot] = Some(controllers::make_controller(
            self.task,
            self.skill,
            obs,
            info,
            sampling_seed(start.seed),
        )?);
        Ok(())
    }

    fn act(&mut self, slots: &[usize], obs: &[&Obs]) -> Result<Vec<Vec<f64>>> {
        slots
            .iter()
            .zip(obs)
            .map(|(&s, o)| {
                let c = self.controllers[s]
                    .as_mut()
                    .with_context(|| format!("no episode in slot {s}"))?;
                Ok(c.act(o)?.to_vec())
            })
            .collect()
    }

    fn observe(&mut self, _slot: usize, _reward: f32) -> Result<()> {
        Ok(())
    }

    fn rtg(&self, _slot: usize) -> Option<f32> {
        None
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use dtpipe_runtime::{HeadKind, ObsKey};

    use super::*;

    fn meta(keys: &[(&str, usize)]) -> PolicyMeta {
        let mut offset = 0;
        let obs_keys: Vec<ObsKey> = keys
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
        PolicyMeta {
            format_version: dtpipe_core::POLICY_FORMAT_VERSION,
            dtpipe_version: "0.1.0".into(),
            trained_with: "0.1.0".into(),
            method: dtpipe_core::Method::Dt,
            obs_dim: offset,
            obs_keys,
            action_dim: 7,
            context: 3,
            head: HeadKind::Gmm,
            modes: 5,
            log_std_min: -5.0,
            log_std_max: 2.0,
            use_prev_action: true,
            use_rtg: true,
            prev_action: dtpipe_core::PrevActionRule::Episode,
            target_returns: vec![0.0; 101],
            reward: dtpipe_core::RewardSpec::default(),
            env_args: serde_json::Map::new(),
            schedule: dtpipe_core::PolicySchedule {
                steps: 0,
                batch: 1,
                seed: 0,
                lr: 1e-3,
                warmup_steps: 0,
                schedule: dtpipe_core::Schedule::Constant,
                checkpoint_step: None,
                ema_decay: 0.0,
            },
            manifest_sha256: String::new(),
            opset: 17,
        }
    }

    fn env(keys: &[(&str, usize)]) -> BTreeMap<String, usize> {
        keys.iter().map(|&(k, d)| (k.to_owned(), d)).collect()
    }

    #[test]
    fn the_obs_vector_follows_the_policy_layout() {
        let m = meta(&[("robot0_eef_pos", 3), ("object", 2)]);
        let layout = ObsLayout::new(&m, &env(&[("object", 2), ("robot0_eef_pos", 3)])).unwrap();
        let obs: Obs = [
            ("object".to_owned(), vec![4.0, 5.0]),
            ("robot0_eef_pos".to_owned(), vec![1.0, 2.0, 3.0]),
            ("robot0_joint_pos".to_owned(), vec![9.0; 7]),
        ]
        .into_iter()
        .collect();
        assert_eq!(layout.flatten(&obs).unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        let short: Obs = [("robot0_eef_pos".to_owned(), vec![1.0, 2.0, 3.0])]
            .into_iter()
            .collect();
        let e = format!("{:#}", layout.flatten(&short).unwrap_err());
        assert!(e.contains("`object`"), "{e}");
    }

    #[test]
    fn obs_keys_or_dims_the_env_lacks_are_named() {
        let m = meta(&[
            ("robot0_eef_pos", 3),
            ("object", 10),
            ("robot0_joint_vel", 7),
        ]);
        let e = ObsLayout::new(&m, &env(&[("robot0_eef_pos", 3), ("object", 14)])).unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("`object` has 14 values in the env, 10 in the policy")
                && e.contains("`robot0_joint_vel` (7) is not an obs of the env"),
            "{e}"
        );
    }
}
