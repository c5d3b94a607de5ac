//! The training loop: plan the data, build (or restore) the model, step AdamW, log, checkpoint.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use dtpipe_core::digest::short_hash;
use dtpipe_core::percentiles_0_to_100;
use dtpipe_dataset::{MANIFEST_FILE, Manifest, sha256_file};
use indicatif::{ProgressBar, ProgressStyle};
use tch::{Device, Kind, Tensor, nn};

use crate::average::WeightAverage;
use crate::data::{Batch, DataPlan, EpisodeFilter, Loader, derive_seed, load_valid};
use crate::model::DecisionTransformer;
use crate::optim::AdamW;
use crate::plot::plot_losses;
use crate::run::{
    CHECKPOINT_DIR, CONFIG_FILE, DataInfo, ITERATE_PREFIX, MODEL_PREFIX, MetricsLog, MetricsRow,
    PLOT_FILE, RUN_FORMAT, RUN_FORMAT_VERSION, RunConfig, TrainerState, checkpoint_path,
    kept_checkpoint, load_model_weights, load_trainer_state, load_weights, read_checkpoint,
    read_metrics, save_checkpoint,
};
use dtpipe_core::config::{
    HeadKind, Method, ModelConfig, Normalization, Preset, TrainConfig, input_mask,
};

/// Floor on the per-dimension std used for normalization (constant dims, e.g. a fixed gripper).
pub const STD_FLOOR: f32 = 1e-3;
const SEED_DROPOUT: u64 = 4;

/// Model choices that are not fixed by the method and preset.
#[derive(Debug, Clone, Default)]
pub struct ModelOverrides {
    pub head: Option<HeadKind>,
    pub heads: Option<usize>,
    pub modes: Option<usize>,
    pub dropout: Option<f64>,
}

/// One `dtpipe train` invocation.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub data: PathBuf,
    pub out: PathBuf,
    pub method: Method,
    pub preset: Preset,
    /// K for the DT; the baselines use 1.
    pub context: usize,
    pub model: ModelOverrides,
    pub train: TrainConfig,
    /// Passes over the training windows; replaces `train.steps` when set (fresh runs only).
    pub epochs: Option<f64>,
    pub device: Device,
    pub threads: usize,
    /// Continue the run in `out` from its last checkpoint; `train.steps` may extend it.
    pub resume: bool,
    /// Replace an existing run directory.
    pub overwrite: bool,
    pub progress: bool,
    /// Check the shards training reads against the manifest's sha256 before the first step
    /// (hashed while the data plan, validation windows and model are prepared).
    pub verify_data: bool,
    /// Set (e.g. by a Ctrl-C handler) to stop after the current step with a checkpoint.
    pub stop: Option<Arc<AtomicBool>>,
    /// Stop at this step of the schedule with a checkpoint, as a finished segment rather than
    /// an interruption: the schedule (`train.steps`, the learning rate at every step) stays the
    /// whole run's, so resuming from the pause ends with the unpaused run's weights and
    /// checkpoints (and its metrics rows when the step is a multiple of `log_every`). Lets a
    /// caller evaluate a kept checkpoint before training on (the experiment runner's curve).
    pub pause_at: Option<u64>,
}

/// How a run ended.
#[derive(Debug, Clone)]
pub struct TrainReport {
    pub run: PathBuf,
    pub step: u64,
    pub last_train_loss: f64,
    pub best_val_loss: f64,
    pub interrupted: bool,
    /// Stopped at [`TrainOptions::pause_at`], before the schedule's end.
    pub paused: bool,
    /// The schedule's length (`--steps`, or what `--epochs` came to).
    pub steps: u64,
    pub data_wait: f64,
    pub samples_per_s: f64,
}

/// How a run config records its device: `cpu`, `cuda:N`.
pub fn device_name(device: Device) -> String {
    match device {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}"),
    }
}

