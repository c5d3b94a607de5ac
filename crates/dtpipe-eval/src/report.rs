//! The evaluation report (`schemas/eval-report.md`): JSON for tools, a table for people.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use dtpipe_core::RewardSpec;
use dtpipe_runtime::PolicyMeta;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::evaluate::{EpisodeRow, EvalPlan, Outcome};
use crate::stats::{Z95, wilson_interval};

pub const REPORT_FORMAT: &str = "dtpipe-eval-report";
/// 2: shards (`episodes_range`, `episodes_total`) and the policy file's sha256.
pub const REPORT_FORMAT_VERSION: u32 = 2;

/// What was evaluated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentInfo {
    /// `policy` or `scripted`.
    pub kind: String,
    /// The policy file, as given.
    pub policy: Option<String>,
    /// `sample` or `mode` (policy only).
    pub selection: Option<String>,
    /// The controller's skill preset (scripted only).
    pub skill: Option<String>,
    /// Threads of one policy step (`PolicyOptions::threads`; policy only).
    pub threads: Option<usize>,
}

/// The episodes run at one target return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetResult {
    /// The target as asked for (`p95`, `350`); `none` for the scripted agent and for a policy
    /// trained without returns.
    pub target: String,
    /// The return-to-go the episodes started from.
    pub target_rtg: Option<f32>,
    pub requested: usize,
    /// Episodes finished (fewer than requested only in an incomplete report).
    pub finished: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// 95% Wilson score interval of the success rate.
    pub success_ci95: [f64; 2],
    pub mean_return: f64,
    /// Over the successful episodes (`null` when none succeeded).
    pub mean_steps_to_success: Option<f64>,
    pub episodes: Vec<EpisodeRow>,
}

