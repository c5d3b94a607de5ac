//! The bridge between dtpipe and the robosuite simulator, which only exists in Python.
//!
//! Rust owns the loop; each Python worker process (`python -m dtpipe_sim.worker`, protocol in
//! `schemas/env-protocol.md`) holds one env and answers framed JSON requests on stdin/stdout (replies carry their float
//! arrays as raw float64 after the JSON).
//! This crate:
//!
//! - finds the project's Python ([`find_python`]),
//! - spawns workers and talks to them with a typed client and per-request timeouts ([`Worker`]),
//! - runs episodes on N workers concurrently, restarting a worker that crashes, hangs or writes
//!   garbage and re-running its episode ([`WorkerPool`]),
//! - holds the scripted stage-machine controllers that stand in for operators and machine
//!   policies ([`controllers`]; measured success rates in `CONTROLLERS.md` beside this crate),
//! - plans and runs the episodes of a robomimic-style collection (ph / mh / mg tiers, seeds,
//!   masks) and the one-step replay check ([`collect`], [`replay`]).
//!
//! It is not a simulator and holds no physics: every env fact comes from a worker. It knows
//! nothing of HDF5 (the `dtpipe-robomimic` crate writes the files), of datasets or of models.

pub mod collect;
pub mod controllers;
mod frame;
mod json;
pub mod pool;
mod python;
pub mod replay;
mod worker;

pub use frame::MAX_FRAME_BYTES;
pub use json::robomimic_json;
pub use pool::{Attempt, PoolConfig, PoolStats, WorkerPool};
pub use python::{SETUP_HINT, find_python};
pub use worker::{
    EnvSetup, Info, MakeReply, ObjectEntry, Obs, ObservedStep, PROTOCOL_VERSION, ResetReply,
    ResetTo, Response, StepReply, Worker, WorkerConfig, WorkerError,
};
