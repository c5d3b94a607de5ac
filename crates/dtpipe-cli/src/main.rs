//! `dtpipe`: the command line over dtpipe's stage crates. Each subcommand parses its flags and
//! calls into a library crate; no pipeline logic lives here.

mod act;
mod collect;
mod eval;
mod experiment;
mod export;
mod inspect;
mod preprocess;
mod synth;
mod train;

use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use dtpipe_core::Tier;

#[derive(Parser)]
#[command(
    name = "dtpipe",
    version,
    about = "Return-conditioned imitation learning on robot demonstrations"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// robomimic HDF5 files → a Parquet dataset of steps and context windows with a manifest.
    Preprocess(preprocess::Args),
    /// Print what a robomimic HDF5 file or a dtpipe dataset directory holds.
    Inspect(inspect::Args),
    /// Write a small robomimic-layout file from dtpipe's toy kinematic world (no simulator):
    /// for tests and quick demos, not for training real policies.
    Synth(synth::Args),
    /// Scripted robosuite demonstrations in robomimic's HDF5 layout (ph / mh / mg tiers), or
    /// with --replay, the one-step physical replay check of such a file.
    Collect(collect::Args),
    /// Train a Decision Transformer (or a BC baseline) on a preprocessed dataset.
    Train(Box<train::Args>),
    /// Export a trained run as an ONNX policy, checked against the tch model with tract.
    ExportOnnx(export::Args),
    /// Run an exported policy (or the scripted controllers) in robosuite on N envs at once and
    /// write a report with the success rate and its 95% interval.
    Eval(eval::Args),
    /// Run recorded observation sequences through a policy and write its actions as JSON (to
    /// check another runtime against this one, or to inspect a policy on logged data).
    Act(act::Args),
    /// Run a declarative experiment (pipelines/*.toml): every stage for every method and seed,
    /// skipping what is done, then results/<name>/ with the table and figures.
    Experiment(experiment::Args),
}

/// A quality tier on the command line (`--tier ph|mh|mg`).
#[derive(Clone, Copy, ValueEnum)]
pub enum TierArg {
    Ph,
    Mh,
    Mg,
}

impl From<TierArg> for Tier {
    fn from(tier: TierArg) -> Self {
        match tier {
            TierArg::Ph => Tier::Ph,
            TierArg::Mh => Tier::Mh,
            TierArg::Mg => Tier::Mg,
        }
    }
}

/// One line for what a stage removed of a dead process's temporary outputs (nothing if none).
pub fn report_stale(removed: &[std::path::PathBuf]) {
    if !removed.is_empty() {
        let names: Vec<String> = removed.iter().map(|p| p.display().to_string()).collect();
        eprintln!(
            "removed {} stale temporary output(s) of processes no longer running: {}",
            removed.len(),
            names.join(", ")
        );
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("DTPIPE_LOG")
                .unwrap_or_else(|_| "info".into()),
        )
        .with_target(false)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Preprocess(args) => preprocess::run(args),
        Command::Inspect(args) => inspect::run(args),
        Command::Synth(args) => synth::run(args),
        Command::Collect(args) => collect::run(args),
        Command::Train(args) => train::run(*args),
        Command::ExportOnnx(args) => export::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Experiment(args) => experiment::run(args),
        Command::Act(args) => act::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// Every flag of every subcommand has help text, and an optional flag that takes a value says
    /// what applies without it: clap's `[default: …]`, or a default named in its text.
    #[test]
    fn every_flag_has_help_and_its_default() {
        let mut missing = Vec::new();
        let mut cli = Cli::command();
        cli.build();
        let mut valued = 0;
        for sub in cli.get_subcommands() {
            for arg in sub.get_arguments() {
                let id = arg.get_id().as_str();
                if id == "help" || id == "version" {
                    continue;
                }
                let help = arg
                    .get_long_help()
                    .or(arg.get_help())
                    .map(|h| h.to_string())
                    .unwrap_or_default();
                if help.trim().is_empty() {
                    missing.push(format!("{} --{id}: no help", sub.get_name()));
                    continue;
                }
                let takes_value = arg.get_num_args().is_some_and(|n| n.takes_values())
                    && !matches!(arg.get_action(), clap::ArgAction::SetTrue);
                let says_default = !arg.get_default_values().is_empty()
                    || help.contains("default")
                    || help.contains("Required")
                    || help.contains("required with")
                    || arg.is_required_set()
                    || arg.is_positional();
                valued += usize::from(takes_value);
                if takes_value && !says_default {
                    missing.push(format!("{} --{id}: no default stated", sub.get_name()));
                }
            }
        }
        assert!(valued > 50, "only {valued} flags with values found");
        assert!(missing.is_empty(), "{}", missing.join("\n"));
    }
}
