//! Latency of one policy step with the tract runtime: `act` (batch 1) and `act_batch` on 8
//! episodes, each episode's context already K tokens long (every step after the first K), for
//! Lift-shaped policies (19 obs dims, 7 action dims, GMM head) of the trainer's `small` and
//! `large` presets with random weights. With the `bench-tch` feature it also times the trainer's
//! tch forward pass on the same shapes (its own random weights: values do not change the time).
//! `scripts/bench_runtime.sh` runs it beside onnxruntime (`python/bench/ort_latency.py`) on the
//! files `--write-models` leaves.
//!
//! ```text
//! cargo bench -p dtpipe-runtime --bench latency [--features bench-tch] -- [--preset small,large]
//!     [--context 3,20] [--batch 1,8] [--threads 1,2] [--iters 200] [--warmup 20]
//!     [--symbolic] [--every-position] [--write-models DIR] [--json] [--profile]
//! ```
//!
//! `--profile` instead prints, per config and batch, where the fixed-shape plan's time goes:
//! milliseconds per forward pass by tract op, over `--iters` passes (single-threaded).
//!
//! `--symbolic` also times the policy with `fixed_plans` off (one plan with symbolic batch and
//! seq). `--every-position` also times it choosing actions from the per-position outputs (as a
//! format 2 file, or `PolicyOptions::last_outputs` off, does) instead of the act outputs. With
//! more than one kind, each is timed twice in swapped order and keeps its best median. One line
//! (or JSON object) per framework, config and thread count: median, min and p90 milliseconds
//! per step over `--iters` steps.

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::PathBuf;
use std::time::Instant;

use dtpipe_runtime::{EpisodeContext, EpisodeOptions, Policy, PolicyOptions};
use prost::Message;

struct Args {
    presets: Vec<String>,
    contexts: Vec<usize>,
    batches: Vec<usize>,
    threads: Vec<usize>,
    iters: usize,
    warmup: usize,
    symbolic: bool,
    every_position: bool,
    write_models: Option<PathBuf>,
    json: bool,
    profile: bool,
}

fn list<T>(v: &str, parse: impl Fn(&str) -> T) -> Vec<T> {
    v.split(',').map(|s| parse(s.trim())).collect()
}

fn parse_args() -> Args {
    let mut a = Args {
        presets: vec!["small".into(), "large".into()],
        contexts: vec![3, 20],
        batches: vec![1, 8],
        threads: vec![1, 2],
        iters: 200,
        warmup: 20,
        symbolic: false,
        every_position: false,
        write_models: None,
        json: false,
        profile: false,
    };
    let mut bench_mode = false;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--preset" => a.presets = list(&value(), str::to_owned),
            "--context" => a.contexts = list(&value(), |s| s.parse().expect("K")),
            "--batch" => a.batches = list(&value(), |s| s.parse().expect("batch")),
            "--threads" => a.threads = list(&value(), |s| s.parse().expect("threads")),
            "--iters" => a.iters = value().parse().expect("iters"),
            "--warmup" => a.warmup = value().parse().expect("warmup"),
            "--symbolic" => a.symbolic = true,
            "--every-position" => a.every_position = true,
            "--write-models" => a.write_models = Some(PathBuf::from(value())),
            "--json" => a.json = true,
            "--profile" => a.profile = true,
            // cargo bench passes --bench to harness=false targets; `cargo test --all-targets`
            // runs them without it, and then a few steps of a tiny policy show the bench works.
            "--bench" => bench_mode = true,
            other => panic!("unknown flag {other}"),
        }
    }
    if !bench_mode {
        a.presets = vec!["tiny".into()];
        a.contexts = vec![3];
        a.batches = vec![1, 2];
        a.threads = vec![1];
        a.iters = 3;
        a.warmup = 1;
        a.symbolic = true;
        a.every_position = true;
    }
    a
}

struct Timing {
    median: f64,
    min: f64,
    p90: f64,
}

