//! Evaluation of return-conditioned policies in robosuite, many envs at once.
//!
//! An [`Evaluation`] starts N env workers (the `dtpipe-envs` bridge), rebuilt from the
//! `env_args` recorded in the policy's metadata, and steps every live episode in lockstep: all
//! workers step concurrently, then one batched forward pass of the `dtpipe-runtime` policy
//! chooses every episode's next action. Episodes end on task success or at the horizon; the
//! return-to-go is decremented with the reward spec the training data used. A worker that
//! crashes or hangs is replaced and its episode re-run from its seed.
//!
//! The result is a [`Report`] (`schemas/eval-report.md`): the success rate with a 95% Wilson
//! interval, per-episode rows, throughput and the policy's metadata. A target-return sweep and
//! its figure, and a scripted-controller reference score, are built on the same loop.
//!
//! It does not train or export, and holds no physics: the env facts come from the workers.

pub mod agent;
pub mod evaluate;
pub mod fleet;
pub mod plot;
pub mod report;
pub mod stats;
pub mod target;

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result, bail, ensure};
use dtpipe_core::RewardSpec;
use dtpipe_envs::controllers::Task;
use dtpipe_envs::{EnvSetup, WorkerConfig};
use dtpipe_runtime::{ActionSelection, Policy, PolicyMeta, PolicyOptions};
use serde_json::Value;

pub use agent::{Agent, EpisodeStart, ObsLayout, PolicyAgent, ScriptedAgent};
pub use evaluate::{Batching, EpisodeRow, EvalPlan, Outcome, Progress, eval_seed, evaluate};
#[cfg(feature = "fault-injection")]
pub use fleet::{FaultKind, InjectedFault};
pub use fleet::{FaultPlan, Fleet, FleetConfig};
pub use plot::plot_sweep;
pub use report::{AgentInfo, Report, ReportContext, TargetResult};
pub use stats::wilson_interval;
pub use target::{TargetSpec, parse_sweep};

/// Who acts in the episodes.
#[derive(Debug, Clone)]
pub enum AgentSpec {
    /// An ONNX policy from `dtpipe export-onnx`, conditioned on each of `targets` in turn.
    Policy {
        path: PathBuf,
        selection: ActionSelection,
        targets: Vec<TargetSpec>,
        /// Whose `env_args` build the env (default: the first source's).
        env_source: Option<String>,
    },
    /// The collection controllers at a skill preset (`ph`, `mh-better`, …).
    Scripted { task: Task, skill: String },
}

/// How to run the episodes.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub python: PathBuf,
    pub workers: usize,
    /// Episodes per target return.
    pub episodes: usize,
    /// Run only these episode indices (a shard; see [`report::merge`]).
    pub shard: Option<std::ops::Range<usize>>,
    pub horizon: usize,
    pub seed: u64,
    /// The task the caller expects; an error if the policy's env is another.
    pub task: Option<Task>,
    pub worker_timeout: Duration,
    pub max_retries: usize,
    /// Threads of one policy step.
    pub policy_threads: usize,
    /// When the policy is asked for actions (in lockstep rounds, or as ready); the episodes are
    /// the same under both.
    pub batching: Batching,
    /// Faults to inject (tests of the recovery path; none without the `fault-injection`
    /// feature).
    pub faults: FaultPlan,
}

/// Targets that resolve to the same return run once: on a mixed dataset p0, p25 and p50 are
/// often all 0. The kept entry is the first's, labelled with every name that gave it
/// (`p0=p25=p50`); the order of first appearance is kept.
pub fn merge_equal_targets(targets: Vec<(String, f32)>) -> Vec<(String, f32)> {
    let mut merged: Vec<(String, f32)> = Vec::with_capacity(targets.len());
    for (label, value) in targets {
        match merged
            .iter_mut()
            .find(|(_, v)| v.to_bits() == value.to_bits())
        {
            Some((kept, _)) => {
                kept.push('=');
                kept.push_str(&label);
            }
            None => merged.push((label, value)),
        }
    }
    merged
}

/// The task a robomimic `env_args` builds.
pub fn task_of_env_args(env_args: &Value) -> Result<Task> {
    let name = env_args
        .get("env_name")
        .and_then(Value::as_str)
        .context("the env_args have no `env_name`")?;
    match name {
        "Lift" => Ok(Task::Lift),
        "PickPlaceCan" => Ok(Task::Can),
        other => bail!(
            "dtpipe eval runs robosuite's Lift and PickPlaceCan; the policy's env is `{other}`"
        ),
    }
}

/// The source tag and `env_args` to evaluate `meta`'s policy in: `source`'s, or the first
/// source's (as robomimic's authors evaluate policies trained on combined datasets).
pub fn choose_env_args(meta: &PolicyMeta, source: Option<&str>) -> Result<(String, Value)> {
    let sources = &meta.env_args;
    let tags: Vec<&str> = sources.keys().map(String::as_str).collect();
    let (tag, args) = match source {
        Some(tag) => sources.get_key_value(tag).with_context(|| {
            format!(
                "the policy has no source `{tag}`; its sources are {}",
                tags.join(", ")
            )
        })?,
        None => sources
            .iter()
            .next()
            .context("the policy's metadata lists no env_args")?,
    };
    Ok((tag.clone(), args.clone()))
}

fn worker_config(opts: &EvalOptions) -> WorkerConfig {
    let mut config = WorkerConfig::new(opts.python.clone());
    config.timeout = opts.worker_timeout;
    config
}

