//! An episode's context (the last K observations, previous actions and returns-to-go), the
//! target-return strategy, and action selection from the head's parameters.
//!
//! Token t is `obs_t ‖ a_{t−1} ‖ R̂_t` as in training: the first token's previous action is zero,
//! `R̂_0` is the target return and every observed reward is subtracted from it.

use std::collections::VecDeque;

use anyhow::{Result, bail, ensure};

use crate::meta::{HeadKind, PolicyMeta};
use crate::policy::{ForwardInput, Outputs, Policy};
use crate::rng::Rng;

/// Where the episode's initial return-to-go comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TargetReturn {
    /// Percentile `p` (0..=100) of the training episodes' returns, from the metadata.
    Percentile(u8),
    /// A fixed value.
    Fixed(f32),
}

impl Default for TargetReturn {
    /// p95, the evaluation default.
    fn default() -> Self {
        TargetReturn::Percentile(95)
    }
}

impl TargetReturn {
    pub fn resolve(self, meta: &PolicyMeta) -> Result<f32> {
        match self {
            TargetReturn::Percentile(p) => {
                ensure!(p <= 100, "percentile {p} is not in 0..=100");
                Ok(meta.target_returns[p as usize])
            }
            TargetReturn::Fixed(v) => {
                ensure!(v.is_finite(), "target return {v} is not finite");
                Ok(v)
            }
        }
    }
}

/// How an action is chosen from the head's distribution at the last position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ActionSelection {
    /// Draw from the (tanh-squashed) distribution with the episode's seeded generator.
    #[default]
    Sample,
    /// tanh of the mean of the most likely component (the deterministic head's output).
    Mode,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeOptions {
    pub target: TargetReturn,
    pub selection: ActionSelection,
    pub seed: u64,
}

/// One episode's rolling context.
#[derive(Debug, Clone)]
pub struct Episode {
    context: usize,
    obs_dim: usize,
    action_dim: usize,
    obs: VecDeque<Vec<f32>>,
    prev_action: VecDeque<Vec<f32>>,
    rtg: VecDeque<f32>,
    target_return: f32,
    current_rtg: f32,
    last_action: Vec<f32>,
    steps: u64,
    selection: ActionSelection,
    rng: Rng,
}

impl Episode {
    pub fn new(meta: &PolicyMeta, opts: EpisodeOptions) -> Result<Self> {
        let target = opts.target.resolve(meta)?;
        Ok(Self {
            context: meta.context,
            obs_dim: meta.obs_dim,
            action_dim: meta.action_dim,
            obs: VecDeque::with_capacity(meta.context),
            prev_action: VecDeque::with_capacity(meta.context),
            rtg: VecDeque::with_capacity(meta.context),
            target_return: target,
            current_rtg: target,
            last_action: vec![0.0; meta.action_dim],
            steps: 0,
            selection: opts.selection,
            rng: Rng::new(opts.seed),
        })
    }

    /// Subtracts the reward received for the last action from the return-to-go.
    pub fn observe_reward(&mut self, reward: f32) -> Result<()> {
        ensure!(reward.is_finite(), "reward {reward} is not finite");
        self.current_rtg -= reward;
        Ok(())
    }

    /// The return-to-go the next token will carry.
    pub fn rtg(&self) -> f32 {
        self.current_rtg
    }

    pub fn target_return(&self) -> f32 {
        self.target_return
    }