/// The model's normalization from the manifest's training-split statistics (for every method:
/// filtered BC normalizes with the whole training split's, not only its kept episodes').
pub fn normalization_from(manifest: &Manifest, config: &ModelConfig) -> Normalization {
    let s = &manifest.stats;
    let mean: Vec<f32> = s
        .obs
        .mean
        .iter()
        .chain(&s.action.mean)
        .chain(&s.rtg.mean)
        .map(|&m| m as f32)
        .collect();
    let std: Vec<f32> = s
        .obs
        .std
        .iter()
        .chain(&s.action.std)
        .chain(&s.rtg.std)
        .map(|&v| (v as f32).max(STD_FLOOR))
        .collect();
    Normalization {
        mean,
        std,
        std_floor: STD_FLOOR,
        input_mask: input_mask(config),
    }
}

fn tensors(
    batch: &Batch,
    k: usize,
    d: usize,
    a: usize,
    device: Device,
) -> (Tensor, Tensor, Tensor) {
    let b = batch.rows as i64;
    let (k, d, a) = (k as i64, d as i64, a as i64);
    (
        Tensor::from_slice(&batch.tokens)
            .view([b, k, d])
            .to_device(device),
        Tensor::from_slice(&batch.actions)
            .view([b, k, a])
            .to_device(device),
        Tensor::from_slice(&batch.pad_mask)
            .view([b, k])
            .to_device(device),
    )
}

/// Mean loss over every valid position of `valid`, in eval mode.
fn validation_loss(
    model: &DecisionTransformer,
    valid: &Batch,
    batch: usize,
    device: Device,
) -> Option<f64> {
    if valid.rows == 0 {
        return None;
    }
    let c = &model.config;
    let (k, d, a) = (c.context, c.token_dim, c.action_dim);
    let (tokens, actions, pad) = tensors(valid, k, d, a, device);
    tch::no_grad(|| {
        let (mut sum, mut count) = (0.0, 0.0);
        let mut start = 0i64;
        while start < valid.rows as i64 {
            let n = (batch as i64).min(valid.rows as i64 - start);
            let (t, ac, p) = (
                tokens.narrow(0, start, n),
                actions.narrow(0, start, n),
                pad.narrow(0, start, n),
            );
            let out = model.forward(&t, &p, false);
            let w = p.logical_not().to_kind(Kind::Float);
            sum += (out.per_position_loss(&ac) * &w)
                .sum(Kind::Double)
                .double_value(&[]);
            count += w.sum(Kind::Double).double_value(&[]);
            start += n;
        }
        Some(sum / count)
    })
}

/// The run's config for a fresh run (checks the data against the model).
fn fresh_config(
    opts: &TrainOptions,
    manifest: &Manifest,
    plan: &DataPlan,
    manifest_sha256: String,
) -> Result<RunConfig> {
    let context = opts.method.fixed_context().unwrap_or(opts.context);
    let head = opts.model.head.unwrap_or(opts.method.default_head());
    let mut model = ModelConfig::new(
        opts.preset,
        manifest.obs_dim,
        manifest.action_dim,
        context,
        head,
    );
    model.use_prev_action = opts.method.sees_prev_action();
    model.use_rtg = opts.method.sees_rtg();
    if let Some(h) = opts.model.heads {
        model.heads = h;
    }
    if let Some(m) = opts.model.modes {
        model.modes = m;
    }
    if let Some(p) = opts.model.dropout {
        model.dropout_embedding = p;
        model.dropout_ff = p;
        model.dropout_qkv = p;
    }
    model.validate()?;
    let normalization = normalization_from(manifest, &model);
    let env_args = manifest
        .inputs
        .iter()
        .map(|i| (i.tag.clone(), i.env_args.clone()))
        .collect();
    Ok(RunConfig {
        format: RUN_FORMAT.into(),
        format_version: RUN_FORMAT_VERSION,
        dtpipe_version: env!("CARGO_PKG_VERSION").into(),
        method: opts.method,
        model,
        normalization,
        train: opts.train.clone(),
        data: DataInfo {
            dir: opts.data.display().to_string(),
            manifest_sha256,
            obs_keys: manifest.obs_keys.clone(),
            obs_dim: manifest.obs_dim,
            action_dim: manifest.action_dim,
            token_dim: manifest.token_dim,
            context,
            prev_action: manifest.prev_action,
            train_windows: plan.train_rows,
            valid_windows: plan.valid_rows,
            train_episodes: plan.train_episodes,
            valid_episodes: plan.valid_episodes,
            split_rule: plan.split_rule.clone(),
            filter_threshold: plan.filter_threshold,
            reward: manifest.reward,
            env_args,
        },
        target_returns: percentiles_0_to_100(&plan.train_returns),
        device: device_name(opts.device),
        threads: opts.threads,
    })
}

