//! `dtpipe eval`: a policy (or the scripted controllers) in robosuite, N envs at once.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use clap::ValueEnum;
use dtpipe_envs::controllers::Task;
use dtpipe_eval::{AgentSpec, EvalOptions, Progress, TargetSpec, parse_sweep};
use dtpipe_runtime::ActionSelection;
use indicatif::{ProgressBar, ProgressStyle};

#[derive(clap::Args)]
pub struct Args {
    /// The ONNX policy from `dtpipe export-onnx`. Required unless --scripted or --merge.
    #[arg(long, required_unless_present_any = ["scripted", "merge"])]
    policy: Option<PathBuf>,
    /// Evaluate the scripted collection controllers instead of a policy: the env's reference
    /// score. Needs --task.
    #[arg(long, conflicts_with_all = ["policy", "target_rtg", "sweep_rtg", "sample", "mode", "select", "env_source"], requires = "task")]
    scripted: bool,
    /// The scripted controller's skill preset: ph, mh-better, mh-okay, mh-worse, mg-1 … mg-4.
    #[arg(long, default_value = "ph", requires = "scripted")]
    skill: String,
    /// The task. With a policy, a check: the env is rebuilt from the policy's recorded
    /// env_args, and a different task there is an error [default: the policy's]. Required with
    /// --scripted.
    #[arg(long, value_enum)]
    task: Option<TaskArg>,
    /// Episodes (per target return).
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Run only episodes A..B of the --episodes (A inclusive, B exclusive): one shard of an
    /// evaluation, merged later with --merge. Seeds follow the episode index, so the shards'
    /// episodes are the whole run's [default: all].
    #[arg(long, value_name = "A:B", value_parser = parse_range)]
    episodes_range: Option<std::ops::Range<usize>>,
    /// Instead of evaluating: merge these shard reports into --report, the report one run of
    /// all their episodes would have written (refused unless they are shards of one
    /// evaluation that together cover every episode once) [default: none: evaluate].
    #[arg(long, num_args = 1.., value_name = "REPORT", conflicts_with_all = ["policy", "scripted", "episodes_range", "sweep_rtg"])]
    merge: Vec<PathBuf>,
    /// Env worker processes stepped concurrently (each ~750 MB).
    #[arg(long, default_value_t = 8)]
    workers: usize,
    /// Most actions per episode; an episode also ends at its first success.
    #[arg(long, default_value_t = 200)]
    horizon: usize,
    /// The target return the policy is conditioned on: p<NN>, a percentile of the training
    /// returns recorded in the policy, or a number.
    #[arg(long, default_value = "p95")]
    target_rtg: String,
    /// Evaluate a range of target returns instead, FROM:TO:N (e.g. p20:p100:9 or 0:500:6),
    /// each on the same env seeds, and draw achieved return and success rate against target
    /// [default: none: one target, --target-rtg].
    #[arg(long, conflicts_with = "target_rtg")]
    sweep_rtg: Option<String>,
    /// How an action is chosen from the head's distribution: `sample` draws from it (the
    /// default); `mode` takes the mean of the most likely component; `component-mean` draws a
    /// component by its weight and takes its mean (robomimic's GMM evaluation).
    #[arg(long, value_name = "RULE", conflicts_with_all = ["sample", "mode"])]
    select: Option<ActionSelection>,
    /// Shorthand for --select sample.
    #[arg(long, conflicts_with = "mode")]
    sample: bool,
    /// Shorthand for --select mode.
    #[arg(long)]
    mode: bool,
    /// Seed of the evaluation's env starts (all at or above 2^31, never a collection seed).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Which of the policy's data sources' env_args build the env (default: the first).
    #[arg(long)]
    env_source: Option<String>,
    /// The JSON report (schemas/eval-report.md), written to a temporary name and renamed.
    #[arg(long)]
    report: PathBuf,
    /// The sweep figure (default: the report's path with .png).
    #[arg(long, requires = "sweep_rtg")]
    plot: Option<PathBuf>,
    /// Replace an existing report.
    #[arg(long)]
    overwrite: bool,
    /// Python with dtpipe_sim and robosuite (default: $DTPIPE_PYTHON, else the set-up's .venv).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Seconds to wait for any one worker answer before the worker counts as hung.
    #[arg(long, default_value_t = 60.0)]
    timeout: f64,
    /// Re-runs allowed per episode after worker faults.
    #[arg(long, default_value_t = 3)]
    max_retries: usize,
    /// Threads of one policy step: its batch of episodes runs in that many parts at once.
    #[arg(long, default_value_t = 2)]
    policy_threads: usize,
    /// When the policy is asked for actions: lockstep (one batch per round, after every
    /// worker's step) or as-ready (for whichever episodes have an observation, while the other
    /// workers step on). The episodes are the same under both; only wall time differs.
    #[arg(long, value_enum, default_value_t = BatchingArg::Lockstep)]
    batching: BatchingArg,
}

#[derive(Clone, Copy, ValueEnum)]
enum BatchingArg {
    Lockstep,
    AsReady,
}

