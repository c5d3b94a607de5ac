//! An episode's context (the last K observations, previous actions and returns-to-go), the
//! target-return strategy, and action selection from the head's parameters.
//!
//! Token t is `obs_t ‖ a_{t−1} ‖ R̂_t` as in training, built by the same functions as the
//! dataset's windows (`dtpipe_core::token`) under the policy's previous-action rule: `episode`
//! zeroes only the episode's first previous action, `window` also the oldest token's once the
//! context slides. `R̂_0` is the target return and every observed reward is subtracted from it.

use std::collections::VecDeque;

use dtpipe_core::{PrevActionRule, write_token};

use crate::error::{Result, RuntimeError, fail, require};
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
                require!(p <= 100, Usage, "percentile {p} is not in 0..=100");
                Ok(meta.target_returns[p as usize])
            }
            TargetReturn::Fixed(v) => {
                require!(v.is_finite(), Usage, "target return {v} is not finite");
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
    /// A component drawn by its weight, then tanh of that component's mean, with no noise
    /// around it: robomimic's GMM evaluation (`low_noise_eval`). A Gaussian head has one
    /// component, so this is its mode.
    ComponentMean,
}

impl ActionSelection {
    pub const ALL: [ActionSelection; 3] = [
        ActionSelection::Sample,
        ActionSelection::Mode,
        ActionSelection::ComponentMean,
    ];

    /// The rule's name in the CLI (`--select`), the wheel, reports and experiment files.
    pub fn name(self) -> &'static str {
        match self {
            ActionSelection::Sample => "sample",
            ActionSelection::Mode => "mode",
            ActionSelection::ComponentMean => "component-mean",
        }
    }

    /// The rule an interface's options name: `select` when given, else the `sample` switch
    /// (`true`: draw, `false`: the mode). `dtpipe act`, `dtpipe eval` and the wheel all resolve
    /// their options here, so their shorthands cannot drift apart; refusing contradictory
    /// options is each interface's job.
    pub fn from_options(select: Option<ActionSelection>, sample: bool) -> ActionSelection {
        match select {
            Some(rule) => rule,
            None if sample => ActionSelection::Sample,
            None => ActionSelection::Mode,
        }
    }
}

impl std::fmt::Display for ActionSelection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ActionSelection {
    type Err = RuntimeError;

    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|rule| rule.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|r| r.name()).collect();
                RuntimeError::Usage(format!(
                    "unknown action selection `{s}` (expected one of: {})",
                    names.join(", ")
                ))
            })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeOptions {
    pub target: TargetReturn,
    pub selection: ActionSelection,
    pub seed: u64,
}

/// What an episode context needs to know of its policy: the token's sizes, K and the rule for
/// previous actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ContextSpec {
    pub context: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub prev_action: PrevActionRule,
}

impl ContextSpec {
    pub fn of(meta: &PolicyMeta) -> Self {
        Self {
            context: meta.context,
            obs_dim: meta.obs_dim,
            action_dim: meta.action_dim,
            prev_action: meta.prev_action,
        }
    }
}

/// One episode's rolling context: the last K observations, the action taken before each of
/// their steps, and their returns-to-go. The model inputs it builds ([`Self::write_input`]) use
/// the same token functions as the dataset's training windows (`dtpipe_core::token`), under the
/// rule the policy was trained with.
#[derive(Debug, Clone)]
pub struct EpisodeContext {
    spec: ContextSpec,
    obs: VecDeque<Vec<f32>>,
    /// The action taken at the step before each token's (`None` at the episode's first step).
    before: VecDeque<Option<Vec<f32>>>,
    rtg: VecDeque<f32>,
    target_return: f32,
    current_rtg: f32,
    last_action: Option<Vec<f32>>,
    steps: u64,
    selection: ActionSelection,
    rng: Rng,
}

/// A token dropped from the front of a full context, kept to undo a failed step.
type Dropped = (Vec<f32>, Option<Vec<f32>>, f32);

impl EpisodeContext {
    pub fn new(meta: &PolicyMeta, opts: EpisodeOptions) -> Result<Self> {
        let target = opts.target.resolve(meta)?;
        Ok(Self::from_spec(
            ContextSpec::of(meta),
            target,
            opts.selection,
            opts.seed,
        ))
    }

