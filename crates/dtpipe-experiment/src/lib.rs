//! `dtpipe experiment`: one declarative TOML file (data sources, preprocess options, named
//! methods with their training options and seeds, evaluation settings) → every stage the
//! experiment needs, each keyed by a hash of its inputs and settings, run in order, skipping
//! what is done and resuming what was interrupted; then the results table, its JSON and figures.
//!
//! What it is for: reproducing a table like the seed paper's across several sittings, with
//! learning curves from rollouts, three named numbers per run and intervals everywhere.
//!
//! What it is not: a stage implementation or a scheduler. Every stage is a `dtpipe` subcommand
//! line (the same a user would type; [`plan::Invocation`]), run by the caller
//! ([`runner::Executor`]); this crate decides what to run, where its output goes, whether it
//! is done, and what the outputs say together.

pub mod carry;
pub mod plan;
pub mod plot;
pub mod record;
pub mod results;
pub mod runner;
pub mod spec;

/// Which machine ran a stage (defined in `dtpipe-core`, where the trainer and the evaluation
/// name theirs too).
pub use dtpipe_core::machine;

pub use plan::{Plan, RunPlan};
pub use record::Recorded;
pub use results::ExperimentResults;
pub use runner::{Executor, RunOptions, run};
pub use spec::Experiment;
