//! Training step time of the tch trainer on random data, as `python/bench/torch_train_step.py`
//! measures PyTorch eager: one step = forward, GMM loss, gradients, clip 5.0, AdamW.
//!
//! ```text
//! cargo bench -p dtpipe-train --bench train_step -- [--preset small,large] [--context 3,20]
//!     [--threads 1,2] [--batch 256] [--steps 10] [--warmup 3] [--json]
//! ```

use std::time::Instant;

use dtpipe_train::config::{HeadKind, ModelConfig, Normalization, Preset};
use dtpipe_train::model::DecisionTransformer;
use dtpipe_train::optim::AdamW;
use tch::{Device, Kind, Tensor, nn};

struct Args {
    presets: Vec<Preset>,
    contexts: Vec<usize>,
    threads: Vec<usize>,
    batch: usize,
    steps: usize,
    warmup: usize,
    obs_dim: usize,
    action_dim: usize,
    json: bool,
    /// Also print the median forward / backward / optimizer split to stderr.
    breakdown: bool,
}

fn list<T>(v: &str, parse: impl Fn(&str) -> T) -> Vec<T> {
    v.split(',').map(|s| parse(s.trim())).collect()
}

fn parse_args() -> Args {
    let mut a = Args {
        presets: vec![Preset::Small, Preset::Large],
        contexts: vec![3, 20],
        threads: vec![2],
        batch: 256,
        steps: 10,
        warmup: 3,
        obs_dim: 19,
        action_dim: 7,
        json: false,
        breakdown: false,
    };
    let mut bench_mode = false;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--preset" => {
                a.presets = list(&value(), |s| match s {
                    "tiny" => Preset::Tiny,
                    "small" => Preset::Small,
                    "large" => Preset::Large,
                    other => panic!("unknown preset {other}"),
                })
            }
            "--context" => a.contexts = list(&value(), |s| s.parse().expect("K")),
            "--threads" => a.threads = list(&value(), |s| s.parse().expect("threads")),
            "--batch" => a.batch = value().parse().expect("batch"),
            "--steps" => a.steps = value().parse().expect("steps"),
            "--warmup" => a.warmup = value().parse().expect("warmup"),
            "--obs-dim" => a.obs_dim = value().parse().expect("obs dim"),
            "--action-dim" => a.action_dim = value().parse().expect("action dim"),
            "--json" => a.json = true,
            "--breakdown" => a.breakdown = true,
            // cargo bench passes --bench to harness=false targets; `cargo test --all-targets`
            // runs them without it, and then one tiny step is enough to show the bench works.
            "--bench" => bench_mode = true,
            other => panic!("unknown flag {other}"),
        }
    }
    if !bench_mode {
        a.presets = vec![Preset::Tiny];
        a.contexts = vec![3];
        a.threads = vec![1];
        a.batch = 8;
        a.steps = 1;
        a.warmup = 0;
    }
    a
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn bench(args: &Args, preset: Preset, k: usize, threads: usize) -> f64 {
    tch::set_num_threads(threads as i32);
    tch::manual_seed(0);
    let config = ModelConfig::new(preset, args.obs_dim, args.action_dim, k, HeadKind::Gmm);
    let vs = nn::VarStore::new(Device::Cpu);
    let model = DecisionTransformer::new(&vs.root(), &config, &Normalization::identity(&config))
        .expect("model");
    let mut optimizer = AdamW::new(&vs, 0.9, 0.999, 1e-8, 1e-4);
    let (b, k64) = (args.batch as i64, k as i64);
    let tokens = Tensor::randn(
        [b, k64, config.token_dim as i64],
        (Kind::Float, Device::Cpu),
    );
    let actions =
        Tensor::rand([b, k64, args.action_dim as i64], (Kind::Float, Device::Cpu)) * 1.8 - 0.9;
    // About 10% of positions padded, on the right of each window (as the Python bench).
    let pad_from = ((k as f64) * 0.9).round().max(1.0) as i64;
    let pad = Tensor::arange(k64, (Kind::Int64, Device::Cpu))
        .ge(pad_from)
        .view([1, k64])
        .expand([b, k64], false)
        .contiguous();
    let mut times = Vec::with_capacity(args.steps);
    let mut parts = [Vec::new(), Vec::new(), Vec::new()];
    for i in 0..args.warmup + args.steps {
        let t0 = Instant::now();
        let loss = model.forward(&tokens, &pad, true).loss(&actions, &pad);
        let t1 = Instant::now();
        let mut grads = optimizer.gradients(&loss);
        let t2 = Instant::now();
        AdamW::clip_grad_norm(&mut grads, 5.0);
        optimizer.step(&mut grads, 5e-4);
        let _ = loss.double_value(&[]);
        if i >= args.warmup {
            times.push(t0.elapsed().as_secs_f64());
            parts[0].push((t1 - t0).as_secs_f64());
            parts[1].push((t2 - t1).as_secs_f64());
            parts[2].push(t2.elapsed().as_secs_f64());
        }
    }
    if args.breakdown {
        let [f, b, o] = parts.map(median);
        eprintln!("tch fwd {f:.4} bwd {b:.4} opt {o:.4}");
    }
    median(times)
}

fn main() {
    let args = parse_args();
    if !args.json {
        println!("| framework | preset | K | batch | threads | s/step (median) | samples/s |");
        println!("|---|---|---|---|---|---|---|");
    }
    for &preset in &args.presets {
        for &k in &args.contexts {
            for &threads in &args.threads {
                let s = bench(&args, preset, k, threads);
                let name = format!("{preset:?}").to_lowercase();
                let samples = args.batch as f64 / s;
                if args.json {
                    println!(
                        "{{\"framework\": \"tch\", \"preset\": \"{name}\", \"context\": {k}, \
                         \"batch\": {}, \"threads\": {threads}, \"s_per_step\": {s:.6}, \
                         \"samples_per_s\": {samples:.1}, \"steps\": {}}}",
                        args.batch, args.steps
                    );
                } else {
                    println!(
                        "| tch | {name} | {k} | {} | {threads} | {s:.4} | {samples:.0} |",
                        args.batch
                    );
                }
            }
        }
    }
}