    /// A context for `spec` whose first token carries `target_return`.
    pub fn from_spec(
        spec: ContextSpec,
        target_return: f32,
        selection: ActionSelection,
        seed: u64,
    ) -> Self {
        Self {
            spec,
            obs: VecDeque::with_capacity(spec.context),
            before: VecDeque::with_capacity(spec.context),
            rtg: VecDeque::with_capacity(spec.context),
            target_return,
            current_rtg: target_return,
            last_action: None,
            steps: 0,
            selection,
            rng: Rng::new(seed),
        }
    }

    pub fn spec(&self) -> ContextSpec {
        self.spec
    }

    /// Subtracts the reward received for the last action from the return-to-go.
    pub fn observe_reward(&mut self, reward: f32) -> Result<()> {
        require!(
            reward.is_finite(),
            Observation,
            "reward {reward} is not finite"
        );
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

    /// The last action taken (zeros before the first).
    pub fn last_action(&self) -> Vec<f32> {
        self.last_action
            .clone()
            .unwrap_or_else(|| vec![0.0; self.spec.action_dim])
    }

    /// Adds the token for a new step's `obs` (dropping the oldest past K). [`Policy::act`] does
    /// this itself; call it directly only to drive a context by hand (with
    /// [`Self::record_action`] after each step).
    pub fn push(&mut self, obs: &[f32]) {
        let _ = self.push_keeping_dropped(obs);
    }

    fn push_keeping_dropped(&mut self, obs: &[f32]) -> Option<Dropped> {
        let dropped = if self.obs.len() == self.spec.context {
            Some((
                self.obs.pop_front().expect("full"),
                self.before.pop_front().expect("full"),
                self.rtg.pop_front().expect("full"),
            ))
        } else {
            None
        };
        self.obs.push_back(obs.to_vec());
        self.before.push_back(self.last_action.clone());
        self.rtg.push_back(self.current_rtg);
        dropped
    }

    /// Undoes [`Self::push_keeping_dropped`] after a failed forward pass.
    fn unpush(&mut self, dropped: Option<Dropped>) {
        self.obs.pop_back();
        self.before.pop_back();
        self.rtg.pop_back();
        if let Some((o, a, r)) = dropped {
            self.obs.push_front(o);
            self.before.push_front(a);
            self.rtg.push_front(r);
        }
    }

    /// Records the action taken at the newest token's step: the next token's previous action.
    pub fn record_action(&mut self, action: &[f32]) {
        self.last_action = Some(action.to_vec());
        self.steps += 1;
    }

    /// Writes the context's tokens into row `row` of `input` (positions `0..len`, oldest first,
    /// marked valid); positions past `len` are left as they are (padding).
    pub fn write_input(&self, input: &mut ForwardInput, row: usize) {
        let (s, a, seq) = (self.spec.obs_dim, self.spec.action_dim, input.seq);
        debug_assert!(self.len() <= seq);
        for (j, ((obs, before), &rtg)) in
            self.obs.iter().zip(&self.before).zip(&self.rtg).enumerate()
        {
            let p = row * seq + j;
            write_token(
                &mut input.obs[p * s..(p + 1) * s],
                &mut input.prev_action[p * a..(p + 1) * a],
                &mut input.rtg[p],
                obs,
                self.spec.prev_action.previous_action(j, before.as_deref()),
                rtg,
            );
            input.pad_mask[p] = false;
        }
    }

    /// The model input of this context alone: one row of `len` tokens.
    pub fn model_input(&self) -> ForwardInput {
        let mut input =
            ForwardInput::padded(1, self.len(), self.spec.obs_dim, self.spec.action_dim);
        self.write_input(&mut input, 0);
        input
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
        fail!(
            Observation,
            "observation has {} values, the policy expects {} ({})",
            obs.len(),
            meta.obs_dim,
            keys.join(", ")
        );
    }
    if let Some((i, v)) = obs.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        fail!(
            Observation,
            "observation value {i} ({}) is {v}, not a finite number",
            meta.obs_dim_name(i)
        );
    }
    Ok(())
}

impl Policy {
    /// A fresh episode context for this policy.
    pub fn episode(&self, opts: EpisodeOptions) -> Result<EpisodeContext> {
        EpisodeContext::new(self.meta(), opts)
    }

    /// One step of one episode: adds `obs` to its context and returns the action (in [−1, 1]).
    pub fn act(&self, episode: &mut EpisodeContext, obs: &[f32]) -> Result<Vec<f32>> {
        let mut actions = self.act_batch(std::slice::from_mut(episode), &[obs])?;
        Ok(actions.pop().expect("one action"))
    }

