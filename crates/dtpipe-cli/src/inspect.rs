use std::path::PathBuf;

use anyhow::Result;
use dtpipe_core::digest::short_hash;
use dtpipe_core::{RewardSpec, percentiles_0_to_100};
use dtpipe_dataset::{MANIFEST_FILE, Manifest};
use dtpipe_robomimic::RobomimicFile;

#[derive(clap::Args)]
pub struct Args {
    /// A robomimic HDF5 file, a dataset directory written by `dtpipe preprocess`, or a run
    /// directory written by `dtpipe train`.
    path: PathBuf,
    /// For a dataset directory: also check every shard against the manifest (exists, size,
    /// sha256); a mismatch is an error naming the file.
    #[arg(long)]
    verify: bool,
}

pub fn run(args: Args) -> Result<()> {
    if args.verify && !args.path.join(MANIFEST_FILE).exists() {
        anyhow::bail!(
            "--verify checks a dataset directory; {} has no {MANIFEST_FILE}",
            args.path.display()
        );
    }
    if args.path.is_dir() && args.path.join(MANIFEST_FILE).exists() {
        inspect_dataset(&args.path)?;
        if args.verify {
            let m = Manifest::load(&args.path)?;
            let started = std::time::Instant::now();
            let v = dtpipe_dataset::verify_shards(&args.path, &m.all_shards())?;
            println!(
                "  verified   {} shards, {:.1} MB: sizes and sha256 as the manifest says ({:.2} s)",
                v.shards,
                v.bytes as f64 / 1e6,
                started.elapsed().as_secs_f64()
            );
        }
        Ok(())
    } else if args.path.is_dir() && args.path.join(dtpipe_core::run::CONFIG_FILE).exists() {
        inspect_run(&args.path)
    } else {
        inspect_hdf5(&args.path)
    }
}

fn quantiles(p: &[f32]) -> String {
    if p.is_empty() {
        return "-".into();
    }
    format!(
        "p0 {:.1}  p25 {:.1}  p50 {:.1}  p75 {:.1}  p95 {:.1}  p100 {:.1}",
        p[0], p[25], p[50], p[75], p[95], p[100]
    )
}