/// Runs a whole evaluation and builds its report. `stop` ends it early (the report is then
/// marked incomplete); `progress` is called after every round.
pub fn run(
    spec: &AgentSpec,
    opts: &EvalOptions,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Report> {
    ensure!(opts.workers >= 1, "--workers must be at least 1");
    ensure!(opts.episodes >= 1, "--episodes must be at least 1");
    match spec {
        AgentSpec::Policy {
            path,
            selection,
            targets,
            env_source,
        } => {
            ensure!(
                opts.policy_threads >= 1,
                "--policy-threads must be at least 1"
            );
            let policy = Policy::load_with(
                path,
                PolicyOptions {
                    threads: opts.policy_threads,
                    fixed_plans: true,
                    last_outputs: true,
                },
            )?;
            let meta = policy.meta();
            let (tag, env_args) = choose_env_args(meta, env_source.as_deref())
                .with_context(|| path.display().to_string())?;
            let task = task_of_env_args(&env_args)
                .with_context(|| format!("{} (env_args of source `{tag}`)", path.display()))?;
            if let Some(want) = opts.task
                && want != task
            {
                bail!(
                    "--task {} but {} was trained on `{tag}` data from the {} task",
                    want.name(),
                    path.display(),
                    task.name()
                );
            }
            let reward: RewardSpec = meta.reward;
            ensure!(!targets.is_empty(), "no target return to evaluate");
            let targets = if meta.use_rtg {
                let resolved = targets
                    .iter()
                    .map(|t| Ok((t.to_string(), t.resolve(meta)?)))
                    .collect::<Result<Vec<_>>>()?;
                merge_equal_targets(resolved)
            } else {
                // Behaviour cloning: the graph zeroes its RTG inputs, so every target gives the
                // same episodes. One pass, reported with target `none`.
                ensure!(
                    targets.len() == 1,
                    "{} was trained without returns (use_rtg = false): a sweep of target returns \
                     would run the same episodes {} times",
                    path.display(),
                    targets.len()
                );
                vec![("none".to_owned(), f32::NAN)]
            };
            let fleet = Fleet::start(FleetConfig {
                workers: opts.workers,
                worker: worker_config(opts),
                setup: EnvSetup::EnvArgs(env_args.clone()),
                faults: opts.faults.clone(),
            })?;
            let env = fleet.env();
            let layout =
                ObsLayout::new(meta, &env.obs_keys).with_context(|| path.display().to_string())?;
            ensure!(
                env.action_dim == meta.action_dim,
                "{}: the policy acts in {} dims, the env takes {}",
                path.display(),
                meta.action_dim,
                env.action_dim
            );
            let plan = EvalPlan {
                targets,
                episodes: opts.episodes,
                shard: opts.shard.clone(),
                horizon: opts.horizon,
                seed: opts.seed,
                reward,
                max_retries: opts.max_retries,
                batching: opts.batching,
            };
            let mut agent = PolicyAgent::new(&policy, layout, *selection, opts.workers);
            let outcome = evaluate(&fleet, &mut agent, &plan, stop, progress)?;
            let ctx = ReportContext {
                agent: AgentInfo {
                    kind: "policy".into(),
                    policy: Some(path.display().to_string()),
                    selection: Some(selection.name().into()),
                    skill: None,
                    threads: Some(opts.policy_threads),
                },
                task: task.name().into(),
                env_source: Some(tag),
                env_args: fleet.env().env_args.clone(),
                workers: opts.workers,
                policy: report::policy_json(meta, path),
            };
            Ok(Report::new(ctx, &plan, &outcome))
        }
        AgentSpec::Scripted { task, skill } => {
            if let Some(want) = opts.task {
                ensure!(want == *task, "--task disagrees with the scripted task");
            }
            let mut agent = ScriptedAgent::new(*task, skill, opts.workers)?;
            let fleet = Fleet::start(FleetConfig {
                workers: opts.workers,
                worker: worker_config(opts),
                setup: EnvSetup::Task(task.name().into()),
                faults: opts.faults.clone(),
            })?;
            let plan = EvalPlan {
                targets: vec![("none".into(), f32::NAN)],
                episodes: opts.episodes,
                shard: opts.shard.clone(),
                horizon: opts.horizon,
                seed: opts.seed,
                reward: RewardSpec::default(),
                max_retries: opts.max_retries,
                batching: opts.batching,
            };
            let outcome = evaluate(&fleet, &mut agent, &plan, stop, progress)?;
            let ctx = ReportContext {
                agent: AgentInfo {
                    kind: "scripted".into(),
                    policy: None,
                    selection: None,
                    skill: Some(skill.clone()),
                    threads: None,
                },
                task: task.name().into(),
                env_source: None,
                env_args: fleet.env().env_args.clone(),
                workers: opts.workers,
                policy: Value::Null,
            };
            Ok(Report::new(ctx, &plan, &outcome))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equal_targets_run_once_under_every_name() {
        let targets = vec![
            ("p0".to_owned(), 0.0),
            ("p25".to_owned(), 0.0),
            ("p50".to_owned(), 0.0),
            ("p75".to_owned(), 431.0),
            ("p100".to_owned(), 470.0),
            ("470".to_owned(), 470.0),
        ];
        assert_eq!(
            merge_equal_targets(targets),
            vec![
                ("p0=p25=p50".to_owned(), 0.0),
                ("p75".to_owned(), 431.0),
                ("p100=470".to_owned(), 470.0),
            ]
        );
    }
}