fn episode_filter(method: Method, train: &TrainConfig) -> EpisodeFilter {
    match method {
        Method::FilteredBc => EpisodeFilter::TopFraction(train.filter_top),
        _ => EpisodeFilter::All,
    }
}

/// Builds the model for `config` on `device` with its parameters seeded by `seed`.
pub fn build_model(
    config: &RunConfig,
    device: Device,
) -> Result<(nn::VarStore, DecisionTransformer)> {
    crate::random::with_seed(derive_seed(&[config.train.seed]), || {
        let vs = nn::VarStore::new(device);
        let model = DecisionTransformer::new(&vs.root(), &config.model, &config.normalization)?;
        Ok((vs, model))
    })
}

/// Loads a run's model from one of its checkpoints (`last`, `best`, or a path).
pub fn load_run_model(
    run: &Path,
    checkpoint: &str,
    device: Device,
) -> Result<(RunConfig, nn::VarStore, DecisionTransformer)> {
    let config = RunConfig::load(run)?;
    let path = checkpoint_path(run, checkpoint);
    let (mut vs, model) = build_model(&config, device)?;
    let tensors = read_checkpoint(&path)?;
    load_model_weights(&mut vs, &tensors, &path)?;
    Ok((config, vs, model))
}

fn check_data_matches(
    config: &RunConfig,
    manifest: &Manifest,
    sha: &str,
    data: &Path,
) -> Result<()> {
    if config.data.manifest_sha256 != sha {
        bail!(
            "{}: its manifest (sha256 {}) is not the one this run was trained on ({}); resume \
             with the same dataset or start a new run",
            data.join(MANIFEST_FILE).display(),
            short_hash(sha),
            short_hash(&config.data.manifest_sha256)
        );
    }
    if config.data.token_dim != manifest.token_dim {
        bail!(
            "dataset tokens are {} wide, the run's {}",
            manifest.token_dim,
            config.data.token_dim
        );
    }
    Ok(())
}

/// The shard check running beside the data plan: verified shards and the time it took.
type Verifying = std::thread::JoinHandle<Result<(dtpipe_dataset::Verified, std::time::Duration)>>;

/// Starts checking the shards that context `k` reads against the manifest on another thread,
/// when the options ask for it.
fn start_verify(opts: &TrainOptions, manifest: &Manifest, k: usize) -> Option<Verifying> {
    opts.verify_data.then(|| {
        let (dir, manifest) = (opts.data.clone(), manifest.clone());
        std::thread::spawn(move || {
            let started = Instant::now();
            dtpipe_dataset::verify_shards(&dir, &manifest.shards_for(k))
                .map(|v| (v, started.elapsed()))
        })
    })
}

/// A failed read of the data as the shard check explains it: a changed shard is the cause
/// to report (it names the file and what to rerun), else `e` itself.
fn corrupt_or(verifying: &mut Option<Verifying>, e: anyhow::Error) -> anyhow::Error {
    if let Some(handle) = verifying.take()
        && let Ok(Err(corrupt)) = handle.join()
    {
        return corrupt;
    }
    e
}

