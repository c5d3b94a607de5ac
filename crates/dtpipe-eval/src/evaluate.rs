//! The evaluation loop: episodes on N env slots, batched in one of two ways ([`Batching`]).
//!
//! - **Lockstep** (the default): each round waits for the step replies of every slot that was
//!   stepped, then asks for every live episode's action at once (one batched forward pass per
//!   round).
//! - **As ready**: the agent is asked for the next actions of whichever episodes have an
//!   observation waiting, as soon as one has, while the other slots go on stepping; the replies
//!   that arrived together form one batch. No env waits for another env's step, but the policy
//!   runs more often on smaller batches, beside the stepping envs: on 2 cores with a `small`
//!   K = 20 policy that is slower than lockstep (README, Evaluation throughput).
//!
//! The two give the same episodes: an episode's env and its sampling are seeded from its own
//! seed, and a policy step's numbers do not depend on which episodes share its batch, so only
//! the batching (and the wall time) differs. A reset is never waited for: a slot whose new
//! episode is still resetting joins the first batch after it is ready.
//!
//! An episode ends at its first success step or at the horizon. Its shaped reward comes from
//! [`RewardTracker`] with the policy's reward spec, the same code that shaped the training
//! data, and is handed to the agent, which subtracts it from the return-to-go.
//!
//! A slot that fails (worker crash, hang, garbage) gets a fresh worker and the episode is
//! re-run from its seed; the episode's row counts the re-runs.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use dtpipe_core::{RewardSpec, RewardTracker};
use dtpipe_envs::Obs;
use dtpipe_envs::collect::EVAL_SEED_START;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, EpisodeStart};
use crate::fleet::{Event, Fleet};

/// The env seed of evaluation episode `episode` under `--seed seed`. Always at least
/// [`EVAL_SEED_START`] (2^31), above every seed `dtpipe collect` uses, so a policy is never
/// evaluated on a start it was trained on; distinct for distinct (seed, episode) pairs with
/// both below 2^32.
pub fn eval_seed(seed: u64, episode: usize) -> u64 {
    let span = u64::MAX - EVAL_SEED_START;
    EVAL_SEED_START + (seed.wrapping_mul(1 << 32).wrapping_add(episode as u64)) % span
}

/// When the agent is asked for actions, and so which episodes share a batch; see the module
/// doc. Both give the same episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Batching {
    /// Wait for every stepped slot's reply, then act for all live episodes at once.
    #[default]
    Lockstep,
    /// Act for whichever episodes have an observation waiting, while the others step.
    AsReady,
}

/// What to run: `episodes` episodes at each target return (the same env seeds for every
/// target, so targets are compared on the same starts).
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// Target returns, each with the label it was asked for (`p95`, `350`).
    pub targets: Vec<(String, f32)>,
    pub episodes: usize,
    /// Run only these episode indices of the `episodes` (one shard of a larger evaluation;
    /// `None`: all). Seeds and sampling follow the index, so shards merge into the whole.
    pub shard: Option<std::ops::Range<usize>>,
    pub horizon: usize,
    pub seed: u64,
    pub reward: RewardSpec,
    /// Re-runs allowed per episode after a worker fault.
    pub max_retries: usize,
    /// When the agent is asked for actions (the episodes are the same under both).
    pub batching: Batching,
}

impl EvalPlan {
    /// The episode indices this run covers.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.shard.clone().unwrap_or(0..self.episodes)
    }

    /// Episodes per target in this run.
    pub fn per_target(&self) -> usize {
        self.range().len()
    }

    pub fn jobs(&self) -> usize {
        self.targets.len() * self.per_target()
    }

    /// The episode index (seed index) of `job`.
    pub fn episode_of(&self, job: usize) -> usize {
        self.range().start + job % self.per_target()
    }

    fn start(&self, job: usize) -> EpisodeStart {
        EpisodeStart {
            job,
            seed: eval_seed(self.seed, self.episode_of(job)),
            target_return: self.targets[job / self.per_target()].1,
        }
    }
}

/// One finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    /// Index among the episodes of its target (the seed index).
    pub episode: usize,
    pub seed: u64,
    pub success: bool,
    /// Actions taken: the 1-based success step for a success, else the horizon.
    pub steps: usize,
    /// The shaped return under the policy's reward spec.
    #[serde(rename = "return")]
    pub episode_return: f32,
    /// The target return the episode was conditioned on (`null` for the scripted agent).
    pub target_rtg: Option<f32>,
    /// The return-to-go after the last reward: `target_rtg − return`.
    pub final_rtg: Option<f32>,
    /// Times the episode was re-run after a worker fault.
    pub retries: usize,
}

