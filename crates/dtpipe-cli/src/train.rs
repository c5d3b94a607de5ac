//! `dtpipe train`: flags (over an optional TOML file) → `dtpipe_train::train`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};
use clap::ValueEnum;
use dtpipe_train::config::{HeadKind, Method, Preset, Schedule, TrainConfig};
use dtpipe_train::{ModelOverrides, RunConfig, TrainOptions};
use serde::Deserialize;
use tch::Device;

/// Options are `Option`s so that a `--config` file can supply them; each one's default (what
/// applies when neither gives it) is in its help text, from `TrainConfig::default()`.
#[derive(clap::Args)]
pub struct Args {
    /// A dataset directory written by `dtpipe preprocess`. Required (or `data` in --config),
    /// except with --resume [default there: the run's own].
    #[arg(long)]
    data: Option<PathBuf>,
    /// The run directory to create (or continue, with --resume). Required (or `out` in
    /// --config).
    #[arg(long)]
    out: Option<PathBuf>,
    /// A TOML file with any of these options (flags given here win), e.g. pipelines/*.toml
    /// [default: none].
    #[arg(long)]
    config: Option<PathBuf>,
    /// dt, or a baseline: bc (K=1, no RTG, no previous action), bc-action, filtered-bc, rcbc
    /// (K=1, RTG, no previous action)
    /// [default: dt].
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// Context length K (the DT; baselines use 1). The dataset needs windows for it
    /// [default: 20].
    #[arg(long)]
    context: Option<usize>,
    /// Model size: tiny (tests), small (d=200, 3 layers), large (d=512, 4 layers)
    /// [default: small].
    #[arg(long, value_enum)]
    preset: Option<PresetArg>,
    /// Policy head (default: gmm for dt/rcbc, gaussian for the BC baselines).
    #[arg(long, value_enum)]
    head: Option<HeadArg>,
    /// Attention heads (must divide the model width) [default: the preset's, 8 for small and
    /// large].
    #[arg(long)]
    heads: Option<usize>,
    /// GMM modes [default: 5].
    #[arg(long)]
    modes: Option<usize>,
    /// Dropout on the embedding, FF and QKV [default: 0.05].
    #[arg(long)]
    dropout: Option<f64>,
    /// Optimizer steps [default: 10000].
    #[arg(long, conflicts_with = "epochs")]
    steps: Option<u64>,
    /// Passes over the training windows, instead of --steps [default: none: --steps].
    #[arg(long)]
    epochs: Option<f64>,
    /// Windows per optimizer step [default: 256].
    #[arg(long)]
    batch: Option<usize>,
    /// AdamW learning rate after warmup [default: 0.0005].
    #[arg(long)]
    lr: Option<f64>,
    /// AdamW weight decay, on linear weight matrices only [default: 0.0001].
    #[arg(long)]
    weight_decay: Option<f64>,
    /// Linear warmup from ~0 over this many steps [default: 2000].
    #[arg(long)]
    warmup_steps: Option<u64>,
    /// After warmup: constant or cosine (to zero at the last step) [default: constant].
    #[arg(long, value_enum)]
    schedule: Option<ScheduleArg>,
    /// Global gradient-norm clip [default: 5.0].
    #[arg(long)]
    grad_clip: Option<f64>,
    /// Seeds the initialization, dropout and the order of the training windows [default: 0].
    #[arg(long)]
    seed: Option<u64>,
    /// Write a metrics row every N steps [default: 10].
    #[arg(long)]
    log_every: Option<u64>,
    /// Validation loss every N steps [default: 500].
    #[arg(long)]
    eval_every: Option<u64>,
    /// Save the `last` checkpoint every N steps [default: 1000].
    #[arg(long)]
    checkpoint_every: Option<u64>,
    /// Also keep a checkpoint `step-N` at every multiple N of this, for learning curves
    /// (`--checkpoint step-N` at export); 0 keeps none [default: 0].
    #[arg(long)]
    keep_every: Option<u64>,
    /// Rows in the loader's shuffle buffer [default: 32768].
    #[arg(long)]
    shuffle_buffer: Option<usize>,
    /// filtered-bc: the fraction of training episodes kept, best returns first [default: 0.1].
    #[arg(long)]
    filter_top: Option<f64>,
    /// Repeat every training window of these sources N times per epoch, e.g. `ph=10,mh=5`
    /// (sources not named: once), to shift a mixed dataset towards its better sources; in
    /// --config a table, `oversample = { ph = 10 }` [default: none].
    #[arg(long, value_parser = parse_oversample_arg)]
    oversample: Option<BTreeMap<String, u32>>,
    /// Keep an exponential moving average of the weights with this decay (e.g. 0.999, about
    /// the last 1000 steps) and make it the policy: validation, the `best` checkpoint and the
    /// export use it; 0 turns it off [default: 0].
    #[arg(long)]
    ema_decay: Option<f64>,
    /// cpu, cuda or cuda:N [default: cpu].
    #[arg(long)]
    device: Option<String>,
    /// Intra-op threads for libtorch [default: the CPU count; see README "Training speed"].
    #[arg(long)]
    threads: Option<usize>,
    /// Continue the run in --out from its last checkpoint (optimizer state included). Needs only
    /// --out (the dataset is the run's own); any other option given must equal the run's, except
    /// --steps, which may extend it.
    #[arg(long)]
    resume: bool,
    /// Stop at step N of the schedule with a checkpoint and exit 0, as a finished segment: the
    /// schedule stays --steps long (the learning rate at every step is the whole run's), and
    /// `--resume` ends with the weights and checkpoints of a run that did not pause (its
    /// metrics rows too when N is a multiple of --log-every). For evaluating a kept checkpoint
    /// before training on [default: train to the end].
    #[arg(long, value_name = "N")]
    pause_at: Option<u64>,
    /// Replace an existing run directory in --out: the old run is set aside until the new one
    /// finishes (or is stopped with a checkpoint), and put back if it fails.
    #[arg(long)]
    overwrite: bool,
    /// Skip checking the dataset's shards against the manifest's sha256 before the first step.
    #[arg(long)]
    no_verify: bool,
}

