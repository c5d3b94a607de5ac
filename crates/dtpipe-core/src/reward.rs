//! Reward shaping (the seed's semi-sparse success bonus) and returns-to-go.
//!
//! The same [`RewardTracker`] shapes rewards offline (building a dataset from stored rewards) and
//! online (decrementing the target return during evaluation), so the two cannot drift apart.

use serde::{Deserialize, Serialize};

/// Which reward a dataset is built with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardKind {
    /// The seed's semi-sparse reward: a bonus of `max(H - s, 0)` at the first success step `s`
    /// (1-based), so faster successes have higher returns.
    SemiSparse,
    /// 1 at the first success step, 0 elsewhere: the return says only whether the demo succeeded.
    Sparse,
    /// The rewards as stored in the file, unchanged.
    Stored,
}

/// What marks a step as successful.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SuccessSignal {
    /// The task's sparse reward is >= 1 (robomimic's `rewards`). The right choice.
    Rewards,
    /// The `dones` flag. With robomimic's done-at-end flags this also marks the last step of a
    /// failed demo; it reproduces the seed authors' code and is only useful to compare with it.
    Dones,
}

/// How the semi-sparse bonus combines with the env reward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BonusMode {
    /// The bonus is the reward at the success step; rewards after it are zero (the authors' code).
    Replace,
    /// The bonus is added to the env reward at the success step (the paper's equation).
    Add,
}

/// The full reward specification, recorded in every manifest and policy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RewardSpec {
    pub kind: RewardKind,
    pub success_signal: SuccessSignal,
    /// `H` in the bonus `max(H - s, 0)`.
    pub bonus_horizon: u32,
    pub bonus_mode: BonusMode,
}

impl Default for RewardSpec {
    fn default() -> Self {
        Self {
            kind: RewardKind::SemiSparse,
            success_signal: SuccessSignal::Rewards,
            bonus_horizon: 500,
            bonus_mode: BonusMode::Replace,
        }
    }
}

impl RewardSpec {
    /// Whether a stored step counts as a success under this spec's signal.
    pub fn is_success(&self, env_reward: f32, done: bool) -> bool {
        match self.success_signal {
            SuccessSignal::Rewards => env_reward >= 1.0,
            SuccessSignal::Dones => done,
        }
    }

    /// The bonus for succeeding at 1-based step `step`.
    pub fn bonus(&self, step: usize) -> f32 {
        (self.bonus_horizon as f32 - step as f32).max(0.0)
    }

    /// Shapes a stored episode: per-step rewards, returns-to-go and success flags.
    pub fn shape(&self, env_rewards: &[f32], dones: &[bool]) -> ShapedEpisode {
        assert_eq!(
            env_rewards.len(),
            dones.len(),
            "rewards and dones differ in length"
        );
        let mut tracker = RewardTracker::new(*self);
        let mut reward = Vec::with_capacity(env_rewards.len());
        let mut success = Vec::with_capacity(env_rewards.len());
        for (&r, &d) in env_rewards.iter().zip(dones) {
            let s = self.is_success(r, d);
            success.push(s);
            reward.push(tracker.step(r, s));
        }
        let rtg = return_to_go(&reward);
        ShapedEpisode {
            reward,
            rtg,
            success,
            success_step: tracker.success_step(),
        }
    }
}

/// Shapes rewards one step at a time; what evaluation uses to decrement the target return.
#[derive(Debug, Clone)]
pub struct RewardTracker {
    spec: RewardSpec,
    steps: usize,
    success_step: Option<usize>,
}

impl RewardTracker {
    pub fn new(spec: RewardSpec) -> Self {
        Self {
            spec,
            steps: 0,
            success_step: None,
        }
    }

    /// The shaped reward of the next step, given its env reward and whether it is a success.
    pub fn step(&mut self, env_reward: f32, success: bool) -> f32 {
        self.steps += 1;
        let first_success = success && self.success_step.is_none();
        let after_success = self.success_step.is_some();
        if first_success {
            self.success_step = Some(self.steps - 1);
        }
        match self.spec.kind {
            RewardKind::Stored => env_reward,
            RewardKind::Sparse => f32::from(u8::from(first_success)),
            RewardKind::SemiSparse => match (self.spec.bonus_mode, first_success, after_success) {
                (BonusMode::Replace, true, _) => self.spec.bonus(self.steps),
                (BonusMode::Replace, false, true) => 0.0,
                (BonusMode::Add, true, _) => env_reward + self.spec.bonus(self.steps),
                _ => env_reward,
            },
        }
    }

    /// The 0-based index of the first success step so far.
    pub fn success_step(&self) -> Option<usize> {
        self.success_step
    }
}