    /// One step of many episodes in one forward pass (windows right-padded to the longest).
    pub fn act_batch(
        &self,
        episodes: &mut [EpisodeContext],
        obs: &[&[f32]],
    ) -> Result<Vec<Vec<f32>>> {
        let meta = self.meta();
        require!(
            episodes.len() == obs.len(),
            Usage,
            "{} episodes but {} observations",
            episodes.len(),
            obs.len()
        );
        require!(!episodes.is_empty(), Usage, "no episodes to step");
        for (i, (ep, o)) in episodes.iter().zip(obs).enumerate() {
            require!(
                ep.spec == ContextSpec::of(meta),
                Usage,
                "episode {i} was made for another policy"
            );
            check_obs(meta, o).map_err(|e| {
                if episodes.len() > 1 {
                    RuntimeError::InEpisode {
                        index: i,
                        source: Box::new(e),
                    }
                } else {
                    e
                }
            })?;
        }
        let dropped: Vec<Option<Dropped>> = episodes
            .iter_mut()
            .zip(obs)
            .map(|(ep, o)| ep.push_keeping_dropped(o))
            .collect();
        // A failed step leaves every episode as it was, its sampling stream included.
        let rngs: Vec<Rng> = episodes.iter().map(|ep| ep.rng.clone()).collect();
        match self.next_actions(episodes) {
            Ok(actions) => {
                for (ep, action) in episodes.iter_mut().zip(&actions) {
                    ep.record_action(action);
                }
                Ok(actions)
            }
            Err(e) => {
                for ((ep, d), rng) in episodes.iter_mut().zip(dropped).zip(rngs) {
                    ep.unpush(d);
                    ep.rng = rng;
                }
                Err(e)
            }
        }
    }

    /// The next action of each context as it stands (its newest token is the current step), in
    /// one forward pass, adding and recording nothing: what [`Self::act_batch`] does between
    /// adding the observations and recording the actions. For contexts driven by hand with
    /// [`EpisodeContext::push`] and [`EpisodeContext::record_action`], e.g. along recorded demos.
    pub fn next_actions(&self, episodes: &mut [EpisodeContext]) -> Result<Vec<Vec<f32>>> {
        let meta = self.meta();
        require!(!episodes.is_empty(), Usage, "no episodes to step");
        for (i, ep) in episodes.iter().enumerate() {
            require!(
                ep.spec == ContextSpec::of(meta),
                Usage,
                "episode {i} was made for another policy"
            );
            require!(!ep.is_empty(), Usage, "episode {i} has no observation yet");
        }
        let outputs = self.forward_last(&self.contexts_input(episodes))?;
        episodes
            .iter_mut()
            .enumerate()
            .map(|(b, ep)| select(meta, &outputs, b, ep.selection, &mut ep.rng))
            .collect()
    }

    /// The tokens every window of an `act_batch` is padded to: K with fixed-shape plans (one
    /// plan serves every step), else the longest context.
    fn window_len(&self, episodes: &[EpisodeContext]) -> usize {
        if self.options().fixed_plans {
            self.meta().context
        } else {
            episodes.iter().map(EpisodeContext::len).max().unwrap_or(1)
        }
    }

    /// The contexts as one batch of windows, right-padded to [`Self::window_len`].
    fn contexts_input(&self, episodes: &[EpisodeContext]) -> ForwardInput {
        let meta = self.meta();
        let seq = self.window_len(episodes);
        let mut input = ForwardInput::padded(episodes.len(), seq, meta.obs_dim, meta.action_dim);
        for (b, ep) in episodes.iter().enumerate() {
            ep.write_input(&mut input, b);
        }
        input
    }
}

/// The action of window `p` from [`Policy::forward_last`]'s outputs.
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
            .ok_or_else(|| RuntimeError::Run(format!("output `{name}` is too short")))?;
        Ok(v.iter().map(|&x| f64::from(x)).collect())
    };
    let squash = |u: Vec<f64>| u.into_iter().map(|x| x.tanh() as f32).collect::<Vec<f32>>();
    let action = match meta.head {
        HeadKind::Deterministic => row("action_last", a)?
            .into_iter()
            .map(|x| x as f32)
            .collect(),
        HeadKind::Gaussian => {
            let mean = row("mean_last", a)?;
            match selection {
                ActionSelection::Mode | ActionSelection::ComponentMean => squash(mean),
                ActionSelection::Sample => {
                    let log_std = row("log_std_last", a)?;
                    squash(draw(&mean, &log_std, rng))
                }
            }
        }
        HeadKind::Gmm => {
            let m = meta.modes;
            squash(gmm_action(
                &row("means_last", m * a)?,
                &row("log_stds_last", m * a)?,
                &row("logits_last", m)?,
                selection,
                rng,
            ))
        }
    };
    if let Some(bad) = action.iter().find(|v| !v.is_finite()) {
        fail!(Run, "the policy produced a non-finite action value ({bad})");
    }
    Ok(action)
}