/// Counters shown while the evaluation runs.
#[derive(Debug, Clone, Copy, Default)]
pub struct Progress {
    pub done: usize,
    pub total: usize,
    pub successes: usize,
    pub env_steps: u64,
    pub retries: usize,
}

/// What the loop measured.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// By job (target-major); `None` for episodes not finished when the run was stopped.
    pub rows: Vec<Option<EpisodeRow>>,
    /// Every episode finished (false after a stop request).
    pub complete: bool,
    pub wall: Duration,
    pub env_steps: u64,
    /// Time in the agent's `act` (the batched forward pass and its input assembly).
    pub act_time: Duration,
    pub act_calls: u64,
    pub retries: usize,
    pub restarts: usize,
}

struct Running {
    start: EpisodeStart,
    retries: usize,
    steps: usize,
    tracker: RewardTracker,
    episode_return: f32,
}

enum SlotState {
    Idle,
    /// A reset request is out.
    Resetting(Running),
    /// A step request is out.
    Stepping(Running),
    /// Has its observation; waits for the round's actions.
    Ready(Running, Obs),
}

/// Runs `plan` on `fleet` with `agent`. Stops early (with `complete: false`) when `stop` is
/// set; fails when an episode has used up its retries or the agent fails.
pub fn evaluate(
    fleet: &Fleet,
    agent: &mut dyn Agent,
    plan: &EvalPlan,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Outcome> {
    if plan.per_target() == 0 || plan.targets.is_empty() {
        bail!("nothing to evaluate: no episodes or no target returns");
    }
    if plan.range().end > plan.episodes {
        bail!(
            "episodes {}..{} are not among the {} episodes",
            plan.range().start,
            plan.range().end,
            plan.episodes
        );
    }
    if plan.horizon == 0 {
        bail!("the horizon must be at least one step");
    }
    let begun = Instant::now();
    let total = plan.jobs();
    let mut books = Books {
        queue: (0..total).map(|j| (j, 0)).collect(),
        slots: (0..fleet.workers()).map(|_| SlotState::Idle).collect(),
        rows: vec![None; total],
        counters: Progress {
            total,
            ..Progress::default()
        },
    };
    let mut act_time = Duration::ZERO;
    let mut act_calls = 0u64;
    progress(&books.counters);

    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // Idle slots take the next episode.
        for (slot, state) in books.slots.iter_mut().enumerate() {
            if matches!(state, SlotState::Idle)
                && let Some((job, retries)) = books.queue.pop_front()
            {
                let start = plan.start(job);
                fleet.reset(slot, job, start.seed)?;
                *state = SlotState::Resetting(Running {
                    start,
                    retries,
                    steps: 0,
                    tracker: RewardTracker::new(plan.reward),
                    episode_return: 0.0,
                });
            }
        }
        if books.slots.iter().all(|s| matches!(s, SlotState::Idle)) {
            break;
        }

        // Wait for the round: every outstanding step, or (when no slot is stepping) the first
        // finished reset. Then take in whatever else has already arrived.
        let mut stopped = false;
        loop {
            let stepping = books.count(|s| matches!(s, SlotState::Stepping(_)));
            let ready = books.count(|s| matches!(s, SlotState::Ready(..)));
            let resetting = books.count(|s| matches!(s, SlotState::Resetting(_)));
            let act_now = match plan.batching {
                Batching::AsReady => ready > 0,
                Batching::Lockstep => stepping == 0 && ready > 0,
            };
            if act_now || (stepping == 0 && resetting == 0) {
                break;
            }
            if stop.load(Ordering::Relaxed) {
                stopped = true;
                break;
            }
            if let Some(reply) = fleet.recv(Duration::from_millis(100))? {
                books.handle(reply, agent, plan)?;
            }
        }
        if stopped {
            break;
        }
        while let Some(reply) = fleet.try_recv() {
            books.handle(reply, agent, plan)?;
        }
        progress(&books.counters);

        // One batched decision for every episode that has its observation.
        let ready: Vec<usize> = books
            .slots
            .iter()
            .enumerate()
            .filter(|(_, s)| matches!(s, SlotState::Ready(..)))
            .map(|(i, _)| i)
            .collect();
        if ready.is_empty() {
            continue;
        }
        let obs: Vec<&Obs> = ready
            .iter()
            .map(|&i| match &books.slots[i] {
                SlotState::Ready(_, obs) => obs,
                _ => unreachable!("filtered to ready slots"),
            })
            .collect();
        let started = Instant::now();
        let actions = agent.act(&ready, &obs).context("choosing actions")?;
        act_time += started.elapsed();
        act_calls += 1;
        for (&slot, action) in ready.iter().zip(actions) {
            let state = std::mem::replace(&mut books.slots[slot], SlotState::Idle);
            let SlotState::Ready(run, _) = state else {
                unreachable!("filtered to ready slots")
            };
            fleet.step(slot, run.start.job, run.steps, action)?;
            books.slots[slot] = SlotState::Stepping(run);
        }
    }

    let complete = books.rows.iter().all(Option::is_some);
    progress(&books.counters);
    Ok(Outcome {
        rows: books.rows,
        complete,
        wall: begun.elapsed(),
        env_steps: books.counters.env_steps,
        act_time,
        act_calls,
        retries: books.counters.retries,
        restarts: fleet.restarts(),
    })
}

