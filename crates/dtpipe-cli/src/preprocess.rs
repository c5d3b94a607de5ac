use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::ValueEnum;
use dtpipe_core::{BonusMode, Episode, PrevActionRule, RewardKind, RewardSpec, SuccessSignal};
use dtpipe_dataset::{BuildConfig, DEFAULT_VALID_FRACTION, InputSource, OutputDir, build_dataset};
use dtpipe_robomimic::{DataError, InputShape, RobomimicFile, read_episodes};
use indicatif::{ProgressBar, ProgressStyle};

/// robomimic's low-dim keys that the seed's policies observe (Lift: 3+4+2+10 = 19 dims).
pub const DEFAULT_OBS_KEYS: &str = "robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos,object";

#[derive(clap::Args)]
pub struct Args {
    /// An input robomimic HDF5 file, as `PATH` or `TAG=PATH`; repeat for several ("All" = ph +
    /// mh + mg). Without a tag the file stem is used, or its parent directory's name when stems
    /// repeat (robomimic's downloads are all `<task>/<tier>/low_dim_v15.hdf5`).
    #[arg(long = "input", required = true, value_name = "[TAG=]PATH")]
    inputs: Vec<String>,
    /// Output dataset directory (built under a temporary name, renamed when complete).
    #[arg(long)]
    output: PathBuf,
    /// Context lengths K to build training windows for, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,3,10,20")]
    context: Vec<usize>,
    /// Observation keys to concatenate, in order (each `obs/<key>` in the files).
    #[arg(long, value_delimiter = ',', default_value = DEFAULT_OBS_KEYS)]
    obs_keys: Vec<String>,
    /// Use only the demos of this robomimic filter key (`mask/<KEY>`) in every input
    /// [default: every demo].
    #[arg(long, value_name = "KEY")]
    filter_key: Option<String>,
    /// Reward: semi-sparse (bonus max(H - s, 0) at the first success step s), sparse (1 at the
    /// first success), or stored (the file's rewards unchanged).
    #[arg(long, value_enum, default_value = "semi-sparse")]
    reward: RewardArg,
    /// What marks success: rewards (the sparse task reward >= 1) or dones (the first done flag,
    /// as the seed authors' code does; it also gives failed demos a bonus).
    #[arg(long, value_enum, default_value = "rewards")]
    success_signal: SignalArg,
    /// H in the semi-sparse bonus max(H - s, 0).
    #[arg(long, default_value_t = 500)]
    bonus_horizon: u32,
    /// replace: the bonus is the success step's reward and later rewards are zero (the authors'
    /// code); add: the bonus is added to the env reward (the paper's equation).
    #[arg(long, value_enum, default_value = "replace")]
    bonus_mode: BonusModeArg,
    /// When a token's previous action is zero: episode (only at an episode's first step, the
    /// paper's token s_t ‖ a_{t-1} ‖ R̂_t) or window (at every window's first token, the seed
    /// authors' code). Recorded in the manifest; training and the runtime follow it.
    #[arg(long, value_enum, default_value = "episode")]
    prev_action: PrevActionArg,
    /// Share of each source's episodes held out for validation when no demo is in a `valid`
    /// mask (drawn with --seed; the manifest lists the held-out episodes).
    #[arg(long, default_value_t = DEFAULT_VALID_FRACTION)]
    valid_fraction: f64,
    /// Rows per Parquet file.
    #[arg(long, default_value_t = 32768)]
    shard_rows: usize,
    /// Seed of the shuffle of window rows across shards (same seed → byte-identical shards).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Replace an existing output directory (only once the new one is complete).
    #[arg(long)]
    overwrite: bool,
}

#[derive(Clone, Copy, ValueEnum)]
enum PrevActionArg {
    Episode,
    Window,
}

#[derive(Clone, Copy, ValueEnum)]
enum RewardArg {
    SemiSparse,
    Sparse,
    Stored,
}

#[derive(Clone, Copy, ValueEnum)]
enum SignalArg {
    Rewards,
    Dones,
}

#[derive(Clone, Copy, ValueEnum)]
enum BonusModeArg {
    Replace,
    Add,
}