/// Milliseconds per call of `step` (after `warmup` untimed calls).
fn time(iters: usize, warmup: usize, mut step: impl FnMut(usize)) -> Timing {
    for i in 0..warmup {
        step(i);
    }
    let mut ms: Vec<f64> = (0..iters)
        .map(|i| {
            let t = Instant::now();
            step(warmup + i);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    Timing {
        median: at(0.5),
        min: ms[0],
        p90: at(0.9),
    }
}

/// An observation for episode `e` at step `t` (values only need to vary).
fn obs(obs_dim: usize, e: usize, t: usize) -> Vec<f32> {
    (0..obs_dim)
        .map(|i| ((t * 31 + e * 7 + i) as f32 * 0.37).sin())
        .collect()
}

/// `act_batch` on `batch` episodes whose contexts hold K tokens already.
fn time_tract(policy: &Policy, batch: usize, args: &Args) -> Timing {
    let meta = policy.meta();
    let (s, k) = (meta.obs_dim, meta.context);
    let mut episodes: Vec<EpisodeContext> = (0..batch)
        .map(|e| {
            policy
                .episode(EpisodeOptions {
                    seed: e as u64,
                    ..EpisodeOptions::default()
                })
                .expect("episode")
        })
        .collect();
    let step = |episodes: &mut [EpisodeContext], t: usize| {
        let observations: Vec<Vec<f32>> = (0..batch).map(|e| obs(s, e, t)).collect();
        let refs: Vec<&[f32]> = observations.iter().map(Vec::as_slice).collect();
        let actions = policy.act_batch(episodes, &refs).expect("act_batch");
        assert!(
            actions
                .iter()
                .flatten()
                .all(|v| v.is_finite() && v.abs() <= 1.0)
        );
        for ep in episodes {
            ep.observe_reward(0.0).expect("reward");
        }
    };
    for t in 0..k {
        step(&mut episodes, t);
    }
    assert!(episodes.iter().all(|e| e.len() == k));
    time(args.iters, args.warmup, |t| step(&mut episodes, k + t))
}

#[cfg(feature = "bench-tch")]
fn time_tch(preset: &str, k: usize, batch: usize, threads: usize, args: &Args) -> Timing {
    use dtpipe_train::config::{HeadKind, ModelConfig, Normalization, Preset};
    use dtpipe_train::model::DecisionTransformer;
    use tch::{Device, Kind, Tensor, nn};

    let sizes = common::Sizes::lift(preset);
    let (s, a) = (sizes.obs_dim(), sizes.action_dim);
    let preset = match preset {
        "tiny" => Preset::Tiny,
        "small" => Preset::Small,
        "large" => Preset::Large,
        other => panic!("unknown preset {other}"),
    };
    tch::set_num_threads(threads as i32);
    tch::manual_seed(0);
    let config = ModelConfig::new(preset, s, a, k, HeadKind::Gmm);
    let vs = nn::VarStore::new(Device::Cpu);
    let model = DecisionTransformer::new(&vs.root(), &config, &Normalization::identity(&config))
        .expect("model");
    let (b, l) = (batch as i64, k as i64);
    let tokens = Tensor::randn([b, l, config.token_dim as i64], (Kind::Float, Device::Cpu));
    let pad = Tensor::zeros([b, l], (Kind::Bool, Device::Cpu));
    time(args.iters, args.warmup, |_| {
        let out = tch::no_grad(|| model.forward(&tokens, &pad, false));
        // Reading the last position's parameters, as an `act` does.
        for (_, t) in out.named() {
            let _ = Vec::<f32>::try_from(t.select(1, l - 1).contiguous().flatten(0, -1))
                .expect("output");
        }
    })
}

fn report(
    args: &Args,
    framework: &str,
    preset: &str,
    k: usize,
    batch: usize,
    threads: usize,
    t: &Timing,
) {
    if args.json {
        println!(
            "{{\"framework\": \"{framework}\", \"preset\": \"{preset}\", \"context\": {k}, \
             \"batch\": {batch}, \"threads\": {threads}, \"ms\": {:.4}, \"ms_min\": {:.4}, \
             \"ms_p90\": {:.4}, \"iters\": {}}}",
            t.median, t.min, t.p90, args.iters
        );
    } else {
        println!(
            "| {framework} | {preset} | {k} | {batch} | {threads} | {:.3} | {:.3} | {:.3} |",
            t.median, t.min, t.p90
        );
    }
}

/// Milliseconds per forward pass by op, for the plan `Policy` makes for `batch` windows of K
/// tokens (the same tract calls: typed → decluttered → batch and seq fixed → optimized).
fn profile(bytes: &[u8], k: usize, batch: usize, args: &Args) -> Vec<(String, f64)> {
    use std::collections::BTreeMap;
    use tract_onnx::prelude::*;

    let model = tract_onnx::onnx()
        .model_for_read(&mut &bytes[..])
        .and_then(|m| m.into_typed())
        .and_then(|m| m.into_decluttered())
        .expect("typed model");
    let values = std::collections::HashMap::from([
        (model.sym("batch"), TDim::Val(batch as i64)),
        (model.sym("seq"), TDim::Val(k as i64)),
    ]);
    let plan = model
        .set_symbols(&values)
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .expect("plan");
    let facts = plan.model().input_outlets().expect("inputs").to_vec();
    let inputs: TVec<TValue> = facts
        .iter()
        .map(|o| {
            let fact = plan.model().outlet_fact(*o).expect("fact");
            let shape: Vec<usize> = fact
                .shape
                .as_concrete()
                .expect("concrete input shape")
                .to_vec();
            if fact.datum_type == bool::datum_type() {
                Tensor::from_shape(&shape, &vec![false; shape.iter().product()])
            } else {
                let n: usize = shape.iter().product();
                let v: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
                Tensor::from_shape(&shape, &v)
            }
            .expect("input")
            .into()
        })
        .collect();
    let mut by_op: BTreeMap<String, f64> = BTreeMap::new();
    let by_node = std::env::var_os("PROFILE_NODES").is_some();
    let plan = std::sync::Arc::new(plan);
    let mut state = tract_onnx::tract_core::plan::SimpleState::new(&plan).expect("state");
    for i in 0..args.warmup + args.iters {
        let timed = i >= args.warmup;
        state
            .run_plan_with_eval(inputs.clone(), |ctx, op_state, node, input| {
                let t = Instant::now();
                let out = tract_onnx::tract_core::plan::eval(ctx, op_state, node, input);
                if timed {
                    let key = if by_node {
                        let info = node.op().info().unwrap_or_default().join("; ");
                        format!("{} {} {info}", node.op().name(), node.name)
                    } else {
                        node.op().name().to_string()
                    };
                    *by_op.entry(key).or_default() += t.elapsed().as_secs_f64() * 1e3;
                }
                out
            })
            .expect("run");
    }
    let mut rows: Vec<(String, f64)> = by_op
        .into_iter()
        .map(|(op, ms)| (op, ms / args.iters as f64))
        .collect();
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    rows
}

fn print_profile(args: &Args) {
    for preset in &args.presets {
        let sizes = common::Sizes::lift(preset);
        for &k in &args.contexts {
            let bytes = common::model_sized(&sizes, "gmm", k).encode_to_vec();
            for &batch in &args.batches {
                let rows = profile(&bytes, k, batch, args);
                let total: f64 = rows.iter().map(|r| r.1).sum();
                println!("\n{preset} K={k} batch {batch}: {total:.3} ms per pass in ops");
                println!("| op | ms | share |");
                println!("|---|---:|---:|");
                for (op, ms) in rows {
                    println!("| {op} | {ms:.3} | {:.0}% |", 100.0 * ms / total);
                }
            }
        }
    }
}

fn main() {
    let args = parse_args();
    if args.profile {
        print_profile(&args);
        return;
    }
    if !args.json {
        println!(
            "| framework | preset | K | batch | threads | ms (median) | ms (min) | ms (p90) |"
        );
        println!("|---|---|---:|---:|---:|---:|---:|---:|");
    }
    for preset in &args.presets {
        let sizes = common::Sizes::lift(preset);
        for &k in &args.contexts {
            let bytes = common::model_sized(&sizes, "gmm", k).encode_to_vec();
            if let Some(dir) = &args.write_models {
                std::fs::create_dir_all(dir).expect("model directory");
                std::fs::write(dir.join(format!("{preset}-k{k}.onnx")), &bytes).expect("write");
            }
            for &threads in &args.threads {
                let opts = |fixed_plans, last_outputs| PolicyOptions {
                    threads,
                    fixed_plans,
                    last_outputs,
                };
                let mut kinds = vec![("tract", opts(true, true))];
                if args.symbolic {
                    kinds.push(("tract-symbolic", opts(false, true)));
                }
                if args.every_position {
                    kinds.push(("tract-every-position", opts(true, false)));
                }
                let policies: Vec<(&str, Policy)> = kinds
                    .into_iter()
                    .map(|(name, o)| (name, Policy::from_bytes_with(&bytes, o).expect("policy")))
                    .collect();
                for &batch in &args.batches {
                    // With several kinds, two rounds in swapped order; each kind's best median.
                    let rounds = if policies.len() > 1 { 2 } else { 1 };
                    let mut best: Vec<Option<Timing>> = policies.iter().map(|_| None).collect();
                    for round in 0..rounds {
                        let mut order: Vec<usize> = (0..policies.len()).collect();
                        if round % 2 == 1 {
                            order.reverse();
                        }
                        for i in order {
                            let t = time_tract(&policies[i].1, batch, &args);
                            if best[i].as_ref().is_none_or(|b| t.median < b.median) {
                                best[i] = Some(t);
                            }
                        }
                    }
                    for ((name, _), t) in policies.iter().zip(best) {
                        report(&args, name, preset, k, batch, threads, &t.expect("timed"));
                    }
                }
                #[cfg(feature = "bench-tch")]
                for &batch in &args.batches {
                    let t = time_tch(preset, k, batch, threads, &args);
                    report(&args, "tch", preset, k, batch, threads, &t);
                }
            }
        }
    }
}