fn inspect_run(path: &std::path::Path) -> Result<()> {
    use dtpipe_train::run::{RunConfig, read_metrics};
    let c = RunConfig::load(path)?;
    let m = &c.model;
    println!("{}", path.display());
    println!(
        "  method     {}  (K = {}, head {}, {} modes)",
        c.method.name(),
        m.context,
        m.head.name(),
        m.modes
    );
    println!(
        "  model      d = {}, ff = {}, {} layers, {} heads; token {} = obs {} + action {} + rtg",
        m.d_model, m.d_ff, m.layers, m.heads, m.token_dim, m.obs_dim, m.action_dim
    );
    println!(
        "  data       {} (manifest {}): {} training windows ({} episodes), {} held out ({} episodes)",
        c.data.dir,
        short_hash(&c.data.manifest_sha256),
        c.data.train_windows,
        c.data.train_episodes,
        c.data.valid_windows,
        c.data.valid_episodes
    );
    println!(
        "  schedule   {} steps, batch {}, lr {:e}, warmup {}, seed {}{}",
        c.train.steps,
        c.train.batch,
        c.train.lr,
        c.train.warmup_steps,
        c.train.seed,
        if c.train.ema_decay > 0.0 {
            format!("; policy: weight average, decay {}", c.train.ema_decay)
        } else {
            String::new()
        }
    );
    println!("  returns    {}", quantiles(&c.target_returns));
    let rows = read_metrics(path)?;
    if let Some(last) = rows.last() {
        let best = rows
            .iter()
            .filter_map(|r| r.val_loss.map(|v| (r.step, v)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        println!(
            "  progress   step {} of {}: train loss {:.4}{}",
            last.step,
            c.train.steps,
            last.train_loss,
            best.map(|(s, v)| format!(", best validation loss {v:.4} at step {s}"))
                .unwrap_or_default()
        );
    } else {
        println!("  progress   no metrics yet");
    }
    Ok(())
}

/// The mean of demo lengths (0 for none).
fn mean_len(lens: &[usize]) -> f64 {
    lens.iter().sum::<usize>() as f64 / lens.len().max(1) as f64
}

fn inspect_hdf5(path: &std::path::Path) -> Result<()> {
    let file = RobomimicFile::open(path)?;
    let demos = file.demo_names();
    println!("{}", path.display());
    let env: serde_json::Value = serde_json::from_str(file.env_args()).unwrap_or_default();
    println!(
        "  env        {} (version {})",
        env["env_name"].as_str().unwrap_or("?"),
        env["env_version"].as_str().unwrap_or("?")
    );
    let lens = demos
        .iter()
        .map(|d| file.demo_len(d))
        .collect::<Result<Vec<_>, _>>()?;
    let steps: usize = lens.iter().sum();
    println!(
        "  demos      {} ({} steps; length min {} / mean {:.1} / max {}; total attr {})",
        demos.len(),
        steps,
        lens.iter().min().unwrap_or(&0),
        mean_len(&lens),
        lens.iter().max().unwrap_or(&0),
        file.total().map_or("missing".into(), |t| t.to_string())
    );
    if let Some(first) = demos.first() {
        println!("  obs keys   (of {first})");
        for (key, dim) in file.obs_keys(first)? {
            println!("    {key:<28} {dim}");
        }
    }
    // Each mask's demo lengths: robomimic's MH masks are operators of different skill, and a
    // tier whose demos run past the evaluation horizon cannot be imitated within it.
    let len_of: std::collections::HashMap<&str, usize> = demos
        .iter()
        .map(String::as_str)
        .zip(lens.iter().copied())
        .collect();
    println!("  masks");
    for (key, names) in file.masks() {
        let mask_lens = names
            .iter()
            .map(|n| len_of.get(n.as_str()).copied().ok_or(n))
            .collect::<Result<Vec<_>, _>>();
        match mask_lens {
            Ok(l) if !l.is_empty() => println!(
                "    {key:<28} {} demos, length mean {:.1} / max {}",
                names.len(),
                mean_len(&l),
                l.iter().max().unwrap_or(&0)
            ),
            Ok(_) => println!("    {key:<28} 0 demos"),
            Err(missing) => println!(
                "    {key:<28} {} demos (names {missing}, which `data` does not hold)",
                names.len()
            ),
        }
    }
    // Success and returns need the rewards: read them with no obs keys.
    let spec = RewardSpec::default();
    let mut returns = Vec::with_capacity(demos.len());
    let mut successes = 0;
    for demo in demos {
        let d = file.read_demo(demo, &[])?;
        let shaped = spec.shape(&d.rewards, &d.dones);
        successes += usize::from(shaped.success_step.is_some());
        returns.push(shaped.episode_return());
    }
    println!("  successes  {successes} of {} demos", demos.len());
    println!(
        "  returns    (semi-sparse, H = 500) {}",
        quantiles(&percentiles_0_to_100(&returns))
    );
    Ok(())
}

fn inspect_dataset(dir: &std::path::Path) -> Result<()> {
    let m = Manifest::load(dir)?;
    println!(
        "{} (dtpipe dataset v{}, written by dtpipe {})",
        dir.display(),
        m.format_version,
        m.dtpipe_version
    );
    for input in &m.inputs {
        println!(
            "  source {:<6} {} ({} of {} demos{}) sha256 {}",
            input.tag,
            input.file,
            input.demos_used,
            input.demos_in_file,
            input
                .filter_key
                .as_ref()
                .map_or(String::new(), |k| format!(", mask {k}")),
            short_hash(&input.sha256)
        );
    }
    let keys: Vec<String> = m
        .obs_keys
        .iter()
        .map(|k| format!("{}[{}]", k.name, k.dim))
        .collect();
    println!(
        "  obs        {} = {} dims; action {} dims; token {} dims",
        keys.join(" "),
        m.obs_dim,
        m.action_dim,
        m.token_dim
    );
    println!("  reward     {:?}", m.reward);
    println!("  tokens     previous action rule `{}`", m.prev_action);
    println!(
        "  split      {} train / {} valid episodes ({})",
        m.split.train_episodes, m.split.valid_episodes, m.split.description
    );
    println!(
        "  {:<8} {:>8} {:>9} {:>10}  returns (training split)",
        "source", "episodes", "steps", "successes"
    );
    for (source, c) in &m.counts_per_source {
        let p = m
            .returns
            .per_source
            .get(source)
            .map(|r| quantiles(&r.percentiles))
            .unwrap_or_default();
        println!(
            "  {source:<8} {:>8} {:>9} {:>10}  {p}",
            c.episodes, c.steps, c.successful_episodes
        );
    }
    let c = &m.counts;
    println!(
        "  {:<8} {:>8} {:>9} {:>10}  {}",
        "all",
        c.episodes,
        c.steps,
        c.successful_episodes,
        quantiles(&m.returns.overall.percentiles)
    );
    let bytes = |shards: &[dtpipe_dataset::manifest::Shard]| {
        shards.iter().map(|s| s.bytes).sum::<u64>() as f64 / 1e6
    };
    println!(
        "  steps      {} rows in {} files, {:.1} MB",
        m.steps.rows,
        m.steps.shards.len(),
        bytes(&m.steps.shards)
    );
    for w in &m.windows {
        println!(
            "  windows    k={:<3} {} rows in {} files, {:.1} MB",
            w.k,
            w.rows,
            w.shards.len(),
            bytes(&w.shards)
        );
    }
    Ok(())
}
