//! `dtpipe experiment FILE.toml`: the file → `dtpipe_experiment::Plan`, every stage line checked
//! against this CLI's own flags before anything runs, then each stage run as a child `dtpipe`
//! process (the line printed is the line run).

use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};
use clap::Parser;
use dtpipe_experiment::plan::Invocation;
use dtpipe_experiment::runner::{Outcome, Selection};
use dtpipe_experiment::{Executor, Experiment, Plan, RunOptions};

#[derive(clap::Args)]
pub struct Args {
    /// The experiment file (pipelines/*.toml).
    file: PathBuf,
    /// Print every stage, whether it is done, and the estimated CPU time of what is left.
    #[arg(long)]
    dry_run: bool,
    /// Run nothing: write results/<name>/ from the stages finished so far (safe while another
    /// `dtpipe experiment` of the same file runs).
    #[arg(long, conflicts_with = "dry_run")]
    report_only: bool,
    /// Run again what the results directory's results.json records as finished (by default a
    /// run recorded there with the same name and settings is not run again, so a fresh
    /// checkout continues a grid from its committed results).
    #[arg(long)]
    ignore_recorded: bool,
    /// Run only the rows (methods) of these names, e.g. `--only "DT-3, EMA"` (repeatable);
    /// the table still shows every row's finished stages [default: every row, in file order].
    #[arg(long, value_name = "METHOD", conflicts_with = "report_only")]
    only: Vec<String>,
    /// Run only the runs of these training seeds (repeatable), of every row or of the rows
    /// `--only` names, e.g. `--only "DT-3" --seed 2` [default: every seed of each row].
    #[arg(long, value_name = "SEED", conflicts_with = "report_only")]
    seed: Vec<u64>,
    /// Work directory for stage outputs [default: the file's `work`, else
    /// out/experiments/<name>].
    #[arg(long)]
    work: Option<PathBuf>,
    /// Results directory [default: the file's `results`, else results/<name>].
    #[arg(long)]
    results: Option<PathBuf>,
}

/// Whether a stage died of Ctrl-C's signal itself (SIGINT, which POSIX numbers 2).
fn killed_by_ctrl_c(status: &std::process::ExitStatus) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        status.signal() == Some(2)
    }
    #[cfg(not(unix))]
    {
        let _ = status;
        false
    }
}

/// Runs each stage as `dtpipe <args>` (this same executable).
struct ChildProcesses {
    exe: PathBuf,
    stop: Arc<AtomicBool>,
}

impl Executor for ChildProcesses {
    fn run(&mut self, _what: &str, invocation: &Invocation) -> Result<bool> {
        if self.stop.load(Ordering::SeqCst) {
            return Ok(false);
        }
        let status = Command::new(&self.exe)
            .args(&invocation.args)
            .status()
            .with_context(|| format!("cannot start {}", self.exe.display()))?;
        // A child stopped by Ctrl-C saved what it had (training: a checkpoint) and exits 130.
        // One hit before it installed its handler dies of the signal itself, and may be reaped
        // before this process's handler thread has set `stop`: that is an interrupt too.
        if status.code() == Some(130)
            || killed_by_ctrl_c(&status)
            || self.stop.load(Ordering::SeqCst)
        {
            return Ok(false);
        }
        if !status.success() {
            bail!("exited with {status}");
        }
        Ok(true)
    }
}

/// Every stage line must parse as this CLI's own: a typo in the file is found before hours of
/// earlier stages run, and the flags are listed in one place (the subcommands).
fn check_lines(plan: &Plan) -> Result<()> {
    let mut lines: Vec<&Invocation> = Vec::new();
    lines.extend(plan.sources.iter().filter_map(|s| s.collect.as_ref()));
    lines.extend(plan.datasets.iter().map(|d| &d.invocation));
    lines.extend(plan.runs.iter().map(|r| &r.invocation));
    for inv in lines {
        crate::Cli::try_parse_from(std::iter::once("dtpipe".to_string()).chain(inv.args.clone()))
            .map_err(|e| anyhow::anyhow!("{}", e.render()))
            .with_context(|| format!("`{}` is not a valid stage", inv.display()))?;
    }
    Ok(())
}