/// The loop's bookkeeping: what each slot is doing, the episodes waiting (job, re-runs so
/// far), the finished rows and the progress counters.
struct Books {
    slots: Vec<SlotState>,
    queue: VecDeque<(usize, usize)>,
    rows: Vec<Option<EpisodeRow>>,
    counters: Progress,
}

impl Books {
    fn count(&self, pred: impl Fn(&SlotState) -> bool) -> usize {
        self.slots.iter().filter(|s| pred(s)).count()
    }

    /// Takes in one reply: a fresh episode becomes ready, a step is booked (and may finish
    /// the episode), a failure re-queues the episode or, out of re-runs, fails the run.
    fn handle(
        &mut self,
        reply: crate::fleet::Reply,
        agent: &mut dyn Agent,
        plan: &EvalPlan,
    ) -> Result<()> {
        let Books {
            slots,
            queue,
            rows,
            counters,
        } = self;
        let slot = reply.slot;
        let state = std::mem::replace(&mut slots[slot], SlotState::Idle);
        let run = match state {
            SlotState::Resetting(run) | SlotState::Stepping(run) if run.start.job == reply.job => {
                run
            }
            _ => bail!(
                "env slot {slot} answered for episode {} it was not running",
                reply.job
            ),
        };
        let event = match reply.outcome {
            Ok(event) => event,
            Err(error) => {
                if run.retries >= plan.max_retries {
                    return Err(error.context(format!(
                        "evaluation episode {} (seed {}) failed {} times; giving up",
                        run.start.job,
                        run.start.seed,
                        run.retries + 1
                    )));
                }
                tracing::warn!(
                    "episode {} (seed {}) is re-run after a worker fault: {error:#}",
                    run.start.job,
                    run.start.seed
                );
                counters.retries += 1;
                // The slot's next request starts a fresh worker; the episode goes first in line.
                queue.push_front((run.start.job, run.retries + 1));
                return Ok(());
            }
        };
        match event {
            Event::Reset { obs, info } => {
                agent
                    .begin(slot, run.start, &obs, &info)
                    .with_context(|| format!("starting evaluation episode {}", run.start.job))?;
                slots[slot] = SlotState::Ready(run, obs);
            }
            Event::Step(step) => {
                let mut run = run;
                run.steps += 1;
                counters.env_steps += 1;
                let reward = run.tracker.step(step.reward as f32, step.success);
                run.episode_return += reward;
                agent.observe(slot, reward)?;
                if step.success || run.steps >= plan.horizon {
                    let conditioned = agent.rtg(slot).is_some();
                    rows[run.start.job] = Some(EpisodeRow {
                        episode: plan.episode_of(run.start.job),
                        seed: run.start.seed,
                        success: step.success,
                        steps: run.steps,
                        episode_return: run.episode_return,
                        target_rtg: conditioned.then_some(run.start.target_return),
                        final_rtg: agent.rtg(slot),
                        retries: run.retries,
                    });
                    counters.done += 1;
                    counters.successes += usize::from(step.success);
                } else {
                    slots[slot] = SlotState::Ready(run, step.obs);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eval_seeds_are_above_collection_seeds_and_distinct() {
        let mut seen = std::collections::HashSet::new();
        for seed in [0u64, 1, 7, u32::MAX as u64] {
            for episode in 0..500 {
                let s = eval_seed(seed, episode);
                assert!(s >= EVAL_SEED_START, "{s}");
                assert!(seen.insert(s), "seed {s} repeated");
            }
        }
        // Huge --seed values wrap but stay in the evaluation range.
        assert!(eval_seed(u64::MAX, 3) >= EVAL_SEED_START);
    }
}