/// An episode's shaped rewards.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapedEpisode {
    pub reward: Vec<f32>,
    /// Return-to-go: `rtg[t] = sum(reward[t..])`.
    pub rtg: Vec<f32>,
    /// The success signal at each step.
    pub success: Vec<bool>,
    /// 0-based index of the first success step, if the episode succeeded.
    pub success_step: Option<usize>,
}

impl ShapedEpisode {
    /// The episode's return: its return-to-go at t = 0.
    pub fn episode_return(&self) -> f32 {
        self.rtg.first().copied().unwrap_or(0.0)
    }
}

/// The reverse cumulative sum of `rewards`, accumulated in f64.
pub fn return_to_go(rewards: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0f32; rewards.len()];
    let mut acc = 0.0f64;
    for (o, &r) in out.iter_mut().zip(rewards).rev() {
        acc += f64::from(r);
        *o = acc as f32;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sparse(len: usize, success_from: Option<usize>) -> (Vec<f32>, Vec<bool>) {
        let rewards = (0..len)
            .map(|t| f32::from(u8::from(success_from.is_some_and(|s| t >= s))))
            .collect();
        // robomimic's done_mode 2: done at success steps and at the last step.
        let dones = (0..len)
            .map(|t| success_from.is_some_and(|s| t >= s) || t + 1 == len)
            .collect();
        (rewards, dones)
    }

    #[test]
    fn semi_sparse_replace_puts_the_bonus_at_the_first_success() {
        let (r, d) = sparse(50, Some(40));
        let shaped = RewardSpec::default().shape(&r, &d);
        // 0-based index 40 is the 41st step: bonus 500 - 41.
        assert_eq!(shaped.success_step, Some(40));
        assert_eq!(shaped.reward[40], 459.0);
        assert!(
            shaped
                .reward
                .iter()
                .enumerate()
                .all(|(t, &x)| t == 40 || x == 0.0)
        );
        assert_eq!(shaped.rtg[0], 459.0);
        assert_eq!(shaped.rtg[40], 459.0);
        assert_eq!(shaped.rtg[41], 0.0);
    }

    #[test]
    fn semi_sparse_add_keeps_the_env_reward() {
        let (r, d) = sparse(50, Some(40));
        let spec = RewardSpec {
            bonus_mode: BonusMode::Add,
            ..RewardSpec::default()
        };
        let shaped = spec.shape(&r, &d);
        assert_eq!(shaped.reward[40], 460.0);
        assert_eq!(shaped.reward[41], 1.0);
        assert_eq!(shaped.episode_return(), 459.0 + 10.0);
    }

    #[test]
    fn a_failed_demo_gets_no_bonus_even_though_its_last_step_is_done() {
        let (r, d) = sparse(150, None);
        let shaped = RewardSpec::default().shape(&r, &d);
        assert_eq!(shaped.success_step, None);
        assert_eq!(shaped.episode_return(), 0.0);
        // The authors' done-based signal does give it a bonus: 500 - 150.
        let dones = RewardSpec {
            success_signal: SuccessSignal::Dones,
            ..RewardSpec::default()
        };
        assert_eq!(dones.shape(&r, &d).episode_return(), 350.0);
    }

    #[test]
    fn bonus_is_never_negative() {
        let (r, d) = sparse(700, Some(600));
        assert_eq!(RewardSpec::default().shape(&r, &d).episode_return(), 0.0);
    }

    #[test]
    fn sparse_and_stored() {
        let (r, d) = sparse(10, Some(7));
        let spec = RewardSpec {
            kind: RewardKind::Sparse,
            ..RewardSpec::default()
        };
        assert_eq!(
            spec.shape(&r, &d).rtg,
            [1., 1., 1., 1., 1., 1., 1., 1., 0., 0.]
        );
        let spec = RewardSpec {
            kind: RewardKind::Stored,
            ..RewardSpec::default()
        };
        assert_eq!(spec.shape(&r, &d).reward, r);
        assert_eq!(spec.shape(&r, &d).episode_return(), 3.0);
    }

    proptest! {
        #[test]
        fn rtg_is_the_reverse_cumulative_sum(rewards in prop::collection::vec(-10.0f32..10.0, 0..60)) {
            let rtg = return_to_go(&rewards);
            for t in 0..rewards.len() {
                let direct: f64 = rewards[t..].iter().map(|&x| f64::from(x)).sum();
                prop_assert!((f64::from(rtg[t]) - direct).abs() < 1e-3);
            }
        }

        #[test]
        fn online_tracker_matches_offline_shaping(len in 1usize..80, success in proptest::option::of(0usize..80)) {
            let (r, d) = sparse(len, success.filter(|&s| s < len));
            let spec = RewardSpec::default();
            let shaped = spec.shape(&r, &d);
            let mut tracker = RewardTracker::new(spec);
            let online: Vec<f32> = r.iter().zip(&d).map(|(&x, &dn)| tracker.step(x, spec.is_success(x, dn))).collect();
            prop_assert_eq!(online, shaped.reward);
        }
    }
}