impl From<BatchingArg> for dtpipe_eval::Batching {
    fn from(s: BatchingArg) -> Self {
        match s {
            BatchingArg::AsReady => dtpipe_eval::Batching::AsReady,
            BatchingArg::Lockstep => dtpipe_eval::Batching::Lockstep,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum TaskArg {
    Lift,
    Can,
}

impl From<TaskArg> for Task {
    fn from(t: TaskArg) -> Self {
        match t {
            TaskArg::Lift => Task::Lift,
            TaskArg::Can => Task::Can,
        }
    }
}

/// `A:B` with A < B.
fn parse_range(text: &str) -> Result<std::ops::Range<usize>, String> {
    let (a, b) = text
        .split_once(':')
        .ok_or_else(|| format!("`{text}`: expected A:B (e.g. 0:100)"))?;
    let parse = |s: &str| {
        s.trim()
            .parse::<usize>()
            .map_err(|_| format!("`{text}`: `{s}` is not a whole number"))
    };
    let (a, b) = (parse(a)?, parse(b)?);
    if a >= b {
        return Err(format!("`{text}`: the range is empty (A must be below B)"));
    }
    Ok(a..b)
}

fn merge(args: &Args) -> Result<()> {
    let reports = args
        .merge
        .iter()
        .map(|p| dtpipe_eval::Report::read(p))
        .collect::<Result<Vec<_>>>()?;
    let names: Vec<String> = args.merge.iter().map(|p| p.display().to_string()).collect();
    let merged = dtpipe_eval::report::merge(&reports, &names)?;
    merged.write(&args.report)?;
    print!("{}", merged.table());
    println!(
        "report: {} (merged from {} shards)",
        args.report.display(),
        reports.len()
    );
    Ok(())
}

pub fn run(args: Args) -> Result<()> {
    ensure!(
        args.timeout.is_finite() && args.timeout > 0.0,
        "--timeout must be a positive number of seconds"
    );
    if args.report.exists() && !args.overwrite {
        bail!(
            "{} already exists (pass --overwrite to replace it)",
            args.report.display()
        );
    }
    if let Some(parent) = args.report.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    if !args.merge.is_empty() {
        return merge(&args);
    }
    if let Some(range) = &args.episodes_range {
        ensure!(
            range.end <= args.episodes,
            "--episodes-range {}:{} goes past --episodes {}",
            range.start,
            range.end,
            args.episodes
        );
    }
    let plot_path = args.sweep_rtg.as_ref().map(|_| {
        args.plot
            .clone()
            .unwrap_or_else(|| args.report.with_extension("png"))
    });
    let spec = match (&args.policy, args.scripted) {
        (_, true) => AgentSpec::Scripted {
            task: args.task.expect("clap requires --task").into(),
            skill: args.skill.clone(),
        },
        (Some(path), false) => {
            let targets = match &args.sweep_rtg {
                Some(sweep) => parse_sweep(sweep)?,
                None => vec![TargetSpec::parse(&args.target_rtg)?],
            };
            AgentSpec::Policy {
                path: path.clone(),
                selection: ActionSelection::from_options(args.select, !args.mode),
                targets,
                env_source: args.env_source.clone(),
            }
        }
        (None, false) => bail!("--policy or --scripted is required"),
    };
    let python = dtpipe_envs::find_python(args.python.as_deref())?;
    let opts = EvalOptions {
        python,
        workers: args.workers,
        episodes: args.episodes,
        shard: args.episodes_range.clone(),
        horizon: args.horizon,
        seed: args.seed,
        task: args.task.map(Task::from),
        worker_timeout: Duration::from_secs_f64(args.timeout),
        max_retries: args.max_retries,
        policy_threads: args.policy_threads,
        batching: args.batching.into(),
        faults: Default::default(),
    };

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                eprintln!("\nsecond interrupt: exiting without a report");
                std::process::exit(130);
            }
            eprintln!("\ninterrupt: writing a partial report (again to quit now)");
        })
        .context("cannot install the Ctrl-C handler")?;
    }

    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes {msg}")
            .expect("a valid template"),
    );
    let started = Instant::now();
    let mut on_progress = |p: &Progress| {
        bar.set_length(p.total as u64);
        bar.set_position(p.done as u64);
        bar.set_message(format!(
            "successes {}, {:.0} env steps/s{}",
            p.successes,
            p.env_steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
            if p.retries > 0 {
                format!(", {} re-runs", p.retries)
            } else {
                String::new()
            }
        ));
    };
    let report = dtpipe_eval::run(&spec, &opts, &stop, &mut on_progress);
    bar.finish_and_clear();
    let report = report?;
    report.write(&args.report)?;
    print!("{}", report.table());
    println!("report: {}", args.report.display());
    if let Some(plot) = &plot_path {
        let title = format!(
            "{}: return conditioning, {} episodes per target",
            report.task, args.episodes
        );
        match dtpipe_eval::plot_sweep(&report, plot, &title) {
            Ok(()) => println!("figure: {}", plot.display()),
            Err(e) if !report.complete => eprintln!("no figure: {e:#}"),
            Err(e) => return Err(e),
        }
    }
    if !report.complete {
        eprintln!(
            "interrupted: {} is a partial report (\"complete\": false)",
            args.report.display()
        );
        std::process::exit(130);
    }
    Ok(())
}
