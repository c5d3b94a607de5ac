//! Bridge cost per request: `ping` round trips (a no-op in the worker) and Lift steps through
//! the worker protocol, timed from Rust. `scripts/bench_collect.sh` compares them with stepping
//! the same env directly in Python.
//!
//! Usage: `cargo run -p dtpipe-envs --example bridge_bench -- [STEPS]` (default 1000).

use std::time::Instant;

use anyhow::Result;
use dtpipe_envs::{EnvSetup, Worker, WorkerConfig, find_python};

fn main() -> Result<()> {
    let steps: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(1000);
    let mut w = Worker::spawn(&WorkerConfig::new(find_python(None)?))?;
    w.make(&EnvSetup::Task("lift".into()))?;
    w.reset(0)?;
    for _ in 0..20 {
        w.ping()?;
    }
    let start = Instant::now();
    for _ in 0..steps {
        w.ping()?;
    }
    let ping_us = start.elapsed().as_secs_f64() * 1e6 / steps as f64;
    let action = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
    for _ in 0..20 {
        w.step(&action)?;
    }
    let start = Instant::now();
    for _ in 0..steps {
        w.step(&action)?;
    }
    let step_us = start.elapsed().as_secs_f64() * 1e6 / steps as f64;
    println!("noop_roundtrip_us {ping_us:.1}");
    println!("bridge_step_us {step_us:.1}");
    w.close();
    Ok(())
}