    /// Actions taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Tokens in the context (≤ K).
    pub fn len(&self) -> usize {
        self.obs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// The context's tokens, oldest first: (obs, previous action, RTG) each.
    pub fn tokens(&self) -> impl Iterator<Item = (&[f32], &[f32], f32)> {
        self.obs
            .iter()
            .zip(&self.prev_action)
            .zip(&self.rtg)
            .map(|((o, a), r)| (o.as_slice(), a.as_slice(), *r))
    }

    /// The action the next token will carry as its previous action.
    pub fn last_action(&self) -> &[f32] {
        &self.last_action
    }

    /// Adds the token for `obs` (dropping the oldest past K).
    fn push(&mut self, obs: &[f32]) {
        if self.obs.len() == self.context {
            self.obs.pop_front();
            self.prev_action.pop_front();
            self.rtg.pop_front();
        }
        self.obs.push_back(obs.to_vec());
        self.prev_action.push_back(self.last_action.clone());
        self.rtg.push_back(self.current_rtg);
    }

    /// Undoes [`Episode::push`] after a failed forward pass.
    fn unpush(&mut self, dropped: Option<(Vec<f32>, Vec<f32>, f32)>) {
        self.obs.pop_back();
        self.prev_action.pop_back();
        self.rtg.pop_back();
        if let Some((o, a, r)) = dropped {
            self.obs.push_front(o);
            self.prev_action.push_front(a);
            self.rtg.push_front(r);
        }
    }

    fn oldest(&self) -> Option<(Vec<f32>, Vec<f32>, f32)> {
        (self.obs.len() == self.context).then(|| {
            (
                self.obs[0].clone(),
                self.prev_action[0].clone(),
                self.rtg[0],
            )
        })
    }
}

/// Checks an observation: its length and that every value is finite.
pub fn check_obs(meta: &PolicyMeta, obs: &[f32]) -> Result<()> {
    if obs.len() != meta.obs_dim {
        let keys: Vec<String> = meta
            .obs_keys
            .iter()
            .map(|k| format!("{} {}", k.name, k.dim))
            .collect();
        bail!(
            "observation has {} values, the policy expects {} ({})",
            obs.len(),
            meta.obs_dim,
            keys.join(", ")
        );
    }
    if let Some((i, v)) = obs.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        bail!(
            "observation value {i} ({}) is {v}, not a finite number",
            meta.obs_dim_name(i)
        );
    }
    Ok(())
}

impl Policy {
    /// A fresh episode context for this policy.
    pub fn episode(&self, opts: EpisodeOptions) -> Result<Episode> {
        Episode::new(self.meta(), opts)
    }

    /// One step of one episode: adds `obs` to its context and returns the action (in [−1, 1]).
    pub fn act(&self, episode: &mut Episode, obs: &[f32]) -> Result<Vec<f32>> {
        let mut actions = self.act_batch(std::slice::from_mut(episode), &[obs])?;
        Ok(actions.pop().expect("one action"))
    }

    /// One step of many episodes in one forward pass (windows right-padded to the longest).
    pub fn act_batch(&self, episodes: &mut [Episode], obs: &[&[f32]]) -> Result<Vec<Vec<f32>>> {
        let meta = self.meta();
        ensure!(
            episodes.len() == obs.len(),
            "{} episodes but {} observations",
            episodes.len(),
            obs.len()
        );
        ensure!(!episodes.is_empty(), "no episodes to step");
        for (i, (ep, o)) in episodes.iter().zip(obs).enumerate() {
            ensure!(
                ep.obs_dim == meta.obs_dim
                    && ep.action_dim == meta.action_dim
                    && ep.context == meta.context,
                "episode {i} was made for another policy"
            );
            check_obs(meta, o).map_err(|e| {
                if episodes.len() > 1 {
                    e.context(format!("episode {i}"))
                } else {
                    e
                }
            })?;
        }
        let dropped: Vec<_> = episodes.iter().map(Episode::oldest).collect();
        for (ep, o) in episodes.iter_mut().zip(obs) {
            ep.push(o);
        }
        let result = self.forward_contexts(episodes);
        let outputs = match result {
            Ok(o) => o,
            Err(e) => {
                for (ep, d) in episodes.iter_mut().zip(dropped) {
                    ep.unpush(d);
                }
                return Err(e);
            }
        };
        let seq = self.window_len(episodes);
        let mut actions = Vec::with_capacity(episodes.len());
        for (b, ep) in episodes.iter_mut().enumerate() {
            let position = b * seq + ep.len() - 1;
            let action = select(meta, &outputs, position, ep.selection, &mut ep.rng)?;
            ep.last_action.clone_from(&action);
            ep.steps += 1;
            actions.push(action);
        }
        Ok(actions)
    }

    /// The tokens every window of an `act_batch` is padded to: K with fixed-shape plans (one
    /// plan serves every step), else the longest context.
    fn window_len(&self, episodes: &[Episode]) -> usize {
        if self.options().fixed_plans {
            self.meta().context
        } else {
            episodes.iter().map(Episode::len).max().unwrap_or(1)
        }
    }

