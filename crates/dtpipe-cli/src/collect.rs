use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use clap::ValueEnum;
use dtpipe_envs::collect::{self, Episode, ObsSeries, Tier};
use dtpipe_envs::controllers::Task;
use dtpipe_envs::replay::{
    self, OBJECT_VELOCITY_TOLERANCE, OBS_TOLERANCE, ReplayDemo, ReplaySummary, STATE_TOLERANCE,
    StepError, percentiles,
};
use dtpipe_envs::{EnvSetup, PoolConfig, WorkerConfig, WorkerPool};

use crate::TierArg;
use dtpipe_robomimic::{DemoRecord, RobomimicFile, RobomimicWriter};
use indicatif::{ProgressBar, ProgressStyle};
use ndarray::{Array1, Array2};
use serde::{Deserialize, Serialize};

#[derive(clap::Args)]
pub struct Args {
    /// Task: lift (robosuite Lift) or can (PickPlaceCan). Required unless --replay.
    #[arg(long, value_enum, required_unless_present = "replay")]
    task: Option<TaskArg>,
    /// Quality tier: ph (one proficient operator, all succeed), mh (six operators at three
    /// skill levels, with robomimic's operator masks), mg (150-step machine rollouts, mostly
    /// failures). Required unless --preset or --replay.
    #[arg(long, value_enum, required_unless_present_any = ["replay", "preset"], conflicts_with = "preset")]
    tier: Option<TierArg>,
    /// Number of demos (default: robomimic's size for the tier: ph 200, mh 300, mg 1500 for
    /// lift / 3900 for can).
    #[arg(long, conflicts_with = "preset")]
    episodes: Option<usize>,
    /// Output HDF5 file (written under a temporary name beside it, renamed when complete).
    /// Required unless --preset or --replay.
    #[arg(long, required_unless_present_any = ["replay", "preset"], conflicts_with = "preset")]
    output: Option<PathBuf>,
    /// `paper`: ph.hdf5, mh.hdf5 and mg.hdf5 at robomimic's sizes into --output-dir
    /// [default: none: the one --tier into --output].
    #[arg(long, value_enum, requires = "output_dir")]
    preset: Option<PresetArg>,
    /// Directory for --preset's files (required with it).
    #[arg(long, requires = "preset")]
    output_dir: Option<PathBuf>,
    /// Env worker processes run in parallel (each ~750 MB; more than the cores add nothing).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Seed of the collection; every episode's env seed is derived from it and lies below 2^31
    /// (evaluation uses seeds from 2^31 up).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Steps per episode: exactly this many for mg (default 150); for ph/mh the step budget of
    /// one attempt (default 400 lift, 800 can; demos end 5 steps after the first success).
    #[arg(long)]
    horizon: Option<usize>,
    /// Replace existing output files.
    #[arg(long)]
    overwrite: bool,
    /// Python with dtpipe_sim and robosuite (default: $DTPIPE_PYTHON, else the set-up's .venv).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Seconds to wait for any one worker answer before the worker counts as hung.
    #[arg(long, default_value_t = 60.0)]
    timeout: f64,
    /// Demos per resumable part. Finished parts are kept beside the output
    /// (`.<name>.parts/`) until the whole file is written: the same command run again after an
    /// interruption continues from the last finished part.
    #[arg(long, default_value_t = 100)]
    part_episodes: usize,
    /// Instead of collecting: replay FILE one step at a time and check every step reproduces
    /// the recorded next state (max abs error ≤ 1e-3 on qpos and robot qvel, ≤ 1.0 on free
    /// objects' velocities) and next obs (≤ 1e-2) [default: collect].
    #[arg(long, conflicts_with_all = ["task", "tier", "episodes", "output", "preset", "output_dir", "horizon", "overwrite"])]
    replay: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
enum TaskArg {
    Lift,
    Can,
}

#[derive(Clone, Copy, ValueEnum)]
enum PresetArg {
    Paper,
}

/// Retries allowed per episode after a worker fault.
const MAX_RETRIES: usize = 3;

pub fn run(args: Args) -> Result<()> {
    ensure!(args.workers >= 1, "--workers must be at least 1");
    ensure!(
        args.timeout.is_finite() && args.timeout > 0.0,
        "--timeout must be a positive number of seconds"
    );
    let python = dtpipe_envs::find_python(args.python.as_deref())?;
    let worker = WorkerConfig {
        timeout: Duration::from_secs_f64(args.timeout),
        ..WorkerConfig::new(python)
    };
    if let Some(file) = &args.replay {
        return replay_file(file, worker, args.workers);
    }
    let task = match args.task.expect("clap requires --task") {
        TaskArg::Lift => Task::Lift,
        TaskArg::Can => Task::Can,
    };
    let jobs: Vec<(Tier, usize, PathBuf)> = match (args.preset, &args.output_dir) {
        (Some(PresetArg::Paper), Some(dir)) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            [Tier::Ph, Tier::Mh, Tier::Mg]
                .into_iter()
                .map(|t| {
                    (
                        t,
                        collect::paper_episodes(t, task),
                        dir.join(format!("{}.hdf5", t.name())),
                    )
                })
                .collect()
        }
        _ => {
            let tier = Tier::from(args.tier.expect("clap requires --tier"));
            let n = args.episodes.unwrap_or(collect::paper_episodes(tier, task));
            vec![(
                tier,
                n,
                args.output.clone().expect("clap requires --output"),
            )]
        }
    };
    ensure!(
        args.part_episodes >= 1,
        "--part-episodes must be at least 1"
    );
    for (_, n, path) in &jobs {
        ensure!(*n >= 1, "--episodes must be at least 1");
        if path.exists() && !args.overwrite {
            bail!(
                "{} already exists (pass --overwrite to replace it)",
                path.display()
            );
        }
    }
    let pool = WorkerPool::start(PoolConfig {
        workers: args.workers,
        worker,
        setup: EnvSetup::Task(task.name().into()),
        max_retries: MAX_RETRIES,
    })?;
    for (tier, n, path) in &jobs {
        collect_file(&pool, task, *tier, *n, path, &args)?;
    }
    pool.close();
    Ok(())
}