pub fn run(args: Args) -> Result<()> {
    let mut experiment = Experiment::load(&args.file)?;
    if args.work.is_some() {
        experiment.work = args.work.clone();
    }
    if args.results.is_some() {
        experiment.results = args.results.clone();
    }
    let plan = Plan::new(experiment).with_context(|| format!("{}", args.file.display()))?;
    check_lines(&plan).with_context(|| format!("{}", args.file.display()))?;

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // The children get the same Ctrl-C and stop cleanly; this process only stops starting
        // new stages.
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))
            .context("cannot install the Ctrl-C handler")?;
    }
    let mut exec = ChildProcesses {
        exe: std::env::current_exe().context("cannot find the dtpipe executable")?,
        stop,
    };
    let opts = RunOptions {
        dry_run: args.dry_run,
        report_only: args.report_only,
        ignore_recorded: args.ignore_recorded,
        only: Selection {
            methods: args.only.clone(),
            seeds: args.seed.clone(),
        },
        command: format!("dtpipe experiment {}", args.file.display()),
    };
    let mut log = |line: &str| eprintln!("{line}");
    let (outcome, results) = dtpipe_experiment::run(&plan, &mut exec, &opts, &mut log)?;
    let dir = plan.experiment.results_dir();
    match outcome {
        Outcome::Planned => {}
        Outcome::Complete if args.report_only => println!(
            "{}: the finished stages' results in {}",
            plan.experiment.name,
            dir.join("results.md").display()
        ),
        Outcome::Complete => {
            let complete = results.as_ref().is_some_and(|r| r.complete);
            println!(
                "{}: {} ({})",
                plan.experiment.name,
                if complete {
                    "complete"
                } else {
                    "done what could be done"
                },
                dir.join("results.md").display()
            );
        }
        Outcome::Interrupted => {
            eprintln!(
                "interrupted: finished stages are kept and {} shows them; rerun `dtpipe \
                 experiment {}{}` to continue",
                dir.join("results.md").display(),
                args.file.display(),
                opts.only.args()
            );
            std::process::exit(130);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped experiment file loads, plans, and every stage line parses as this CLI's.
    #[test]
    fn the_shipped_experiments_plan_valid_stages() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap();
            if path.extension().is_none_or(|e| e != "toml")
                || !dtpipe_experiment::spec::is_experiment_text(&text)
            {
                continue;
            }
            let experiment = Experiment::load(&path).unwrap_or_else(|e| panic!("{e:#}"));
            let plan = Plan::new(experiment).unwrap_or_else(|e| panic!("{e:#}"));
            check_lines(&plan).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert!(!plan.runs.is_empty());
            seen += 1;
        }
        assert!(seen >= 1, "no experiment files in {}", dir.display());
    }

    #[test]
    fn a_misspelt_train_flag_is_found_before_anything_runs() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("x.toml");
        std::fs::write(
            &file,
            r#"
name = "x"
[[data]]
tag = "ph"
collect = { task = "lift", tier = "ph", episodes = 2 }
[[method]]
name = "BC"
method = "bc"
warmup = 10
[curve]
every = 10
episodes = 1
seed = 1
[eval]
episodes = 1
seed = 2
"#,
        )
        .unwrap();
        let plan = Plan::new(Experiment::load(&file).unwrap()).unwrap();
        let e = format!("{:#}", check_lines(&plan).unwrap_err());
        assert!(
            e.contains("--warmup") && e.contains("not a valid stage"),
            "{e}"
        );
    }

    /// A stage that dies of Ctrl-C's signal before it could exit 130 counts as interrupted, and
    /// a stage that exits 2 (an error) or dies of another signal does not. Built from raw wait
    /// statuses: a child process could not be trusted to die of SIGINT, since a shell started in
    /// the background hands its children SIGINT ignored.
    #[cfg(unix)]
    #[test]
    fn a_stage_killed_by_ctrl_c_is_an_interrupt_not_a_failure() {
        use std::os::unix::process::ExitStatusExt;
        use std::process::ExitStatus;
        // A wait status holds a killing signal in its low 7 bits, an exit code in bits 8-15.
        let killed = |signal: i32| ExitStatus::from_raw(signal);
        let exited = |code: i32| ExitStatus::from_raw(code << 8);
        assert_eq!(killed(2).signal(), Some(2));
        assert!(killed_by_ctrl_c(&killed(2)));
        assert!(!killed_by_ctrl_c(&exited(2)));
        assert!(!killed_by_ctrl_c(&exited(130)));
        assert!(!killed_by_ctrl_c(&killed(15)));
        assert!(!killed_by_ctrl_c(&exited(0)));
    }
}