impl Args {
    fn reward_spec(&self) -> RewardSpec {
        RewardSpec {
            kind: match self.reward {
                RewardArg::SemiSparse => RewardKind::SemiSparse,
                RewardArg::Sparse => RewardKind::Sparse,
                RewardArg::Stored => RewardKind::Stored,
            },
            success_signal: match self.success_signal {
                SignalArg::Rewards => SuccessSignal::Rewards,
                SignalArg::Dones => SuccessSignal::Dones,
            },
            bonus_horizon: self.bonus_horizon,
            bonus_mode: match self.bonus_mode {
                BonusModeArg::Replace => BonusMode::Replace,
                BonusModeArg::Add => BonusMode::Add,
            },
        }
    }
}

/// Resolves `[TAG=]PATH` arguments to (tag, path), refusing repeated tags.
pub fn resolve_tags(inputs: &[String]) -> Result<Vec<(String, PathBuf)>> {
    let parsed: Vec<(Option<String>, PathBuf)> = inputs
        .iter()
        .map(|s| match s.split_once('=') {
            Some((tag, path)) if !tag.is_empty() && !tag.contains('/') => {
                (Some(tag.to_owned()), PathBuf::from(path))
            }
            _ => (None, PathBuf::from(s)),
        })
        .collect();
    let stem = |p: &Path| {
        p.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let stems: Vec<String> = parsed.iter().map(|(_, p)| stem(p)).collect();
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for ((tag, path), s) in parsed.iter().zip(&stems) {
        let tag = match tag {
            Some(t) => t.clone(),
            None if stems.iter().filter(|x| *x == s).count() > 1 => path
                .canonicalize()
                .unwrap_or_else(|_| path.clone())
                .parent()
                .and_then(|p| p.file_name())
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| s.clone()),
            None => s.clone(),
        };
        if tag.is_empty() || tag.contains(['/', '=', '\\']) {
            bail!(
                "input {}: cannot use `{tag}` as a source tag; give one as TAG=PATH",
                path.display()
            );
        }
        if !seen.insert(tag.clone()) {
            bail!("two inputs have the source tag `{tag}`; give distinct tags as TAG=PATH");
        }
        out.push((tag, path.clone()));
    }
    Ok(out)
}