fn progress(n: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(n as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {what} {{msg}}"
        ))
        .expect("a valid template"),
    );
    bar
}

/// What a collection's parts were made with: parts made otherwise are not this collection's.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
struct PartSettings {
    dtpipe: String,
    task: String,
    tier: String,
    episodes: usize,
    seed: u64,
    horizon: Option<usize>,
    part_episodes: usize,
}

/// Counts of collected episodes (one part's, or a whole file's).
#[derive(Debug, Default, Clone, Copy, Serialize, Deserialize)]
struct Tally {
    episodes: usize,
    steps: usize,
    successes: usize,
    /// Failed ph/mh attempts thrown away.
    discarded: usize,
    /// Episodes re-run after worker faults.
    retries: usize,
}

impl std::ops::AddAssign for Tally {
    fn add_assign(&mut self, o: Self) {
        self.episodes += o.episodes;
        self.steps += o.steps;
        self.successes += o.successes;
        self.discarded += o.discarded;
        self.retries += o.retries;
    }
}

/// The finished parts of one collection, in `.<name>.parts/` beside its output: `settings.json`,
/// and per part `part-NNNNN.hdf5` (a complete robomimic file of the part's demos, under their
/// final names) and `part-NNNNN.json` (its tally, written before the part is renamed into place,
/// so a part whose HDF5 exists is finished).
struct Parts {
    dir: PathBuf,
}

impl Parts {
    /// Opens (or starts) the parts of `output`; parts made with other settings are removed.
    fn open(output: &Path, settings: &PartSettings) -> Result<Self> {
        let name = output
            .file_name()
            .with_context(|| format!("{} has no file name", output.display()))?;
        let dir = output.with_file_name(format!(".{}.parts", name.to_string_lossy()));
        let settings_path = dir.join("settings.json");
        if dir.exists() {
            let same = std::fs::read(&settings_path)
                .ok()
                .and_then(|b| serde_json::from_slice::<PartSettings>(&b).ok())
                .is_some_and(|s| &s == settings);
            if !same {
                eprintln!(
                    "removing {}: parts of a collection with other settings",
                    dir.display()
                );
                std::fs::remove_dir_all(&dir)
                    .with_context(|| format!("cannot remove {}", dir.display()))?;
            }
        }
        if !dir.exists() {
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            dtpipe_core::write_atomic(&settings_path, &serde_json::to_vec_pretty(settings)?)
                .with_context(|| format!("cannot write {}", settings_path.display()))?;
        }
        Ok(Self { dir })
    }

    fn hdf5(&self, part: usize) -> PathBuf {
        self.dir.join(format!("part-{part:05}.hdf5"))
    }

    fn tally_path(&self, part: usize) -> PathBuf {
        self.dir.join(format!("part-{part:05}.json"))
    }