/// The TOML form of the same options (kebab-case or snake_case keys).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct FileArgs {
    #[serde(alias = "data_dir")]
    data: Option<PathBuf>,
    out: Option<PathBuf>,
    method: Option<Method>,
    context: Option<usize>,
    preset: Option<Preset>,
    head: Option<HeadKind>,
    heads: Option<usize>,
    modes: Option<usize>,
    dropout: Option<f64>,
    steps: Option<u64>,
    epochs: Option<f64>,
    batch: Option<usize>,
    lr: Option<f64>,
    #[serde(alias = "weight_decay")]
    weight_decay: Option<f64>,
    #[serde(alias = "warmup_steps")]
    warmup_steps: Option<u64>,
    schedule: Option<Schedule>,
    #[serde(alias = "grad_clip")]
    grad_clip: Option<f64>,
    seed: Option<u64>,
    #[serde(alias = "log_every")]
    log_every: Option<u64>,
    #[serde(alias = "eval_every")]
    eval_every: Option<u64>,
    #[serde(alias = "checkpoint_every")]
    checkpoint_every: Option<u64>,
    #[serde(alias = "keep_every")]
    keep_every: Option<u64>,
    #[serde(alias = "shuffle_buffer")]
    shuffle_buffer: Option<usize>,
    #[serde(alias = "filter_top")]
    filter_top: Option<f64>,
    oversample: Option<BTreeMap<String, u32>>,
    #[serde(alias = "ema_decay")]
    ema_decay: Option<f64>,
    device: Option<String>,
    threads: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