impl TargetResult {
    pub fn new(
        target: String,
        target_rtg: Option<f32>,
        requested: usize,
        episodes: Vec<EpisodeRow>,
    ) -> Self {
        let finished = episodes.len();
        let successes = episodes.iter().filter(|e| e.success).count();
        let mean = |xs: &mut dyn Iterator<Item = f64>| {
            let (sum, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
            (n > 0).then(|| sum / n as f64)
        };
        Self {
            target,
            target_rtg,
            requested,
            finished,
            successes,
            success_rate: if finished > 0 {
                successes as f64 / finished as f64
            } else {
                0.0
            },
            success_ci95: wilson_interval(successes, finished, Z95),
            mean_return: mean(&mut episodes.iter().map(|e| f64::from(e.episode_return)))
                .unwrap_or(0.0),
            mean_steps_to_success: mean(
                &mut episodes
                    .iter()
                    .filter(|e| e.success)
                    .map(|e| e.steps as f64),
            ),
            episodes,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Throughput {
    pub wall_s: f64,
    pub env_steps: u64,
    pub env_steps_per_s: f64,
    /// Mean time of one policy step: a batched forward pass over every live episode, with
    /// its input assembly and action sampling.
    pub policy_ms_per_step: f64,
    /// Share of wall time spent in policy steps.
    pub policy_share: f64,
    /// The machines that measured these numbers ([`dtpipe_core::machine::this_machine`]; a
    /// merged report's shards may have run on several); absent from reports written before
    /// dtpipe recorded them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub machines: Vec<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Faults {
    /// Episodes re-run after a worker fault.
    pub retries: usize,
    /// Workers started to replace a failed one.
    pub restarts: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub format: String,
    pub format_version: u32,
    /// False when the run was stopped early: then only finished episodes are listed.
    pub complete: bool,
    pub dtpipe_version: String,
    pub agent: AgentInfo,
    pub task: String,
    /// Whose `env_args` built the env (a source tag of the policy's dataset).
    pub env_source: Option<String>,
    pub env_args: Value,
    pub horizon: usize,
    pub seed: u64,
    /// `[first, end)` of the episode indices when this report is one shard of an evaluation of
    /// `episodes_total` episodes (`dtpipe eval --episodes-range`); absent for a whole one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes_range: Option<[usize; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes_total: Option<usize>,
    pub workers: usize,
    pub reward: RewardSpec,
    /// One entry per target return evaluated (exactly one without a sweep).
    pub results: Vec<TargetResult>,
    pub throughput: Throughput,
    pub faults: Faults,
    /// The policy's metadata (null for the scripted agent).
    pub policy: Value,
}

/// The parts of a report that describe the set-up rather than the outcome.
pub struct ReportContext {
    pub agent: AgentInfo,
    pub task: String,
    pub env_source: Option<String>,
    pub env_args: Value,
    pub workers: usize,
    pub policy: Value,
}

impl Report {
    pub fn new(ctx: ReportContext, plan: &EvalPlan, outcome: &Outcome) -> Self {
        let results = plan
            .targets
            .iter()
            .enumerate()
            .map(|(t, (label, value))| {
                let per = plan.per_target();
                let rows: Vec<EpisodeRow> = outcome.rows[t * per..(t + 1) * per]
                    .iter()
                    .flatten()
                    .cloned()
                    .collect();
                TargetResult::new(
                    label.clone(),
                    // NaN: the agent conditions on no return (scripted, behaviour cloning).
                    value.is_finite().then_some(*value),
                    per,
                    rows,
                )
            })
            .collect();
        let wall_s = outcome.wall.as_secs_f64();
        let act_s = outcome.act_time.as_secs_f64();
        Self {
            format: REPORT_FORMAT.into(),
            format_version: REPORT_FORMAT_VERSION,
            complete: outcome.complete,
            dtpipe_version: env!("CARGO_PKG_VERSION").into(),
            agent: ctx.agent,
            task: ctx.task,
            env_source: ctx.env_source,
            env_args: ctx.env_args,
            horizon: plan.horizon,
            seed: plan.seed,
            episodes_range: plan.shard.as_ref().map(|r| [r.start, r.end]),
            episodes_total: plan.shard.as_ref().map(|_| plan.episodes),
            workers: ctx.workers,
            reward: plan.reward,
            results,
            throughput: Throughput {
                wall_s,
                env_steps: outcome.env_steps,
                env_steps_per_s: if wall_s > 0.0 {
                    outcome.env_steps as f64 / wall_s
                } else {
                    0.0
                },
                policy_ms_per_step: if outcome.act_calls > 0 {
                    1e3 * act_s / outcome.act_calls as f64
                } else {
                    0.0
                },
                policy_share: if wall_s > 0.0 { act_s / wall_s } else { 0.0 },
                machines: vec![dtpipe_core::machine::this_machine().to_string()],
            },
            faults: Faults {
                retries: outcome.retries,
                restarts: outcome.restarts,
            },
            policy: ctx.policy,
        }
    }

    /// Writes the report as pretty JSON to a temporary name, then renames it to `path`.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).context("serialising the report")?;
        Ok(dtpipe_core::write_atomic(
            path,
            format!("{text}\n").as_bytes(),
        )?)
    }

    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text)
            .with_context(|| format!("{} is not a dtpipe eval report", path.display()))
    }

    /// The console table: one line per target return.
    pub fn table(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "{:>8} {:>9} {:>9} {:>8} {:>15} {:>11} {:>13}",
            "target", "RTG", "success", "rate", "95% CI", "mean ret", "steps to succ"
        );
        for r in &self.results {
            let _ = writeln!(
                out,
                "{:>8} {:>9} {:>9} {:>7.1}% {:>15} {:>11.1} {:>13}",
                r.target,
                r.target_rtg.map_or("-".into(), |v| format!("{v:.1}")),
                format!("{}/{}", r.successes, r.finished),
                100.0 * r.success_rate,
                format!(
                    "[{:.1}, {:.1}]%",
                    100.0 * r.success_ci95[0],
                    100.0 * r.success_ci95[1]
                ),
                r.mean_return,
                r.mean_steps_to_success
                    .map_or("-".into(), |s| format!("{s:.1}"))
            );
        }
        let t = &self.throughput;
        let _ = writeln!(
            out,
            "{} env steps in {:.1} s ({:.0} steps/s, {} workers); policy {:.2} ms/step, {:.1}% of \
             wall time; {} episode re-runs, {} worker restarts{}{}",
            t.env_steps,
            t.wall_s,
            t.env_steps_per_s,
            self.workers,
            t.policy_ms_per_step,
            100.0 * t.policy_share,
            self.faults.retries,
            self.faults.restarts,
            if t.machines.is_empty() {
                String::new()
            } else {
                format!("; on {}", t.machines.join(" and "))
            },
            if self.complete {
                ""
            } else {
                "; INCOMPLETE (stopped early)"
            }
        );
        out
    }
}

