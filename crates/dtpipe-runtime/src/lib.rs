//! dtpipe's policy runtime: runs an ONNX policy written by `dtpipe export-onnx` with tract.
//!
//! [`Policy::load`] reads the file's metadata (`schemas/policy-onnx.md`), checks the graph
//! against the contract and builds optimized tract plans with symbolic batch and sequence
//! length: one for the per-position outputs ([`Policy::forward`]) and one for the act outputs,
//! the head at each window's last valid position only ([`Policy::forward_last`], what actions
//! are chosen from; a format 2 file without them reads the per-position outputs there). With [`PolicyOptions::fixed_plans`] (the default) it also keeps a plan with both
//! fixed, one per batch size it runs, and pads `act` windows to K so that one plan serves every
//! step. [`PolicyOptions::threads`] lets a batch run in parts on that many threads (a single
//! window on tract's multithreaded matrix products). An [`EpisodeContext`] keeps the last K
//! observations, previous actions and returns-to-go and builds the model's input with the
//! dataset's own token functions, under the previous-action rule the policy was trained with;
//! [`Policy::act`] adds an observation and returns an action (sampled from the head with the
//! episode's seed, or its mode; tanh applied), [`EpisodeContext::observe_reward`] decrements the RTG,
//! and [`Policy::act_batch`] steps many episodes in one forward pass.
//!
//! Errors are typed ([`RuntimeError`]: a bad file, a bad graph, a bad observation, a misuse, a
//! failed run), each with a message that says what is wrong.
//!
//! This crate is what a deployment builds: it depends on tract, thiserror and the shared contract
//! crate `dtpipe-core` only — no libtorch, HDF5 or Python. It does not train, export, or talk to a simulator.

pub mod episode;
pub mod error;
pub mod meta;
pub mod policy;
pub mod rng;

pub use dtpipe_core::PrevActionRule;
pub use episode::{
    ActionSelection, ContextSpec, EpisodeContext, EpisodeOptions, TargetReturn, check_obs,
};
pub use error::RuntimeError;
pub use meta::{HeadKind, ObsKey, PolicyMeta};
pub use policy::{ForwardInput, MAX_FIXED_PLANS, Output, Outputs, Policy, PolicyOptions};