/// libtorch's random generator is one per process: runs in one process take turns, or their
/// initializations and dropout masks would interleave and neither would be reproducible.
static ONE_RUN_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Trains (or resumes) a run as `opts` says.
pub fn train(opts: &TrainOptions) -> Result<TrainReport> {
    if opts.pause_at == Some(0) {
        bail!("--pause-at must be at least 1");
    }
    let _turn = ONE_RUN_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    // Another process training into the same directory (a second experiment file over the
    // same runs, a second shell) would set it aside or interleave its checkpoints.
    let _hold = dtpipe_core::RunLock::acquire(&opts.out)?;
    for stale in dtpipe_core::restore_stale_set_asides(&opts.out) {
        tracing::warn!(
            "{}: a replacement of it by a process no longer running never finished; the run it \
             replaced is back (from {})",
            opts.out.display(),
            stale.display()
        );
    }
    // `--overwrite` of an existing run: the old run is set aside, not deleted, until the new one
    // is complete (finished, or stopped with its checkpoint); a failure puts it back.
    let replacing = !opts.resume
        && opts.overwrite
        && opts.out.join(CONFIG_FILE).exists()
        && opts.train.validate().is_ok();
    let aside = if replacing {
        Some(dtpipe_core::SetAside::new(&opts.out)?)
    } else {
        None
    };
    let result = train_into(opts);
    match (aside, &result) {
        (Some(aside), Ok(_)) => aside.commit()?,
        (Some(aside), Err(_)) => aside.restore().with_context(|| {
            format!(
                "the new run failed and the old one could not be put back in {}",
                opts.out.display()
            )
        })?,
        (None, _) => {}
    }
    result
}