/// The pre-tanh action of a GMM with `logits.len()` components (`means` and `log_stds` are
/// component-major).
fn gmm_action(
    means: &[f64],
    log_stds: &[f64],
    logits: &[f64],
    selection: ActionSelection,
    rng: &mut Rng,
) -> Vec<f64> {
    let a = means.len() / logits.len();
    let k = match selection {
        ActionSelection::Mode => argmax(logits),
        ActionSelection::Sample | ActionSelection::ComponentMean => {
            categorical(logits, rng.uniform())
        }
    };
    let mean = &means[k * a..(k + 1) * a];
    match selection {
        ActionSelection::Sample => draw(mean, &log_stds[k * a..(k + 1) * a], rng),
        ActionSelection::Mode | ActionSelection::ComponentMean => mean.to_vec(),
    }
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

    #[test]
    fn selection_names_round_trip() {
        for rule in ActionSelection::ALL {
            assert_eq!(rule.name().parse::<ActionSelection>().unwrap(), rule);
        }
        let err = "median".parse::<ActionSelection>().unwrap_err().to_string();
        assert!(
            err.contains("median") && err.contains("component-mean"),
            "{err}"
        );
    }

    /// `select` wins over the shorthand; without it the switch picks sampling or the mode.
    #[test]
    fn options_resolve_select_first_then_the_sample_switch() {
        for rule in ActionSelection::ALL {
            for sample in [true, false] {
                assert_eq!(ActionSelection::from_options(Some(rule), sample), rule);
            }
        }
        assert_eq!(
            ActionSelection::from_options(None, true),
            ActionSelection::Sample
        );
        assert_eq!(
            ActionSelection::from_options(None, false),
            ActionSelection::Mode
        );
    }

    /// Two components in one dimension: the second is 3 times as likely and sits at 1.0.
    const MEANS: [f64; 2] = [-1.0, 1.0];
    const LOG_STDS: [f64; 2] = [-3.0, -3.0];
    fn logits() -> [f64; 2] {
        [0.0, (3.0f64).ln()]
    }

    #[test]
    fn component_mean_draws_a_component_and_adds_no_noise() {
        let mut rng = Rng::new(7);
        let mut picks = [0usize; 2];
        for _ in 0..4000 {
            let u = gmm_action(
                &MEANS,
                &LOG_STDS,
                &logits(),
                ActionSelection::ComponentMean,
                &mut rng,
            );
            let k = MEANS
                .iter()
                .position(|&m| m == u[0])
                .expect("exactly a mean");
            picks[k] += 1;
        }
        let share = picks[1] as f64 / 4000.0;
        assert!((share - 0.75).abs() < 0.03, "{picks:?}");
    }

    #[test]
    fn component_mean_takes_the_component_sampling_would_take() {
        for seed in 0..50 {
            let (mut a, mut b) = (Rng::new(seed), Rng::new(seed));
            let sampled = gmm_action(
                &MEANS,
                &LOG_STDS,
                &logits(),
                ActionSelection::Sample,
                &mut a,
            );
            let mean = gmm_action(
                &MEANS,
                &LOG_STDS,
                &logits(),
                ActionSelection::ComponentMean,
                &mut b,
            );
            // The means are 2 apart and the noise's sd is e^-3 ~ 0.05: a draw stays by its mean.
            let nearest = if sampled[0] > 0.0 { 1.0 } else { -1.0 };
            assert_eq!(mean[0], nearest, "seed {seed}: sampled {sampled:?}");
        }
    }

    #[test]
    fn mode_takes_the_most_likely_component_whatever_the_draw() {
        let mut rng = Rng::new(0);
        for _ in 0..20 {
            let u = gmm_action(
                &MEANS,
                &LOG_STDS,
                &logits(),
                ActionSelection::Mode,
                &mut rng,
            );
            assert_eq!(u, vec![1.0]);
        }
        let u = gmm_action(
            &MEANS,
            &LOG_STDS,
            &[2.0, 0.0],
            ActionSelection::Mode,
            &mut rng,
        );
        assert_eq!(u, vec![-1.0]);
    }
}