enum MethodArg {
    Dt,
    Bc,
    BcAction,
    FilteredBc,
    Rcbc,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Dt => Method::Dt,
            MethodArg::Bc => Method::Bc,
            MethodArg::BcAction => Method::BcAction,
            MethodArg::FilteredBc => Method::FilteredBc,
            MethodArg::Rcbc => Method::Rcbc,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum PresetArg {
    Tiny,
    Small,
    Large,
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Tiny => Preset::Tiny,
            PresetArg::Small => Preset::Small,
            PresetArg::Large => Preset::Large,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum HeadArg {
    Gmm,
    Gaussian,
    Deterministic,
}

impl From<HeadArg> for HeadKind {
    fn from(h: HeadArg) -> Self {
        match h {
            HeadArg::Gmm => HeadKind::Gmm,
            HeadArg::Gaussian => HeadKind::Gaussian,
            HeadArg::Deterministic => HeadKind::Deterministic,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum ScheduleArg {
    Constant,
    Cosine,
}

impl From<ScheduleArg> for Schedule {
    fn from(s: ScheduleArg) -> Self {
        match s {
            ScheduleArg::Constant => Schedule::Constant,
            ScheduleArg::Cosine => Schedule::Cosine,
        }
    }
}

fn read_file(path: &Path) -> Result<FileArgs> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{}: not a valid train config", path.display()))
}

fn parse_device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" => Ok(Device::Cuda(0)),
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => Ok(Device::Cuda(i)),
            _ => bail!("--device {other}: expected cpu, cuda or cuda:N"),
        },
    }
}

/// Intra-op threads when not given: see the README's training benchmark for why.
fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// `--weight-decay` for the config key `weight_decay` (the flags are the keys' names).
fn flag_of(key: &str) -> String {
    format!("--{}", key.replace('_', "-"))
}

fn oversample_or_none(oversample: &BTreeMap<String, u32>) -> String {
    match oversample.is_empty() {
        true => "none".into(),
        false => dtpipe_train::config::oversample_text(oversample),
    }
}

fn parse_oversample_arg(text: &str) -> Result<BTreeMap<String, u32>, String> {
    dtpipe_train::config::parse_oversample(text).map_err(|e| e.to_string())
}

/// A config value as a flag would spell it (`0.01`, `cosine`).
fn json_text(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// The schedule the options give, `args` over `file` over `base` (the defaults for a fresh run,
/// the run's own on resume).
fn train_config(args: &Args, file: &FileArgs, base: &TrainConfig) -> TrainConfig {
    let b = base.clone();
    TrainConfig {
        steps: args.steps.or(file.steps).unwrap_or(b.steps),
        batch: args.batch.or(file.batch).unwrap_or(b.batch),
        lr: args.lr.or(file.lr).unwrap_or(b.lr),
        weight_decay: args
            .weight_decay
            .or(file.weight_decay)
            .unwrap_or(b.weight_decay),
        warmup_steps: args
            .warmup_steps
            .or(file.warmup_steps)
            .unwrap_or(b.warmup_steps),
        schedule: args
            .schedule
            .map(Schedule::from)
            .or(file.schedule)
            .unwrap_or(b.schedule),
        grad_clip: args.grad_clip.or(file.grad_clip).unwrap_or(b.grad_clip),
        seed: args.seed.or(file.seed).unwrap_or(b.seed),
        log_every: args.log_every.or(file.log_every).unwrap_or(b.log_every),
        eval_every: args.eval_every.or(file.eval_every).unwrap_or(b.eval_every),
        checkpoint_every: args
            .checkpoint_every
            .or(file.checkpoint_every)
            .unwrap_or(b.checkpoint_every),
        keep_every: args.keep_every.or(file.keep_every).unwrap_or(b.keep_every),
        shuffle_buffer: args
            .shuffle_buffer
            .or(file.shuffle_buffer)
            .unwrap_or(b.shuffle_buffer),
        filter_top: args.filter_top.or(file.filter_top).unwrap_or(b.filter_top),
        oversample: args
            .oversample
            .clone()
            .or(file.oversample.clone())
            .unwrap_or(b.oversample.clone()),
        ema_decay: args.ema_decay.or(file.ema_decay).unwrap_or(b.ema_decay),
        ..b
    }
}

/// On `--resume`, every option given (as a flag or in `--config`) must equal the run's own:
/// a resumed run continues the same schedule bit for bit, and only `--steps` may extend it.
fn check_resume_flags(args: &Args, file: &FileArgs, saved: &RunConfig) -> Result<()> {
    let (m, t) = (&saved.model, &saved.train);
    if args.epochs.or(file.epochs).is_some() {
        bail!("--epochs cannot be given with --resume (extend the run with --steps)");
    }
    let text = |v: &dyn std::fmt::Display| v.to_string();
    let mut given: Vec<(String, Option<String>, String)> = vec![
        (
            "--method".into(),
            args.method
                .map(Method::from)
                .or(file.method)
                .map(|v| text(&v.name())),
            saved.method.name().into(),
        ),
        (
            "--head".into(),
            args.head
                .map(HeadKind::from)
                .or(file.head)
                .map(|v| text(&v.name())),
            m.head.name().into(),
        ),
        (
            "--heads".into(),
            args.heads.or(file.heads).map(|v| text(&v)),
            text(&m.heads),
        ),
        (
            "--modes".into(),
            args.modes.or(file.modes).map(|v| text(&v)),
            text(&m.modes),
        ),
        (
            "--dropout".into(),
            args.dropout.or(file.dropout).map(|v| text(&v)),
            text(&m.dropout_embedding),
        ),
        (
            "--device".into(),
            match args.device.as_deref().or(file.device.as_deref()) {
                // `cuda` is recorded as `cuda:0`: compare what the names mean.
                Some(name) => Some(dtpipe_train::device_name(parse_device(name)?)),
                None => None,
            },
            saved.device.clone(),
        ),
        (
            "--threads".into(),
            args.threads.or(file.threads).map(|v| text(&v)),
            text(&saved.threads),
        ),
        // By value, not with the schedule's keys below: an empty map (a config file's
        // `oversample = {}`) is left out of the JSON and would leave nothing to compare.
        (
            "--oversample".into(),
            args.oversample
                .as_ref()
                .or(file.oversample.as_ref())
                .map(oversample_or_none),
            oversample_or_none(&t.oversample),
        ),
    ];
    // The schedule: the options given, over the run's own, must give the run's own back (but
    // for `steps`). The keys of `TrainConfig` are the flags' names.
    let asked = serde_json::to_value(train_config(args, file, t))?;
    let theirs = serde_json::to_value(t)?;
    for (key, value) in asked.as_object().expect("a struct").iter() {
        if key != "steps" && key != "oversample" && theirs[key] != *value {
            given.push((
                flag_of(key),
                Some(json_text(value)),
                json_text(&theirs[key]),
            ));
        }
    }
    // K is the method's own for the baselines; the preset is what fixed the sizes.
    if saved.method == Method::Dt {
        given.push((
            "--context".into(),
            args.context.or(file.context).map(|v| text(&v)),
            text(&m.context),
        ));
    }
    if let Some(preset) = args.preset.map(Preset::from).or(file.preset) {
        let (d, ff, layers, _) = preset.sizes();
        if (d, ff, layers) != (m.d_model, m.d_ff, m.layers) {
            bail!(
                "--preset {} differs from the run's model (d = {}, ff = {}, {} layers); only \
                 --steps may change on resume",
                format!("{preset:?}").to_lowercase(),
                m.d_model,
                m.d_ff,
                m.layers
            );
        }
    }
    for (flag, value, theirs) in given {
        if let Some(value) = value
            && value != theirs
        {
            bail!(
                "{flag} {value} differs from the run's {theirs}; only --steps may change on resume"
            );
        }
    }
    Ok(())
}

pub fn run(args: Args) -> Result<()> {
    let file = match &args.config {
        Some(path) => read_file(path)?,
        None => FileArgs::default(),
    };
    let out = args
        .out
        .clone()
        .or(file.out.clone())
        .context("--out is required (or `out` in --config)")?;
    let saved = if args.resume {
        let saved = RunConfig::load(&out)
            .with_context(|| format!("--resume: cannot resume {}", out.display()))?;
        check_resume_flags(&args, &file, &saved)
            .with_context(|| format!("--resume {}", out.display()))?;
        Some(saved)
    } else {
        None
    };
    // A resumed run's dataset is the one its config names (its manifest hash is checked).
    let data = match (args.data.clone().or(file.data.clone()), &saved) {
        (Some(data), _) => data,
        (None, Some(saved)) => {
            let dir = PathBuf::from(&saved.data.dir);
            if !dir.join(dtpipe_dataset::MANIFEST_FILE).exists() {
                bail!(
                    "--resume: the run's dataset `{}` (as it was given when the run started) is \
                     not found from here; pass --data",
                    saved.data.dir
                );
            }
            dir
        }
        (None, None) => bail!("--data is required (or `data` in --config)"),
    };

    let train = match &saved {
        // A resumed run keeps its schedule (checked above); only a new --steps changes it.
        Some(saved) => train_config(&args, &file, &saved.train),
        None => train_config(&args, &file, &TrainConfig::default()),
    };
    let epochs = if args.steps.is_some() {
        None
    } else {
        args.epochs.or(file.epochs)
    };
    let device = parse_device(
        args.device
            .as_deref()
            .or(file.device.as_deref())
            .or(saved.as_ref().map(|c| c.device.as_str()))
            .unwrap_or("cpu"),
    )?;
    let threads = args
        .threads
        .or(file.threads)
        .or(saved.as_ref().map(|c| c.threads))
        .unwrap_or_else(default_threads);

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                eprintln!("\nsecond interrupt: exiting without a checkpoint");
                std::process::exit(130);
            }
            eprintln!("\ninterrupt: saving a checkpoint after this step (again to quit now)");
        })
        .context("cannot install the Ctrl-C handler")?;
    }

    let opts = TrainOptions {
        data,
        out,
        method: args
            .method
            .map(Method::from)
            .or(file.method)
            .unwrap_or(Method::Dt),
        preset: args
            .preset
            .map(Preset::from)
            .or(file.preset)
            .unwrap_or(Preset::Small),
        context: args
            .context
            .or(file.context)
            .unwrap_or(dtpipe_core::config::DEFAULT_CONTEXT),
        model: ModelOverrides {
            head: args.head.map(HeadKind::from).or(file.head),
            heads: args.heads.or(file.heads),
            modes: args.modes.or(file.modes),
            dropout: args.dropout.or(file.dropout),
        },
        train,
        epochs,
        device,
        threads,
        resume: args.resume,
        overwrite: args.overwrite,
        progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
        verify_data: !args.no_verify,
        stop: Some(stop),
        pause_at: args.pause_at,
    };
    let report = dtpipe_train::train(&opts)?;
    println!(
        "{}: step {}, train loss {:.4}, best validation loss {:.4}, {:.0} samples/s, {:.1}% of \
         step time waiting for data",
        report.run.display(),
        report.step,
        report.last_train_loss,
        report.best_val_loss,
        report.samples_per_s,
        100.0 * report.data_wait
    );
    if report.interrupted {
        eprintln!(
            "interrupted at step {}: checkpoint saved; continue with `dtpipe train --out {} \
             --resume`",
            report.step,
            report.run.display(),
        );
        std::process::exit(130);
    }
    if report.paused {
        eprintln!(
            "paused at step {} of {}: continue with `dtpipe train --out {} --resume`",
            report.step,
            report.steps,
            report.run.display(),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_pipeline_configs_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap();
            // Experiment files (`dtpipe experiment`) are checked by that command's tests.
            if path.extension().is_some_and(|e| e == "toml")
                && !dtpipe_experiment::spec::is_experiment_text(&text)
            {
                let file = read_file(&path).unwrap_or_else(|e| panic!("{e:#}"));
                assert!(
                    file.data.is_some() && file.out.is_some(),
                    "{}",
                    path.display()
                );
                seen += 1;
            }
        }
        assert!(seen >= 3, "only {seen} pipeline configs found");
    }

    /// The defaults the help text states are the ones that apply.
    #[test]
    fn the_help_states_the_defaults_that_apply() {
        use clap::CommandFactory;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: Args,
        }
        let help = Cli::command().render_long_help().to_string();
        let d = TrainConfig::default();
        for (flag, value) in [
            ("--steps", d.steps.to_string()),
            ("--batch", d.batch.to_string()),
            ("--lr", d.lr.to_string()),
            ("--weight-decay", d.weight_decay.to_string()),
            ("--warmup-steps", d.warmup_steps.to_string()),
            ("--grad-clip", format!("{:.1}", d.grad_clip)),
            ("--seed", d.seed.to_string()),
            ("--log-every", d.log_every.to_string()),
            ("--eval-every", d.eval_every.to_string()),
            ("--checkpoint-every", d.checkpoint_every.to_string()),
            ("--keep-every", d.keep_every.to_string()),
            ("--shuffle-buffer", d.shuffle_buffer.to_string()),
            ("--filter-top", d.filter_top.to_string()),
            ("--oversample", "none".to_string()),
            ("--ema-decay", d.ema_decay.to_string()),
        ] {
            let at = help
                .find(&format!("{flag} <"))
                .unwrap_or_else(|| panic!("{flag}"));
            let next = help[at + 2..]
                .find("\n      --")
                .map_or(help.len(), |i| at + 2 + i);
            // Wrapped lines joined back.
            let text: Vec<&str> = help[at..next].split_whitespace().collect();
            let text = text.join(" ");
            assert!(
                text.contains(&format!("[default: {value}]")),
                "{flag}: {text}"
            );
        }
    }

    /// `--oversample ph=10,mh=5` and a config file's `oversample = { ph = 10 }` give the same
    /// kind of map; the flag wins over the file; bad text names the flag's form.
    #[test]
    fn oversample_comes_from_the_flag_or_the_file() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: Args,
        }
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("x.toml");
        std::fs::write(&path, "oversample = { ph = 10, mh = 5 }\n").unwrap();
        let file = read_file(&path).unwrap();
        let none = Cli::try_parse_from(["x"]).unwrap().args;
        let from_file = train_config(&none, &file, &TrainConfig::default());
        assert_eq!(
            from_file.oversample,
            BTreeMap::from([("mh".into(), 5), ("ph".into(), 10)])
        );
        let flag = Cli::try_parse_from(["x", "--oversample", "ph=2"])
            .unwrap()
            .args;
        let both = train_config(&flag, &file, &TrainConfig::default());
        assert_eq!(both.oversample, BTreeMap::from([("ph".into(), 2)]));
        let e = Cli::try_parse_from(["x", "--oversample", "ph"])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("TAG=N"), "{e}");
    }

    #[test]
    fn unknown_keys_and_bad_devices_are_errors() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("x.toml");
        std::fs::write(&path, "method = \"dt\"\nlearning_rate = 1.0\n").unwrap();
        let e = format!("{:#}", read_file(&path).unwrap_err());
        assert!(e.contains("learning_rate"), "{e}");
        assert!(parse_device("cuda:1").is_ok_and(|d| d == Device::Cuda(1)));
        assert!(parse_device("gpu").is_err());
    }
}