/// The reports of the shards of one evaluation (`dtpipe eval --episodes-range`) as the report
/// one run of all its episodes would have written: the same rows in episode order, the same
/// rates and intervals. The throughput and fault counts sum over the shards (wall time and env
/// steps add up; the rate is the sum of the shards' rates, as when they run side by side); the
/// worker count is the shards' total. Refused: incomplete shards, shards of different
/// policies, targets, envs, seeds, horizons or reward specs, and shards that overlap or leave
/// episodes out. `names` label the reports in errors.
pub fn merge(reports: &[Report], names: &[String]) -> Result<Report> {
    use anyhow::{bail, ensure};
    ensure!(!reports.is_empty(), "nothing to merge");
    ensure!(reports.len() == names.len(), "one name per report");
    let first = &reports[0];
    // What must be equal: everything that describes the evaluation rather than its outcome.
    let identity = |r: &Report| -> Value {
        let mut policy = r.policy.clone();
        if let Some(p) = policy.as_object_mut() {
            p.remove("path");
        }
        let targets: Vec<Value> = r
            .results
            .iter()
            .map(|t| json!([t.target, t.target_rtg]))
            .collect();
        json!({
            "agent": [r.agent.kind, r.agent.selection, r.agent.skill],
            "policy": policy,
            "task": r.task,
            "env_source": r.env_source,
            "env_args": r.env_args,
            "horizon": r.horizon,
            "seed": r.seed,
            "reward": r.reward,
            "targets": targets,
            "episodes_total": r.episodes_total,
        })
    };
    let want = identity(first);
    for (r, name) in reports.iter().zip(names) {
        ensure!(
            r.format == REPORT_FORMAT,
            "{name}: not a dtpipe eval report"
        );
        ensure!(
            r.format_version == REPORT_FORMAT_VERSION,
            "{name}: report format v{} (this dtpipe merges v{REPORT_FORMAT_VERSION}; rerun that \
             shard)",
            r.format_version
        );
        ensure!(
            r.complete,
            "{name}: an incomplete report (the shard was stopped early)"
        );
        let got = identity(r);
        if got != want {
            let differs: Vec<&str> = want
                .as_object()
                .expect("an object")
                .iter()
                .filter(|(k, v)| got.get(k.as_str()) != Some(v))
                .map(|(k, _)| k.as_str())
                .collect();
            bail!(
                "{name} is not a shard of the same evaluation as {}: its {} differ",
                names[0],
                differs.join(", ")
            );
        }
    }
    // The shards must tile 0..total.
    let total = first.episodes_total.unwrap_or(first.results[0].requested);
    let mut ranges: Vec<([usize; 2], &str)> = reports
        .iter()
        .zip(names)
        .map(|(r, n)| {
            (
                r.episodes_range.unwrap_or([0, r.results[0].requested]),
                n.as_str(),
            )
        })
        .collect();
    ranges.sort();
    let mut next = 0;
    for ([a, b], name) in &ranges {
        if *a < next {
            bail!("{name} covers episodes {a}..{b}, which overlap another shard's (up to {next})");
        }
        if *a > next {
            bail!("episodes {next}..{a} are in no shard (next is {name}, from {a})");
        }
        next = *b;
    }
    if next != total {
        bail!("episodes {next}..{total} of the {total} are in no shard");
    }
    let results = (0..first.results.len())
        .map(|t| {
            let mut rows: Vec<EpisodeRow> = reports
                .iter()
                .flat_map(|r| r.results[t].episodes.iter().cloned())
                .collect();
            rows.sort_by_key(|e| e.episode);
            let head = &first.results[t];
            TargetResult::new(head.target.clone(), head.target_rtg, total, rows)
        })
        .collect();
    let sum = |f: &dyn Fn(&Report) -> f64| reports.iter().map(f).sum::<f64>();
    let wall_s = sum(&|r| r.throughput.wall_s);
    let env_steps = reports.iter().map(|r| r.throughput.env_steps).sum();
    let policy_s = sum(&|r| r.throughput.policy_share * r.throughput.wall_s);
    let act_calls = sum(&|r| {
        let t = &r.throughput;
        if t.policy_ms_per_step > 0.0 {
            1e3 * t.policy_share * t.wall_s / t.policy_ms_per_step
        } else {
            0.0
        }
    });
    Ok(Report {
        episodes_range: None,
        episodes_total: None,
        workers: reports.iter().map(|r| r.workers).sum(),
        results,
        throughput: Throughput {
            wall_s,
            env_steps,
            env_steps_per_s: sum(&|r| r.throughput.env_steps_per_s),
            policy_ms_per_step: if act_calls > 0.0 {
                1e3 * policy_s / act_calls
            } else {
                0.0
            },
            policy_share: if wall_s > 0.0 { policy_s / wall_s } else { 0.0 },
            machines: reports
                .iter()
                .flat_map(|r| r.throughput.machines.iter().cloned())
                .collect::<std::collections::BTreeSet<_>>()
                .into_iter()
                .collect(),
        },
        faults: Faults {
            retries: reports.iter().map(|r| r.faults.retries).sum(),
            restarts: reports.iter().map(|r| r.faults.restarts).sum(),
        },
        ..first.clone()
    })
}