    /// The tally of `part` if an earlier run finished it.
    fn finished(&self, part: usize) -> Result<Option<Tally>> {
        if !self.hdf5(part).exists() {
            return Ok(None);
        }
        let path = self.tally_path(part);
        let bytes =
            std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
        Ok(Some(serde_json::from_slice(&bytes).with_context(|| {
            format!("{} is not a part tally", path.display())
        })?))
    }

    fn write_tally(&self, part: usize, tally: &Tally) -> Result<()> {
        let path = self.tally_path(part);
        dtpipe_core::write_atomic(&path, &serde_json::to_vec_pretty(tally)?)
            .with_context(|| format!("cannot write {}", path.display()))
    }
}

fn collect_file(
    pool: &WorkerPool,
    task: Task,
    tier: Tier,
    n: usize,
    path: &Path,
    args: &Args,
) -> Result<()> {
    let specs = collect::plan(task, tier, n, args.horizon)?;
    let parts = Parts::open(
        path,
        &PartSettings {
            dtpipe: env!("CARGO_PKG_VERSION").into(),
            task: task.name().into(),
            tier: tier.name().into(),
            episodes: n,
            seed: args.seed,
            horizon: args.horizon,
            part_episodes: args.part_episodes,
        },
    )?;
    let env_args = dtpipe_envs::robomimic_json(&pool.env().env_args);
    let start = Instant::now();
    let bar = progress(n, &format!("{} {} episodes", task.name(), tier.name()));
    // Counts of the parts an earlier run finished and of those this run collects.
    let (mut earlier, mut now) = (Tally::default(), Tally::default());
    let ranges: Vec<std::ops::Range<usize>> = (0..n)
        .step_by(args.part_episodes)
        .map(|a| a..(a + args.part_episodes).min(n))
        .collect();
    for (part, range) in ranges.iter().enumerate() {
        if let Some(tally) = parts.finished(part)? {
            earlier += tally;
            bar.inc(tally.episodes as u64);
            continue;
        }
        let mut writer = RobomimicWriter::create(parts.hdf5(part), true)?;
        crate::report_stale(writer.stale_removed());
        let retries_before = pool.stats().retries;
        let mut tally = Tally::default();
        pool.run(
            range.len(),
            |w, at| {
                let job = range.start + at.job;
                collect::run_episode(w, &specs[job], args.seed, job)
            },
            |job, ep| {
                tally.episodes += 1;
                tally.steps += ep.len;
                tally.successes += usize::from(ep.success());
                tally.discarded += ep.discarded;
                writer.write_demo(&record(format!("demo_{}", range.start + job), ep)?)?;
                bar.inc(1);
                bar.set_message(format!(
                    "successes {}, {:.0} steps/s",
                    earlier.successes + now.successes + tally.successes,
                    (now.steps + tally.steps) as f64 / start.elapsed().as_secs_f64()
                ));
                Ok(())
            },
        )
        .with_context(|| format!("collecting {}", path.display()))?;
        tally.retries = pool.stats().retries - retries_before;
        parts.write_tally(part, &tally)?;
        writer.finish(&env_args, &BTreeMap::new())?;
        now += tally;
    }
    bar.finish_and_clear();
    // The parts' demos, in demo order, into the one file.
    let mut writer = RobomimicWriter::create(path, args.overwrite)?;
    crate::report_stale(writer.stale_removed());
    for part in 0..ranges.len() {
        let file = RobomimicFile::open(parts.hdf5(part))?;
        for demo in file.demo_names() {
            writer.write_demo(&file.read_record(demo)?)?;
        }
    }
    let masks = collect::masks(&specs, args.seed);
    let path = writer.finish(&env_args, &masks)?;
    std::fs::remove_dir_all(&parts.dir)
        .with_context(|| format!("cannot remove {}", parts.dir.display()))?;
    let secs = start.elapsed().as_secs_f64();
    let mut total = earlier;
    total += now;
    let resumed = if earlier.episodes > 0 {
        format!(
            "; {} of them from the finished parts of an earlier run",
            earlier.episodes
        )
    } else {
        String::new()
    };
    println!(
        "wrote {}: {n} {} {} demos, {} successful, {} steps in {secs:.1} s \
         ({:.0} steps/s with {} workers); {} failed attempts discarded, {} episodes \
         re-run after worker faults{resumed}",
        path.display(),
        task.name(),
        tier.name(),
        total.successes,
        total.steps,
        now.steps as f64 / secs,
        pool.workers(),
        total.discarded,
        total.retries,
    );
    Ok(())
}

