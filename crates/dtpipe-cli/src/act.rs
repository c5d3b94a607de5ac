//! `dtpipe act`: recorded observation sequences through a policy, the actions out as JSON. For
//! checking another runtime (the Python wheel, a robot's own loop) against this one, and for
//! looking at what a policy does on logged data.

use std::path::PathBuf;

use anyhow::{Context, Result, ensure};
use dtpipe_runtime::{ActionSelection, EpisodeOptions, Policy, PolicyOptions, TargetReturn};
use serde::{Deserialize, Serialize};

#[derive(clap::Args)]
pub struct Args {
    /// The ONNX policy from `dtpipe export-onnx`.
    #[arg(long)]
    policy: PathBuf,
    /// JSON: `{"episodes": [{"obs": [[…], …], "rewards": […], "target": "p95", "seed": 0,
    /// "sample": true}, …]}`; rewards[t] is what the action at step t earned (optional: zeros);
    /// target, seed and sample are optional [default: "p95", 0, true]; `"select": "RULE"`
    /// (`dtpipe eval --select`'s names) chooses the rule instead of `sample`.
    #[arg(long)]
    input: PathBuf,
    /// Where to write `{"actions": [[[…], …], …]}` (one list per episode) [default: stdout].
    #[arg(long)]
    output: Option<PathBuf>,
    /// Threads of one forward pass.
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Input {
    episodes: Vec<EpisodeIn>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EpisodeIn {
    obs: Vec<Vec<f32>>,
    #[serde(default)]
    rewards: Vec<f32>,
    #[serde(default)]
    target: Option<serde_json::Value>,
    #[serde(default)]
    seed: u64,
    #[serde(default = "yes")]
    sample: bool,
    /// `dtpipe eval --select`'s rule by name; overrides `sample`.
    #[serde(default)]
    select: Option<String>,
}

fn yes() -> bool {
    true
}

#[derive(Serialize)]
struct Output {
    actions: Vec<Vec<Vec<f32>>>,
}

/// A target as `dtpipe eval --target-rtg` takes it (`"p95"`, `"350"`) or a JSON number.
fn target_of(value: &Option<serde_json::Value>) -> Result<TargetReturn> {
    Ok(match value {
        None => TargetReturn::default(),
        Some(serde_json::Value::Number(n)) => {
            TargetReturn::Fixed(n.as_f64().context("a target number")? as f32)
        }
        Some(serde_json::Value::String(s)) => dtpipe_eval::TargetSpec::parse(s)?.to_runtime(),
        Some(other) => anyhow::bail!("target {other}: expected \"p<NN>\" or a number"),
    })
}

/// Steps every episode of the input together, one batched step per time index (as `dtpipe
/// eval` does), episodes that have ended dropping out.
pub fn run(args: Args) -> Result<()> {
    let text = std::fs::read_to_string(&args.input)
        .with_context(|| format!("cannot read {}", args.input.display()))?;
    let input: Input = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a valid act input", args.input.display()))?;
    let policy = Policy::load_with(
        &args.policy,
        PolicyOptions {
            threads: args.threads,
            ..PolicyOptions::default()
        },
    )?;
    let mut contexts = Vec::new();
    for (i, e) in input.episodes.iter().enumerate() {
        ensure!(
            e.rewards.is_empty() || e.rewards.len() == e.obs.len(),
            "{}: episode {i}: {} rewards for {} observations",
            args.input.display(),
            e.rewards.len(),
            e.obs.len()
        );
        contexts.push(
            policy
                .episode(EpisodeOptions {
                    target: target_of(&e.target)
                        .with_context(|| format!("{}: episode {i}", args.input.display()))?,
                    selection: ActionSelection::from_options(
                        e.select
                            .as_deref()
                            .map(str::parse)
                            .transpose()
                            .with_context(|| format!("{}: episode {i}", args.input.display()))?,
                        e.sample,
                    ),
                    seed: e.seed,
                })
                .with_context(|| format!("{}: episode {i}", args.input.display()))?,
        );
    }
    let mut actions: Vec<Vec<Vec<f32>>> = vec![Vec::new(); input.episodes.len()];
    let longest = input
        .episodes
        .iter()
        .map(|e| e.obs.len())
        .max()
        .unwrap_or(0);
    for t in 0..longest {
        let live: Vec<usize> = (0..input.episodes.len())
            .filter(|&i| t < input.episodes[i].obs.len())
            .collect();
        let mut batch: Vec<_> = live.iter().map(|&i| contexts[i].clone()).collect();
        let obs: Vec<&[f32]> = live
            .iter()
            .map(|&i| input.episodes[i].obs[t].as_slice())
            .collect();
        let step = policy
            .act_batch(&mut batch, &obs)
            .with_context(|| format!("{}: step {t}", args.input.display()))?;
        for ((&i, mut context), action) in live.iter().zip(batch).zip(step) {
            if let Some(&r) = input.episodes[i].rewards.get(t) {
                context.observe_reward(r)?;
            }
            contexts[i] = context;
            actions[i].push(action);
        }
    }
    let json = serde_json::to_string(&Output { actions })?;
    match &args.output {
        Some(path) => dtpipe_core::write_atomic(path, json.as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))?,
        None => println!("{json}"),
    }
    Ok(())
}
