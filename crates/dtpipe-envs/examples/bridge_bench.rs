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
    let request = serde_json::json!({"op": "step", "action": action, "timing": true});
    for _ in 0..20 {
        w.call("step", request.clone())?;
    }
    // The same steps timed twice: the round trip from Rust, and the op inside Python (which
    // a direct Python user would also pay), so their difference is the bridge alone.
    let mut op_us = 0.0;
    let start = Instant::now();
    for _ in 0..steps {
        let reply = w.call("step", request.clone())?;
        op_us += reply.fields["op_us"].as_f64().unwrap_or(f64::NAN);
    }
    let step_us = start.elapsed().as_secs_f64() * 1e6 / steps as f64;
    let op_us = op_us / steps as f64;
    println!("noop_roundtrip_us {ping_us:.1}");
    println!("python_op_step_us {op_us:.1}");
    println!("bridge_step_us {step_us:.1}");
    println!(
        "bridge_overhead_pct {:.1}",
        100.0 * (step_us - op_us) / op_us
    );
    w.close();
    Ok(())
}