fn series(s: ObsSeries, len: usize) -> Result<Vec<(String, Array2<f64>)>> {
    s.into_iter()
        .map(|(key, (dim, values))| {
            let a = Array2::from_shape_vec((len, dim), values)
                .with_context(|| format!("obs `{key}` has a ragged shape"))?;
            Ok((key, a))
        })
        .collect()
}

fn record(name: String, ep: Episode) -> Result<DemoRecord> {
    let len = ep.len;
    Ok(DemoRecord {
        name,
        model_file: ep.model_xml,
        actions: Array2::from_shape_vec((len, ep.actions.len() / len.max(1)), ep.actions)?,
        rewards: Array1::from(ep.rewards),
        dones: Array1::from(ep.dones),
        states: Array2::from_shape_vec((len, ep.state_dim), ep.states)?,
        obs: series(ep.obs, len)?,
        next_obs: series(ep.next_obs, len)?,
    })
}

fn replay_file(path: &Path, worker: WorkerConfig, workers: usize) -> Result<()> {
    let file = RobomimicFile::open(path)?;
    let env_args: serde_json::Value = serde_json::from_str(file.env_args())
        .with_context(|| format!("{}: `env_args` is not JSON", path.display()))?;
    let demos = file.demo_names().to_vec();
    ensure!(!demos.is_empty(), "{}: no demos", path.display());
    // HDF5 reads are serialised (the library is not thread-safe); the replay steps run in parallel.
    let file = Mutex::new(file);
    let pool = WorkerPool::start(PoolConfig {
        workers: workers.min(demos.len()),
        worker,
        setup: EnvSetup::EnvArgs(env_args),
        max_retries: MAX_RETRIES,
    })?;
    let bar = progress(demos.len(), "demos replayed");
    let mut all: Vec<(usize, StepError)> = Vec::new();
    pool.run(
        demos.len(),
        |w, at| {
            let rec = file
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .read_record(&demos[at.job])?;
            let next_obs: ObsSeries = rec
                .next_obs
                .iter()
                .map(|(k, a)| (k.clone(), (a.ncols(), a.iter().copied().collect())))
                .collect();
            let states: Vec<f64> = rec.states.iter().copied().collect();
            let actions: Vec<f64> = rec.actions.iter().copied().collect();
            replay::replay_demo(
                w,
                &ReplayDemo {
                    name: &rec.name,
                    model_xml: &rec.model_file,
                    len: rec.actions.nrows(),
                    state_dim: rec.states.ncols(),
                    states: &states,
                    actions: &actions,
                    action_dim: rec.actions.ncols(),
                    next_obs: &next_obs,
                },
            )
        },
        |job, errors| {
            all.extend(errors.into_iter().map(|e| (job, e)));
            bar.inc(1);
            Ok(())
        },
    )
    .with_context(|| format!("replaying {}", path.display()))?;
    bar.finish_and_clear();
    pool.close();
    report_replay(path, &demos, all)
}

fn report_replay(path: &Path, demos: &[String], all: Vec<(usize, StepError)>) -> Result<()> {
    let summary = ReplaySummary { steps: all };
    let n = summary.steps.len();
    println!(
        "replayed {}: {} demos, {n} steps, one step at a time",
        path.display(),
        demos.len(),
    );
    println!(
        "  next state (qpos, robot qvel) max abs error: {}  (tolerance {STATE_TOLERANCE:e})",
        percentiles(summary.state_errors())
    );
    println!(
        "  next free-object velocity max abs error:     {}  (tolerance {OBJECT_VELOCITY_TOLERANCE:e})",
        percentiles(summary.object_velocity_errors())
    );
    println!(
        "  next obs max abs error:                      {}  (tolerance {OBS_TOLERANCE:e})",
        percentiles(summary.obs_errors())
    );
    // dtpipe's own files step in the sim their model_file compiles to, so they replay exactly;
    // files recorded in a sim built another way (robomimic's) only within tolerance.
    println!(
        "  {} of {n} steps replay exactly (every state and obs value equal)",
        summary.exact_steps()
    );
    let bad = summary.over_tolerance();
    if bad.is_empty() {
        println!("  every step within tolerance");
        return Ok(());
    }
    for (job, e) in bad.iter().take(10) {
        println!(
            "  over tolerance: {} step {}: state {}, object velocity {}, obs {:.3e} (`{}`)",
            demos[*job],
            e.step,
            e.state.map_or("-".into(), |s| format!("{s:.3e}")),
            e.object_velocity.map_or("-".into(), |s| format!("{s:.3e}")),
            e.obs,
            e.obs_key
        );
    }
    bail!(
        "{}: {} of {n} steps do not replay within tolerance",
        path.display(),
        bad.len(),
    )
}