fn train_into(opts: &TrainOptions) -> Result<TrainReport> {
    opts.train.validate()?;
    if opts.threads > 0 {
        tch::set_num_threads(opts.threads as i32);
    }
    if let Device::Cuda(_) = opts.device
        && !tch::Cuda::is_available()
    {
        bail!("--device cuda: this libtorch has no CUDA device (a CPU-only build, or no GPU)");
    }
    let manifest = Manifest::load(&opts.data)?;
    let manifest_sha = sha256_file(&opts.data.join(MANIFEST_FILE))
        .with_context(|| format!("cannot hash {}", opts.data.join(MANIFEST_FILE).display()))?;
    let run = &opts.out;
    let config_exists = run.join(CONFIG_FILE).exists();

    let mut verifying = None;
    let (config, resume_from, plan) = if opts.resume {
        if !config_exists {
            bail!(
                "--resume: {} holds no run ({} is missing)",
                run.display(),
                CONFIG_FILE
            );
        }
        let mut config = RunConfig::load(run)?;
        check_data_matches(&config, &manifest, &manifest_sha, &opts.data)?;
        // A longer schedule is the one thing a resume may change.
        config.train.steps = opts.train.steps;
        let last = checkpoint_path(run, "last");
        if !last.exists() {
            bail!("--resume: {} has no checkpoint yet", last.display());
        }
        verifying = start_verify(opts, &manifest, config.model.context);
        let plan = DataPlan::new(
            &opts.data,
            &manifest,
            config.model.context,
            episode_filter(config.method, &config.train),
            &config.train.oversample,
        )
        .map_err(|e| corrupt_or(&mut verifying, e))?;
        (config, Some(last), plan)
    } else {
        if run.exists() && std::fs::read_dir(run)?.next().is_some() {
            if !opts.overwrite {
                bail!(
                    "{} exists and is not empty; pass --resume to continue it or --overwrite \
                     to start over",
                    run.display()
                );
            }
            if !config_exists {
                bail!(
                    "--overwrite: {} is not a dtpipe run directory (no {CONFIG_FILE}); \
                     refusing to delete it",
                    run.display()
                );
            }
            std::fs::remove_dir_all(run)
                .with_context(|| format!("cannot remove {}", run.display()))?;
        }
        let context = opts.method.fixed_context().unwrap_or(opts.context);
        if manifest.windows(context).is_some() {
            verifying = start_verify(opts, &manifest, context);
        }
        let plan = DataPlan::new(
            &opts.data,
            &manifest,
            context,
            episode_filter(opts.method, &opts.train),
            &opts.train.oversample,
        )
        .map_err(|e| corrupt_or(&mut verifying, e))?;
        let mut config = fresh_config(opts, &manifest, &plan, manifest_sha.clone())?;
        if let Some(epochs) = opts.epochs {
            anyhow::ensure!(epochs > 0.0, "--epochs must be positive");
            let batch = config.train.batch as f64;
            config.train.steps = ((epochs * plan.train_rows as f64) / batch).ceil().max(1.0) as u64;
        }
        (config, None, plan)
    };

    let train_cfg = config.train.clone();
    let k = config.model.context;
    let plan = Arc::new(plan);
    let valid = load_valid(&plan, train_cfg.max_valid_windows)
        .map_err(|e| corrupt_or(&mut verifying, e))?;

    let (mut vs, model) = build_model(&config, opts.device)?;
    let mut optimizer = AdamW::new(
        &vs,
        train_cfg.beta1,
        train_cfg.beta2,
        train_cfg.eps,
        train_cfg.weight_decay,
    );
    let mut average = (train_cfg.ema_decay > 0.0).then(|| WeightAverage::new(&vs));
    let mut state = TrainerState {
        step: 0,
        best_val_loss: f64::INFINITY,
    };
    if let Some(handle) = verifying {
        let (v, took) = handle
            .join()
            .map_err(|_| anyhow::anyhow!("the shard check panicked"))??;
        tracing::info!(
            "verified {} shards ({:.1} MB) against the manifest in {:.2} s",
            v.shards,
            v.bytes as f64 / 1e6,
            took.as_secs_f64()
        );
    }
    std::fs::create_dir_all(run.join(CHECKPOINT_DIR))
        .with_context(|| format!("cannot create {}", run.display()))?;
    if let Some(path) = &resume_from {
        let tensors = read_checkpoint(path)?;
        match &mut average {
            // The optimizer continues its own weights; the policy is the average.
            Some(average) => {
                if !tensors.keys().any(|k| k.starts_with(ITERATE_PREFIX)) {
                    bail!(
                        "{}: the run averages its weights (ema_decay {}) but the checkpoint has \
                         no `{ITERATE_PREFIX}*` tensors to continue from",
                        path.display(),
                        train_cfg.ema_decay
                    );
                }
                load_weights(&mut vs, &tensors, ITERATE_PREFIX, path)?;
                average.load(&tensors, MODEL_PREFIX, path)?;
            }
            None => load_model_weights(&mut vs, &tensors, path)?,
        }
        optimizer.load_state(&tensors)?;
        state = load_trainer_state(&tensors, path)?;
        if train_cfg.steps < state.step {
            bail!(
                "--steps {} is below step {}, where the run's last checkpoint is: a resumed run \
                 cannot go back (export an earlier checkpoint instead)",
                train_cfg.steps,
                state.step
            );
        }
        if let Some(at) = opts.pause_at
            && at <= state.step
        {
            bail!(
                "--pause-at {at}: the run's last checkpoint is already at step {}",
                state.step
            );
        }
        tracing::info!("resuming {} at step {}", run.display(), state.step);
    }
    // What a killed earlier run of this directory left (its process is gone).
    let stale: Vec<PathBuf> = [
        run.join(CONFIG_FILE),
        run.join(crate::run::METRICS_FILE),
        run.join(PLOT_FILE),
        checkpoint_path(run, "last"),
        checkpoint_path(run, "best"),
    ]
    .iter()
    .flat_map(|p| dtpipe_core::remove_stale_partials(p))
    .collect();
    if !stale.is_empty() {
        tracing::warn!(
            "removed {} stale temporary file(s) of processes no longer running: {}",
            stale.len(),
            stale
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    config.save(run)?;
    let mut metrics = MetricsLog::open(run, state.step)?;
    tracing::info!(
        "{} {:?} K={k} head={}: {} training windows ({} episodes), {} held out ({} episodes; {})",
        config.method.name(),
        opts.preset,
        config.model.head.name(),
        plan.train_rows,
        plan.train_episodes,
        plan.valid_rows,
        plan.valid_episodes,
        plan.split_rule
    );
    if !train_cfg.oversample.is_empty() {
        let share = |n: u64| 100.0 * n as f64 / plan.train_rows.max(1) as f64;
        let per_source: Vec<String> = plan
            .source_windows
            .iter()
            .map(|(tag, &n)| {
                let times = train_cfg.oversample.get(tag).copied().unwrap_or(1);
                format!("{tag} {n} ({:.0}%, ×{times})", share(n))
            })
            .collect();
        tracing::info!("oversampled: per epoch {}", per_source.join(", "));
    }
    if let Some(threshold) = plan.filter_threshold {
        tracing::info!(
            "filtered-bc: trains on the episodes with return ≥ {threshold}; its normalization \
             uses the statistics of the whole training split (manifest), as the other methods do"
        );
    }

    let loader = Loader::start(
        plan.clone(),
        train_cfg.batch,
        train_cfg.shuffle_buffer,
        train_cfg.prefetch,
        train_cfg.seed,
        state.step * train_cfg.batch as u64,
    )?;
    let progress = if opts.progress {
        let bar = ProgressBar::new(train_cfg.steps);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps {msg} (eta {eta})",
            )
            .expect("static template"),
        );
        bar.set_position(state.step);
        bar
    } else {
        ProgressBar::hidden()
    };

    let (d, a) = (config.model.token_dim, config.model.action_dim);
    let device = opts.device;
    let mut interval = Interval::default();
    let mut last_train_loss = f64::NAN;
    let mut last_samples_per_s = 0.0;
    let mut total_wait = 0.0;
    let mut total_time = 0.0;
    let mut interrupted = false;
    let until = opts
        .pause_at
        .map_or(train_cfg.steps, |p| p.min(train_cfg.steps));

    while state.step < until {
        let t0 = Instant::now();
        let batch = loader.next_batch()?;
        let waited = t0.elapsed().as_secs_f64();
        let (tokens, actions, pad) = tensors(&batch, k, d, a, device);
        let lr = train_cfg.lr_at(state.step);
        // Dropout draws from libtorch's global generator; seeding it per step makes a resumed
        // run draw what the uninterrupted run would have (the backward pass draws nothing).
        let dropout_seed = derive_seed(&[train_cfg.seed, SEED_DROPOUT, state.step]);
        let loss = crate::random::with_seed(dropout_seed, || {
            model.forward(&tokens, &pad, true).loss(&actions, &pad)
        });
        let mut grads = optimizer.gradients(&loss);
        let grad_norm = AdamW::clip_grad_norm(&mut grads, train_cfg.grad_clip);
        optimizer.step(&mut grads, lr);
        if let Some(average) = &mut average {
            average.update(train_cfg.ema_decay_at(state.step + 1));
        }
        let loss_value = loss.double_value(&[]);
        if !loss_value.is_finite() {
            bail!(
                "training loss is {loss_value} at step {} (lr {lr:.2e}); the last checkpoint \
                 is intact",
                state.step + 1
            );
        }
        state.step += 1;
        let elapsed = t0.elapsed().as_secs_f64();
        interval.add(loss_value, grad_norm, batch.rows, waited, elapsed);
        total_wait += waited;
        total_time += elapsed;

        let stop_now = opts
            .stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::Relaxed));
        let finished = state.step == train_cfg.steps;
        // A pause or a Ctrl-C logs and checkpoints where it stops but validates only where the
        // whole run would, so a resumed run's best-validation checkpoint is the unbroken one's.
        let stopping = !finished && (stop_now || state.step == until);
        let mut val_loss = None;
        if state.step.is_multiple_of(train_cfg.eval_every) || finished {
            let score = || validation_loss(&model, &valid, train_cfg.batch, device);
            val_loss = match &average {
                Some(average) => average.with_average_weights(score),
                None => score(),
            };
            if let Some(v) = val_loss
                && v < state.best_val_loss
            {
                state.best_val_loss = v;
                let best = checkpoint_path(run, "best");
                save_checkpoint(&best, &vs, average.as_ref(), &optimizer, state)?;
            }
        }
        if state.step.is_multiple_of(train_cfg.log_every)
            || finished
            || stopping
            || val_loss.is_some()
        {
            let row = interval.row(state.step, lr, val_loss);
            last_train_loss = row.train_loss;
            last_samples_per_s = row.samples_per_s;
            metrics.append(&row)?;
            progress.set_message(format!(
                "loss {:.4}{} · {:.0} samples/s",
                row.train_loss,
                val_loss
                    .map(|v| format!(" (val {v:.4})"))
                    .unwrap_or_default(),
                row.samples_per_s
            ));
            interval = Interval::default();
        }
        if train_cfg.keep_every > 0 && state.step.is_multiple_of(train_cfg.keep_every) {
            let kept = checkpoint_path(run, &kept_checkpoint(state.step));
            save_checkpoint(&kept, &vs, average.as_ref(), &optimizer, state)?;
        }
        if state.step.is_multiple_of(train_cfg.checkpoint_every) || finished || stopping {
            let last = checkpoint_path(run, "last");
            save_checkpoint(&last, &vs, average.as_ref(), &optimizer, state)?;
            let rows = read_metrics(run)?;
            plot_losses(
                &rows,
                &run.join(PLOT_FILE),
                &format!(
                    "{} K={k} ({})",
                    config.method.name(),
                    config.model.head.name()
                ),
            )?;
        }
        progress.set_position(state.step);
        if stop_now {
            interrupted = true;
            break;
        }
    }
    progress.finish_and_clear();
    drop(loader);
    Ok(TrainReport {
        run: run.clone(),
        step: state.step,
        last_train_loss,
        best_val_loss: state.best_val_loss,
        interrupted,
        paused: !interrupted && state.step < train_cfg.steps,
        steps: train_cfg.steps,
        data_wait: if total_time > 0.0 {
            total_wait / total_time
        } else {
            0.0
        },
        samples_per_s: last_samples_per_s,
    })
}

/// Sums since the last metrics row.
#[derive(Debug, Default)]
struct Interval {
    steps: u64,
    loss: f64,
    grad_norm: f64,
    samples: usize,
    wait: f64,
    time: f64,
}

impl Interval {
    fn add(&mut self, loss: f64, grad_norm: f64, samples: usize, wait: f64, time: f64) {
        self.steps += 1;
        self.loss += loss;
        self.grad_norm += grad_norm;
        self.samples += samples;
        self.wait += wait;
        self.time += time;
    }

    fn row(&self, step: u64, lr: f64, val_loss: Option<f64>) -> MetricsRow {
        let n = self.steps.max(1) as f64;
        MetricsRow {
            step,
            train_loss: self.loss / n,
            val_loss,
            lr,
            grad_norm: self.grad_norm / n,
            samples_per_s: if self.time > 0.0 {
                self.samples as f64 / self.time
            } else {
                0.0
            },
            data_wait: if self.time > 0.0 {
                self.wait / self.time
            } else {
                0.0
            },
            machine: Some(dtpipe_core::machine::this_machine().to_string()),
        }
    }
}