/// The policy's metadata as report JSON.
pub fn policy_json(meta: &PolicyMeta, path: &Path) -> Value {
    json!({
        "path": path.display().to_string(),
        "sha256": sha256_of(path),
        "dtpipe_version": meta.dtpipe_version,
        "trained_with": meta.trained_with,
        "method": meta.method,
        "obs_keys": meta.obs_keys,
        "obs_dim": meta.obs_dim,
        "action_dim": meta.action_dim,
        "context": meta.context,
        "head": meta.head.name(),
        "modes": meta.modes,
        "prev_action": meta.prev_action,
        "target_returns": meta.target_returns.iter().map(|&v| shortest(v)).collect::<Vec<_>>(),
        "reward": meta.reward,
        "env_args": meta.env_args,
        "schedule": meta.schedule,
        "manifest_sha256": meta.manifest_sha256,
        "opset": meta.opset,
    })
}

/// The policy file's sha256 (what tells two checkpoints of one run apart; `null` if unreadable).
fn sha256_of(path: &Path) -> Value {
    use sha2::{Digest, Sha256};
    match std::fs::read(path) {
        Ok(bytes) => Value::String(
            Sha256::digest(&bytes)
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect(),
        ),
        Err(_) => Value::Null,
    }
}

/// An f32 as the f64 with the same shortest decimal form (469.7, not 469.70001220703125), so
/// the report's numbers read like the metadata's and the rows' f32 fields.
fn shortest(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(f64::from(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(episode: usize, success: bool, steps: usize, ret: f32) -> EpisodeRow {
        EpisodeRow {
            episode,
            seed: 1 << 31,
            success,
            steps,
            episode_return: ret,
            target_rtg: Some(400.0),
            final_rtg: Some(400.0 - ret),
            retries: 0,
        }
    }

    #[test]
    fn a_target_result_summarises_its_rows() {
        let rows = vec![
            row(0, true, 40, 460.0),
            row(1, false, 200, 0.0),
            row(2, true, 60, 440.0),
            row(3, false, 200, 0.0),
        ];
        let r = TargetResult::new("p95".into(), Some(400.0), 4, rows);
        assert_eq!((r.finished, r.successes), (4, 2));
        assert_eq!(r.success_rate, 0.5);
        assert_eq!(r.mean_return, 225.0);
        assert_eq!(r.mean_steps_to_success, Some(50.0));
        assert_eq!(r.success_ci95, wilson_interval(2, 4, Z95));
        let none = TargetResult::new("p95".into(), Some(400.0), 4, vec![row(0, false, 200, 0.0)]);
        assert_eq!(none.mean_steps_to_success, None);
        assert_eq!(none.requested, 4);
    }
}