pub fn run(args: Args) -> Result<()> {
    if args.context.is_empty() || args.context.contains(&0) {
        bail!("--context needs positive context lengths, e.g. 1,3,10,20");
    }
    if !(0.0..1.0).contains(&args.valid_fraction) {
        bail!("--valid-fraction {} is not in [0, 1)", args.valid_fraction);
    }
    if args.output.exists() && !args.overwrite {
        bail!(
            "output {} already exists (pass --overwrite to replace it)",
            args.output.display()
        );
    }
    let mut contexts = args.context.clone();
    contexts.sort_unstable();
    contexts.dedup();
    let inputs = resolve_tags(&args.inputs)?;
    let started = std::time::Instant::now();

    let mut episodes = Vec::new();
    let mut sources = Vec::new();
    let mut first_shape: Option<InputShape> = None;
    // Hash the inputs on other threads while HDF5 (which takes a global lock) reads them.
    let hashes: Vec<_> = inputs
        .iter()
        .map(|(_, path)| {
            let path = path.clone();
            std::thread::spawn(move || dtpipe_dataset::sha256_file(&path))
        })
        .collect();
    for ((tag, path), hash) in inputs.iter().zip(hashes) {
        let file = RobomimicFile::open(path)?;
        let mut eps = read_episodes(&file, tag, &args.obs_keys, args.filter_key.as_deref())?;
        let shape = InputShape::of(&file, &eps, &args.obs_keys)?;
        match &first_shape {
            None => first_shape = Some(shape),
            Some(first) => first.check_same(&shape)?,
        }
        let env_args: serde_json::Value = serde_json::from_str(file.env_args()).map_err(|e| {
            DataError::file(path, format!("env_args is not JSON: {e}")).key("data.attrs/env_args")
        })?;
        let bytes = std::fs::metadata(path)
            .with_context(|| format!("cannot stat {}", path.display()))?
            .len();
        sources.push(InputSource {
            tag: tag.clone(),
            file: path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            sha256: hash
                .join()
                .expect("hashing thread")
                .with_context(|| format!("cannot hash {}", path.display()))?,
            bytes,
            env_args,
            demos_in_file: file.demo_names().len(),
            demos_used: eps.len(),
            filter_key: args.filter_key.clone(),
            masks: file.masks().keys().cloned().collect(),
        });
        tracing::info!(
            "read {}: {} demos, {} steps (source `{tag}`)",
            path.display(),
            eps.len(),
            eps.iter().map(Episode::len).sum::<usize>()
        );
        episodes.append(&mut eps);
    }
    let obs_keys = first_shape.expect("at least one input").obs;

    let steps: usize = episodes.iter().map(Episode::len).sum();
    tracing::info!(
        "read {} episodes, {steps} steps in {:.2} s",
        episodes.len(),
        started.elapsed().as_secs_f64()
    );
    let started = std::time::Instant::now();
    let total_rows = (steps * (1 + contexts.len())) as u64;
    let bar = ProgressBar::new(total_rows).with_style(
        ProgressStyle::with_template(
            "{spinner} writing rows {bar:30} {human_pos}/{human_len} {per_sec} eta {eta}",
        )
        .expect("valid template"),
    );
    let out = OutputDir::create(&args.output, args.overwrite)?;
    crate::report_stale(out.stale_removed());
    let config = BuildConfig {
        contexts,
        obs_keys,
        reward: args.reward_spec(),
        shard_rows: args.shard_rows,
        seed: args.seed,
        prev_action: match args.prev_action {
            PrevActionArg::Episode => PrevActionRule::Episode,
            PrevActionArg::Window => PrevActionRule::Window,
        },
        valid_fraction: args.valid_fraction,
    };
    let manifest = build_dataset(out.path(), sources, &episodes, &config, &|rows| {
        bar.inc(rows)
    })?;
    bar.finish_and_clear();
    tracing::info!(
        "wrote {total_rows} rows in {:.2} s",
        started.elapsed().as_secs_f64()
    );
    let dest = out.commit()?;
    if manifest.split.valid_episodes == 0 {
        eprintln!(
            "warning: no episode is held out for validation ({}): training reports no validation \
             loss and writes no `best` checkpoint",
            manifest.split.description
        );
    }
    println!(
        "{}: {} episodes ({} successful), {} steps, windows for K = {:?}; return p95 = {:.1}",
        dest.display(),
        manifest.counts.episodes,
        manifest.counts.successful_episodes,
        manifest.counts.steps,
        manifest.windows.iter().map(|w| w.k).collect::<Vec<_>>(),
        manifest.return_percentile(95).unwrap_or(f32::NAN)
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tags_come_from_stems_then_parent_directories() {
        let t = resolve_tags(&["a/lift_ph.hdf5".into(), "b/lift_mh.hdf5".into()]).unwrap();
        assert_eq!(
            t.iter().map(|x| x.0.as_str()).collect::<Vec<_>>(),
            ["lift_ph", "lift_mh"]
        );
        let t = resolve_tags(&[
            "lift/ph/low_dim_v15.hdf5".into(),
            "lift/mg/low_dim_v15.hdf5".into(),
        ])
        .unwrap();
        assert_eq!(
            t.iter().map(|x| x.0.as_str()).collect::<Vec<_>>(),
            ["ph", "mg"]
        );
        let t = resolve_tags(&["ph=x/a.hdf5".into(), "mh=y/a.hdf5".into()]).unwrap();
        assert_eq!(
            t.iter().map(|x| x.0.as_str()).collect::<Vec<_>>(),
            ["ph", "mh"]
        );
        assert!(resolve_tags(&["ph=a.hdf5".into(), "ph=b.hdf5".into()]).is_err());
        assert!(resolve_tags(&["x/ph/a.hdf5".into(), "y/ph/a.hdf5".into()]).is_err());
    }
}