    fn forward_contexts(&self, episodes: &[Episode]) -> Result<Outputs> {
        let meta = self.meta();
        let (s, a) = (meta.obs_dim, meta.action_dim);
        let batch = episodes.len();
        let seq = self.window_len(episodes);
        let mut input = ForwardInput {
            batch,
            seq,
            obs: vec![0.0; batch * seq * s],
            prev_action: vec![0.0; batch * seq * a],
            rtg: vec![0.0; batch * seq],
            pad_mask: vec![true; batch * seq],
        };
        for (b, ep) in episodes.iter().enumerate() {
            for (t, (o, pa, r)) in ep.tokens().enumerate() {
                let p = b * seq + t;
                input.obs[p * s..(p + 1) * s].copy_from_slice(o);
                input.prev_action[p * a..(p + 1) * a].copy_from_slice(pa);
                input.rtg[p] = r;
                input.pad_mask[p] = false;
            }
        }
        self.forward(&input)
    }
}

/// The action at flat position `p` (= batch row · seq + t) of the outputs.
fn select(
    meta: &PolicyMeta,
    outputs: &Outputs,
    p: usize,
    selection: ActionSelection,
    rng: &mut Rng,
) -> Result<Vec<f32>> {
    let a = meta.action_dim;
    let row = |name: &str, width: usize| -> Result<Vec<f64>> {
        let out = outputs.get(name)?;
        let v = out
            .data
            .get(p * width..(p + 1) * width)
            .ok_or_else(|| anyhow::anyhow!("output `{name}` is too short"))?;
        Ok(v.iter().map(|&x| f64::from(x)).collect())
    };
    let squash = |u: Vec<f64>| u.into_iter().map(|x| x.tanh() as f32).collect::<Vec<f32>>();
    let action = match meta.head {
        HeadKind::Deterministic => row("action", a)?.into_iter().map(|x| x as f32).collect(),
        HeadKind::Gaussian => {
            let mean = row("mean", a)?;
            match selection {
                ActionSelection::Mode => squash(mean),
                ActionSelection::Sample => {
                    let log_std = row("log_std", a)?;
                    squash(draw(&mean, &log_std, rng))
                }
            }
        }
        HeadKind::Gmm => {
            let m = meta.modes;
            let means = row("means", m * a)?;
            let logits = row("logits", m)?;
            let k = match selection {
                ActionSelection::Mode => argmax(&logits),
                ActionSelection::Sample => categorical(&logits, rng.uniform()),
            };
            let mean = &means[k * a..(k + 1) * a];
            match selection {
                ActionSelection::Mode => squash(mean.to_vec()),
                ActionSelection::Sample => {
                    let log_stds = row("log_stds", m * a)?;
                    squash(draw(mean, &log_stds[k * a..(k + 1) * a], rng))
                }
            }
        }
    };
    if let Some(bad) = action.iter().find(|v| !v.is_finite()) {
        bail!("the policy produced a non-finite action value ({bad})");
    }
    Ok(action)
}

fn draw(mean: &[f64], log_std: &[f64], rng: &mut Rng) -> Vec<f64> {
    mean.iter()
        .zip(log_std)
        .map(|(m, ls)| m + ls.exp() * rng.normal())
        .collect()
}

fn argmax(xs: &[f64]) -> usize {
    xs.iter()
        .enumerate()
        .fold((0, f64::NEG_INFINITY), |best, (i, &x)| {
            if x > best.1 { (i, x) } else { best }
        })
        .0
}

/// The component whose cumulative softmax probability first exceeds `u` ∈ [0, 1).
fn categorical(logits: &[f64], u: f64) -> usize {
    let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let weights: Vec<f64> = logits.iter().map(|l| (l - max).exp()).collect();
    let total: f64 = weights.iter().sum();
    let mut acc = 0.0;
    for (i, w) in weights.iter().enumerate() {
        acc += w / total;
        if u < acc {
            return i;
        }
    }
    logits.len() - 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn categorical_follows_the_softmax() {
        let logits = [0.0, (3.0f64).ln()]; // probabilities 1/4, 3/4
        assert_eq!(categorical(&logits, 0.0), 0);
        assert_eq!(categorical(&logits, 0.24), 0);
        assert_eq!(categorical(&logits, 0.26), 1);
        assert_eq!(categorical(&logits, 0.999_999), 1);
        assert_eq!(argmax(&[0.1, 2.0, -1.0]), 1);
    }
}
