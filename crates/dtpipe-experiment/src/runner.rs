//! Runs a [`Plan`]: each stage whose output is missing, in order (collect, preprocess, then run
//! by run: train to each curve point and roll it out, train to the end, the final evaluation),
//! skipping what is done and resuming a training that was interrupted or paused. A stage's
//! output appears only once complete (every stage writes under a temporary name), so "its
//! output exists" is "it is done".

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use dtpipe_core::{Holder, Role, RunConfig, RunLock, checkpoint_path, kept_checkpoint};
use dtpipe_eval::report::Report;

use crate::carry;
use crate::plan::{EvalSettings, Invocation, Plan, RunPlan};
use crate::record::Recorded;
use crate::results::{self, ExperimentResults};

/// Runs one stage's `dtpipe` command line.
pub trait Executor {
    /// `Ok(true)`: the stage finished; `Ok(false)`: it was interrupted (the experiment stops,
    /// and the next invocation continues from there); `Err`: it failed.
    fn run(&mut self, what: &str, invocation: &Invocation) -> Result<bool>;
}

#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Print the plan and the estimated CPU time of what is left; run nothing.
    pub dry_run: bool,
    /// Run nothing; write the results directory from what is finished (e.g. while another
    /// invocation is still running the grid).
    pub report_only: bool,
    /// Do not take finished runs from the results directory's `results.json`: run every stage
    /// the work directory lacks, and replace the record.
    pub ignore_recorded: bool,
    /// The runs to run ([`Selection`]; the default: every run).
    pub only: Selection,
    /// The command line that runs the experiment, for the results' header.
    pub command: String,
}

/// The runs one invocation runs: the rows (methods) `--only` names and the training seeds
/// `--seed` names, each empty for all. The table still shows every run's finished stages.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Selection {
    pub methods: Vec<String>,
    pub seeds: Vec<u64>,
}

impl Selection {
    /// The rows of these names, every seed.
    pub fn methods<S: ToString>(names: &[S]) -> Selection {
        Selection {
            methods: names.iter().map(|n| n.to_string()).collect(),
            seeds: Vec::new(),
        }
    }

    /// Whether `run` is one it names.
    pub fn contains(&self, run: &RunPlan) -> bool {
        (self.methods.is_empty() || self.methods.contains(&run.method))
            && (self.seeds.is_empty() || self.seeds.contains(&run.seed))
    }

    /// The flags that narrow it, for what a sitting leaves out ("not named by --only").
    pub fn flags(&self) -> &'static str {
        match (self.methods.is_empty(), self.seeds.is_empty()) {
            (false, false) => "--only/--seed",
            (true, false) => "--seed",
            _ => "--only",
        }
    }

    /// The same selection as `dtpipe experiment` flags (` --only "DT-3" --seed 2`).
    pub fn args(&self) -> String {
        let only = self.methods.iter().map(|m| format!(" --only \"{m}\""));
        let seeds = self.seeds.iter().map(|s| format!(" --seed {s}"));
        only.chain(seeds).collect()
    }

    /// Refuses a name no row has, and a seed none of the named rows trains.
    pub fn check(&self, plan: &Plan) -> Result<()> {
        for name in &self.methods {
            if !plan.experiment.method.iter().any(|m| &m.name == name) {
                let names: Vec<&str> = plan
                    .experiment
                    .method
                    .iter()
                    .map(|m| m.name.as_str())
                    .collect();
                bail!(
                    "--only `{name}`: the experiment has no such method (its methods: {})",
                    names.join(", ")
                );
            }
        }
        let named = Selection {
            methods: self.methods.clone(),
            seeds: Vec::new(),
        };
        for seed in &self.seeds {
            if !plan
                .runs
                .iter()
                .any(|r| r.seed == *seed && named.contains(r))
            {
                let mut seeds: Vec<u64> = plan
                    .runs
                    .iter()
                    .filter(|r| named.contains(r))
                    .map(|r| r.seed)
                    .collect();
                seeds.sort_unstable();
                seeds.dedup();
                let seeds: Vec<String> = seeds.iter().map(|s| s.to_string()).collect();
                bail!(
                    "--seed {seed}: no {} trains that seed (their seeds: {})",
                    if self.methods.is_empty() {
                        "row of the experiment"
                    } else {
                        "row named by --only"
                    },
                    seeds.join(", ")
                );
            }
        }
        Ok(())
    }
}

/// Who holds `run` now, if another process does: a `dtpipe experiment` working on it first,
/// else a `dtpipe train` of it ([`dtpipe_core::lock`]).
pub fn holder_of(run: &RunPlan) -> Result<Option<Holder>> {
    let experiment = RunLock::holder(&run.dir, Role::Experiment)
        .with_context(|| format!("cannot check the locks of {}", run.dir.display()))?;
    match experiment {
        Some(h) => Ok(Some(h)),
        None => trainer_of(run),
    }
}

fn trainer_of(run: &RunPlan) -> Result<Option<Holder>> {
    RunLock::holder(&run.dir, Role::Trainer)
        .with_context(|| format!("cannot check the lock of {}", run.dir.display()))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Complete,
    Interrupted,
    Planned,
}

/// Seconds each executed stage took, and which machines ran it, by its output path
/// (`<work>/timings.json`), so that a table written in a later sitting still knows what earlier
/// ones cost and where. Two runners may share a work directory (each on runs the other leaves
/// alone), so a save writes only the entries this one changed over what the file holds then.
#[derive(Debug, Default, Clone)]
pub struct Timings {
    seconds: BTreeMap<String, f64>,
    /// The machines ([`crate::machine::this_machine`]) that ran some of each output's stage;
    /// [`crate::machine::NOT_RECORDED`] stands for seconds an older dtpipe recorded without one.
    machines: BTreeMap<String, BTreeSet<String>>,
    /// The outputs whose entries this process changed (set, added to, or removed).
    changed: BTreeSet<String>,
}

impl PartialEq for Timings {
    /// The same entries (what is recorded, not what this process changed).
    fn eq(&self, other: &Self) -> bool {
        self.seconds == other.seconds && self.machines == other.machines
    }
}

const TIMINGS_FORMAT: &str = "dtpipe-timings";

/// `timings.json` as written since machines are recorded; before, it was the bare
/// `{path: seconds}` map, which is still read (its entries' machines not recorded).
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
enum TimingsFile {
    Current {
        format: String,
        seconds: BTreeMap<String, f64>,
        machines: BTreeMap<String, BTreeSet<String>>,
    },
    Legacy(BTreeMap<String, f64>),
}

impl Timings {
    fn path(work: &Path) -> PathBuf {
        work.join("timings.json")
    }

    pub fn load(work: &Path) -> Result<Self> {
        let path = Self::path(work);
        if !path.exists() {
            return Ok(Self::default());
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let file: TimingsFile = serde_json::from_str(&text)
            .with_context(|| format!("{} is not valid", path.display()))?;
        Ok(match file {
            TimingsFile::Current {
                format,
                seconds,
                machines,
            } => {
                ensure!(
                    format == TIMINGS_FORMAT,
                    "{}: format `{format}`, expected `{TIMINGS_FORMAT}`",
                    path.display()
                );
                Self {
                    seconds,
                    machines,
                    changed: BTreeSet::new(),
                }
            }
            TimingsFile::Legacy(seconds) => Self {
                seconds,
                machines: BTreeMap::new(),
                changed: BTreeSet::new(),
            },
        })
    }

    /// Writes this process's changes over the file as it is now (another runner's entries
    /// stay, and are read in), under a lock on the file so two saves do not interleave.
    fn save(&mut self, work: &Path) -> Result<()> {
        let path = Self::path(work);
        let guard = work.join("timings.json.lock");
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&guard)
            .with_context(|| format!("cannot open {}", guard.display()))?;
        lock.lock()
            .with_context(|| format!("cannot lock {}", guard.display()))?;
        let mut merged = Self::load(work)?;
        for key in &self.changed {
            match self.seconds.get(key) {
                Some(v) => merged.seconds.insert(key.clone(), *v),
                None => merged.seconds.remove(key),
            };
            match self.machines.get(key) {
                Some(m) => merged.machines.insert(key.clone(), m.clone()),
                None => merged.machines.remove(key),
            };
        }
        self.seconds = merged.seconds;
        self.machines = merged.machines;
        let file = TimingsFile::Current {
            format: TIMINGS_FORMAT.into(),
            seconds: self.seconds.clone(),
            machines: self.machines.clone(),
        };
        let text = serde_json::to_string_pretty(&file)?;
        dtpipe_core::write_atomic(&path, text.as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))
    }

    pub fn get(&self, output: &Path) -> Option<f64> {
        self.seconds.get(&output.display().to_string()).copied()
    }

    /// The machines that ran the stage of `output` (none when it has no timing).
    pub fn machines_of(&self, output: &Path) -> BTreeSet<String> {
        let key = output.display().to_string();
        crate::machine::of_timing(self.machines.get(&key), self.seconds.contains_key(&key))
    }

    /// The entries of run `stem`'s outputs (its directory's files, its policies and reports):
    /// path, seconds and machines.
    pub fn of_run(&self, work: &Path, stem: &str) -> Vec<(&String, f64, BTreeSet<String>)> {
        let dir = work.join("runs").join(stem).display().to_string();
        let files = [work.join("policies"), work.join("evals")]
            .map(|d| d.join(format!("{stem}-step")).display().to_string());
        self.seconds
            .iter()
            .filter(|(k, _)| {
                k.starts_with(&format!("{dir}/")) || files.iter().any(|f| k.starts_with(f))
            })
            .map(|(k, v)| (k, *v, self.machines_of(Path::new(k))))
            .collect()
    }

    /// An entry an earlier sitting left (a carry's): kept if this work directory has none.
    pub fn restore(&mut self, output: &Path, seconds: f64, machines: BTreeSet<String>) {
        let key = output.display().to_string();
        if !self.seconds.contains_key(&key) {
            self.seconds.insert(key.clone(), seconds);
            if !machines.is_empty() {
                self.machines.insert(key.clone(), machines);
            }
            self.changed.insert(key);
        }
    }

    /// The outputs of run `from` as run `to`'s; an entry already there adds up.
    fn rename_run(&mut self, work: &Path, from: &str, to: &str) {
        let moved: Vec<String> = self
            .of_run(work, from)
            .into_iter()
            .map(|(k, _, _)| k.clone())
            .collect();
        for old in moved {
            let machines = self.machines_of(Path::new(&old));
            self.machines.remove(&old);
            let v = self.seconds.remove(&old).expect("listed");
            let new = old.replacen(from, to, 1);
            let had = self.machines_of(Path::new(&new));
            *self.seconds.entry(new.clone()).or_default() += v;
            self.machines
                .insert(new.clone(), had.into_iter().chain(machines).collect());
            self.changed.insert(old);
            self.changed.insert(new);
        }
    }

    /// Adds to what the output already cost (a training resumed in three sittings is the sum),
    /// on this machine.
    fn add(&mut self, output: &Path, seconds: f64) {
        let mut machines = self.machines_of(output);
        machines.insert(crate::machine::this_machine().to_string());
        let key = output.display().to_string();
        *self.seconds.entry(key.clone()).or_default() += seconds;
        self.machines.insert(key.clone(), machines);
        self.changed.insert(key);
    }

    /// What the stage that wrote `output` cost: a continued stage (a resumed training) adds to
    /// the earlier sittings' seconds; one done from the start (its earlier output moved away or
    /// overwritten) replaces them.
    fn record(&mut self, output: &Path, seconds: f64, work: Work) {
        if work == Work::FromTheStart {
            let key = output.display().to_string();
            self.seconds.remove(&key);
            self.machines.remove(&key);
        }
        self.add(output, seconds);
    }
}

/// Whether an executed stage continues earlier work on its output or starts it over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Work {
    Continues,
    FromTheStart,
}

/// Where a run's training stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainState {
    /// Nothing to keep (`overwrite`: a directory without a checkpoint is there).
    Fresh {
        overwrite: bool,
    },
    Resume {
        from: u64,
    },
    Done,
}

/// The step of a run's checkpoint (`last`, `best`, `step-N`), read without libtorch.
pub fn checkpoint_step(run: &Path, name: &str) -> Result<Option<u64>> {
    let path = checkpoint_path(run, name);
    if !path.exists() {
        return Ok(None);
    }
    let checkpoint = dtpipe_export::Checkpoint::load(&path)?;
    checkpoint
        .step
        .map(Some)
        .with_context(|| format!("{}: no trainer step recorded", path.display()))
}

pub fn train_state(run: &RunPlan) -> Result<TrainState> {
    if !run.dir.join(dtpipe_core::run::CONFIG_FILE).exists() {
        return Ok(TrainState::Fresh {
            overwrite: run.dir.exists(),
        });
    }
    let Some(step) = checkpoint_step(&run.dir, "last")? else {
        return Ok(TrainState::Fresh { overwrite: true });
    };
    // The config must load (an older run format is refused with what to do).
    RunConfig::load(&run.dir).with_context(|| format!("run `{}`", run.name))?;
    if step > run.steps {
        bail!(
            "{}: trained to step {step}, beyond the {} the experiment now asks for; a run \
             cannot be shortened (its kept checkpoints up to {} are still evaluated if `steps` \
             goes back to {step}, or give the method other flags for a new run)",
            run.dir.display(),
            run.steps,
            run.steps
        );
    }
    Ok(if step == run.steps {
        TrainState::Done
    } else {
        TrainState::Resume { from: step }
    })
}

/// Why a `runs-of` file leaves `run` alone, if it does: such a file evaluates another
/// experiment's trained runs and trains none (training, records and carries are that
/// experiment's), so a run not finished in the shared work directory, and not carried finished
/// in the file's own results, is logged `untrained` and left. `None` for a run it can evaluate,
/// and for every run of a file that trains its own.
pub fn untrained_here(plan: &Plan, run: &RunPlan) -> Result<Option<String>> {
    if plan.experiment.runs_of.is_none() {
        return Ok(None);
    }
    Ok(match train_state(run)? {
        TrainState::Done => None,
        TrainState::Resume { from } => Some(format!("trained to step {from} of {}", run.steps)),
        TrainState::Fresh { .. } => match carry::load(plan, run)? {
            Some(c) if c.step >= run.steps => None,
            Some(c) => Some(format!("carried at step {} of {}", c.step, run.steps)),
            None => Some("not trained in this work directory".to_string()),
        },
    })
}

/// A complete evaluation report, if `path` holds one.
pub fn read_report(path: &Path) -> Result<Option<Report>> {
    if !path.exists() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let report: Report = serde_json::from_str(&text)
        .with_context(|| format!("{} is not an eval report", path.display()))?;
    Ok(report.complete.then_some(report))
}

/// The curve's step with the most successes (the later on a tie: more training for the same
/// evidence), once every curve point is evaluated.
pub fn best_rollout_step(points: &[(u64, Option<(usize, usize)>)]) -> Option<u64> {
    if points.is_empty() || points.iter().any(|(_, r)| r.is_none()) {
        return None;
    }
    points
        .iter()
        .map(|(step, r)| (r.expect("checked").0, *step))
        .max()
        .map(|(_, step)| step)
}

/// The checkpoints the final evaluation covers: the one the curve chose, and (with
/// `all_checkpoints`) the last and the best-validation one; `(step, export-onnx name)`.
pub fn final_checkpoints(plan: &Plan, run: &RunPlan) -> Result<Vec<(u64, String, &'static str)>> {
    let points = curve_points(plan, run)?;
    let Some(chosen) = best_rollout_step(&points) else {
        return Ok(Vec::new());
    };
    let mut out = vec![(chosen, name_of(plan, run, chosen, None), "best rollout")];
    if plan.experiment.eval.all_checkpoints {
        out.push((run.steps, name_of(plan, run, run.steps, None), "last"));
        if let Some(best) = checkpoint_step(&run.dir, "best")? {
            out.push((
                best,
                name_of(plan, run, best, Some("best")),
                "best validation",
            ));
        }
    }
    Ok(out)
}

/// How export-onnx names the checkpoint at `step`: a kept one if there is one.
fn name_of(plan: &Plan, run: &RunPlan, step: u64, fallback: Option<&str>) -> String {
    if step.is_multiple_of(plan.experiment.curve.every) {
        kept_checkpoint(step)
    } else if step == run.steps {
        "last".into()
    } else {
        fallback.unwrap_or("last").into()
    }
}

/// A learning curve: each kept step, with (successes, finished episodes) once evaluated.
pub type CurvePoints = Vec<(u64, Option<(usize, usize)>)>;

/// The curve's points, from the reports written so far; without the not-kept ones
/// ([`curve`]).
pub fn curve_points(plan: &Plan, run: &RunPlan) -> Result<CurvePoints> {
    Ok(curve(plan, run)?.0)
}

/// The curve's points, and apart from them the steps not kept: those whose rollout can no
/// longer be made (no report, and neither the policy nor the checkpoint it would be exported
/// from, though training has passed the step). A run restored from a carry holds only the
/// checkpoints the carry did (its last, and those its final evaluations export), so another
/// action rule's curve over it (a `runs-of` file) has only those; the curve chooses among the
/// steps it has, and the results say which it lacks.
pub fn curve(plan: &Plan, run: &RunPlan) -> Result<(CurvePoints, Vec<u64>)> {
    let settings = plan.curve_settings();
    let state = train_state(run)?;
    let (mut points, mut lost) = (Vec::new(), Vec::new());
    for step in plan.curve_steps(run) {
        let report = read_report(&plan.report_path(run, step, &settings))?;
        if report.is_none() && rollout_lost(plan, run, step, state)? {
            lost.push(step);
            continue;
        }
        points.push((
            step,
            report.map(|r| (r.results[0].successes, r.results[0].finished)),
        ));
    }
    Ok((points, lost))
}

/// Whether the policy of `step` can no longer be exported: training is past it and neither
/// the policy nor its kept checkpoint is there.
fn rollout_lost(plan: &Plan, run: &RunPlan, step: u64, state: TrainState) -> Result<bool> {
    let passed = match state {
        TrainState::Done => true,
        TrainState::Resume { from } => step < from,
        TrainState::Fresh { .. } => false,
    };
    Ok(passed
        && !plan.policy_path(run, step).exists()
        && !checkpoint_path(&run.dir, &kept_checkpoint(step)).exists())
}

struct Runner<'a> {
    plan: &'a Plan,
    exec: &'a mut dyn Executor,
    timings: Timings,
    recorded: &'a Recorded,
    /// Stage outputs already found or made in this invocation (shared data is said once).
    ready: BTreeSet<PathBuf>,
    /// Stages executed in this invocation.
    executed: usize,
    /// The runs to run ([`RunOptions::only`]).
    only: &'a Selection,
    /// The command line for the results' header.
    command: &'a str,
    /// Runs left alone because another process was training them.
    busy: Vec<String>,
    /// Runs a `runs-of` file left alone because their training is not finished here
    /// ([`untrained_here`]).
    untrained: Vec<String>,
    log: &'a mut dyn FnMut(&str),
}

impl Runner<'_> {
    fn selected(&self, run: &RunPlan) -> bool {
        self.only.contains(run)
    }

    /// Takes `run` for this sitting's work on it (training, evaluating), held until the guard
    /// drops; `None` when another process holds it (another `dtpipe experiment` working on it,
    /// or a `dtpipe train` of it): that run is left to the other process, said once, and the
    /// runner goes on with the others.
    fn claim(&mut self, run: &RunPlan) -> Result<Option<RunLock>> {
        let holder = match RunLock::acquire_as(&run.dir, Role::Experiment) {
            Ok(lock) => match trainer_of(run)? {
                None => return Ok(Some(lock)),
                Some(trainer) => trainer,
            },
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                holder_of(run)?.unwrap_or(Holder {
                    pid: None,
                    path: dtpipe_core::lock_path_of(&run.dir, Role::Experiment),
                    role: Role::Experiment,
                })
            }
            Err(e) => {
                return Err(e).with_context(|| {
                    format!("cannot take the experiment lock of {}", run.dir.display())
                });
            }
        };
        if !self.busy.contains(&run.name) {
            (self.log)(&format!(
                "busy     {} is {} {holder}, which holds {}: left to it",
                run.name,
                holder.role.doing(),
                holder.path.display()
            ));
            self.busy.push(run.name.clone());
        }
        Ok(None)
    }

    /// Runs `invocation` unless `output` exists; `Ok(false)` when interrupted.
    fn stage(&mut self, what: &str, output: &Path, invocation: &Invocation) -> Result<bool> {
        if self.ready.contains(output) {
            return Ok(true);
        }
        let done = if output.exists() {
            (self.log)(&format!("done     {what}"));
            true
        } else {
            self.execute(what, output, invocation, Work::FromTheStart)?
        };
        if done {
            self.ready.insert(output.to_path_buf());
        }
        Ok(done)
    }

    /// The data a dataset is made of, then the dataset; `Ok(false)` when interrupted.
    fn dataset(&mut self, index: usize) -> Result<bool> {
        let plan = self.plan;
        let d = &plan.datasets[index];
        for s in plan.sources.iter().filter(|s| d.tags.contains(&s.tag)) {
            if let Some(inv) = &s.collect {
                if !self.stage(&format!("collect  {}", s.tag), &s.file, inv)? {
                    return Ok(false);
                }
            } else if !s.file.exists() {
                bail!("data `{}`: {} does not exist", s.tag, s.file.display());
            }
        }
        let manifest = d.dir.join(dtpipe_dataset::MANIFEST_FILE);
        if d.dir.exists() && !manifest.exists() {
            bail!(
                "{} exists but holds no manifest: not a dataset this experiment wrote; move it \
                 away",
                d.dir.display()
            );
        }
        let what = format!("preprocess {}", d.tags.join("+"));
        self.stage(&what, &d.dir, &d.invocation)
    }

    fn execute(
        &mut self,
        what: &str,
        output: &Path,
        invocation: &Invocation,
        work: Work,
    ) -> Result<bool> {
        (self.log)(&format!(
            "run      {what}\n         {}",
            invocation.display()
        ));
        if let Some(parent) = output.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("cannot create {}", parent.display()))?;
        }
        self.executed += 1;
        let started = Instant::now();
        let finished = self
            .exec
            .run(what, invocation)
            .with_context(|| format!("{what}: `{}` failed", invocation.display()))?;
        self.timings
            .record(output, started.elapsed().as_secs_f64(), work);
        self.timings.save(&self.plan.work)?;
        Ok(finished)
    }

    fn evaluate(
        &mut self,
        run: &RunPlan,
        step: u64,
        checkpoint: &str,
        settings: &EvalSettings,
        what: &str,
    ) -> Result<bool> {
        let report = self.plan.report_path(run, step, settings);
        let what = format!("{what} {} step {step}", run.name);
        // A report that exists needs no policy (a carried run has the report, not every
        // checkpoint it was exported from).
        if read_report(&report)?.is_some() {
            (self.log)(&format!("done     {what}"));
            return Ok(true);
        }
        let policy = self.plan.policy_path(run, step);
        let weights = checkpoint_path(&run.dir, checkpoint);
        if !policy.exists() && train_state(run)? == TrainState::Done && !weights.exists() {
            bail!(
                "{what}: its checkpoint {} is not there. A run restored from a carry has only the \
                 checkpoints the carry held (its last, and those its final evaluations export), \
                 so a rollout of another checkpoint needs the sitting that trained the run, or \
                 the run trained again from the start (move {} away)",
                weights.display(),
                run.dir.display()
            );
        }
        let export = self.plan.export(run, step, checkpoint);
        if !self.stage(
            &format!("export   {} step {step}", run.name),
            &policy,
            &export,
        )? {
            return Ok(false);
        }
        let mut eval = self.plan.eval(run, step, settings);
        if report.exists() {
            // An interrupted evaluation wrote a partial report ("complete": false).
            eval.args.push("--overwrite".into());
        }
        // A partial report is redone from its first episode.
        self.execute(&what, &report, &eval, Work::FromTheStart)
    }

    /// Trains `run` up to step `until` of its schedule (pausing there when it is not the end,
    /// so the checkpoint kept there can be evaluated first); nothing when it is already there.
    fn train(&mut self, run: &RunPlan, until: u64) -> Result<bool> {
        let what = format!("train    {} ({} steps)", run.name, run.steps);
        let out = run.dir.join(dtpipe_core::run::CONFIG_FILE);
        let pause = |mut inv: Invocation| {
            if until < run.steps {
                inv = inv.flag("pause-at", until);
            }
            inv
        };
        let to = if until < run.steps {
            format!(", to step {until}")
        } else {
            String::new()
        };
        match train_state(run)? {
            TrainState::Done => {
                if until == run.steps {
                    (self.log)(&format!("done     {what}"));
                }
                Ok(true)
            }
            TrainState::Resume { from } if from >= until => Ok(true),
            TrainState::Fresh { overwrite } => {
                let mut inv = run.invocation.clone();
                if overwrite {
                    inv.args.push("--overwrite".into());
                }
                self.execute(
                    &format!("{what}{to}"),
                    &out,
                    &pause(inv),
                    Work::FromTheStart,
                )
            }
            TrainState::Resume { from } => {
                let inv = Invocation {
                    args: vec![
                        "train".into(),
                        "--out".into(),
                        run.dir.display().to_string(),
                        "--resume".into(),
                        "--steps".into(),
                        run.steps.to_string(),
                    ],
                };
                self.execute(
                    &format!("{what}, resumed at step {from}{to}"),
                    &out,
                    &pause(inv),
                    Work::Continues,
                )
            }
        }
    }

    fn carry(&mut self, run: &RunPlan) -> Result<()> {
        if carry::save(self.plan, run, &self.timings)? {
            (self.log)(&format!(
                "carried  {} to {}",
                run.name,
                carry::carry_dir(self.plan, run).display()
            ));
        }
        Ok(())
    }

    fn write_results(&self) -> Result<()> {
        let plan = self.plan;
        results::gather(plan, &self.timings, self.recorded)?.write(
            plan,
            &plan.experiment.results_dir(),
            self.command,
        )
    }

    fn all(&mut self) -> Result<bool> {
        let plan = self.plan;
        let curve = plan.curve_settings();
        let fin = plan.final_settings();
        for (i, run) in plan.runs.iter().enumerate() {
            (self.log)(&format!(
                "── run {}/{}: {} seed {}",
                i + 1,
                plan.runs.len(),
                run.method,
                run.seed
            ));
            if !self.selected(run) {
                (self.log)(&format!(
                    "skipped  {} (not named by {})",
                    run.name,
                    self.only.flags()
                ));
                continue;
            }
            if self.recorded.run(plan, run).is_some() {
                (self.log)(&format!(
                    "recorded {} (trained and evaluated: {})",
                    run.name,
                    self.recorded.describe()
                ));
                continue;
            }
            // Held to the end of this run's work, evaluations included.
            let Some(_claim) = self.claim(run)? else {
                continue;
            };
            if let Some(why) = untrained_here(plan, run)? {
                (self.log)(&format!(
                    "untrained {} ({why}): this file evaluates `{}`'s trained runs and trains \
                     none",
                    run.name,
                    plan.experiment.runs_of.as_deref().unwrap_or_default()
                ));
                self.untrained.push(run.name.clone());
                continue;
            }
            if !self.dataset(run.dataset)? {
                return Ok(false);
            }
            if let Some(step) = carry::restore(plan, run, &mut self.timings)? {
                self.timings.save(&plan.work)?;
                (self.log)(&format!(
                    "restored {} at step {step} from {}",
                    run.name,
                    carry::carry_dir(plan, run).display()
                ));
            }
            // Train to each curve point and evaluate it before training on: a run longer than
            // a sitting leaves its curve so far, and the order of the work does not change the
            // result (a pause continues exactly).
            let curve_steps = plan.curve_steps(run);
            let mut segments = curve_steps.clone();
            if segments.last() != Some(&run.steps) {
                segments.push(run.steps);
            }
            for step in segments {
                if !self.train(run, step)? {
                    return Ok(false);
                }
                if curve_steps.contains(&step) {
                    if self::curve(plan, run)?.1.contains(&step) {
                        (self.log)(&format!(
                            "not kept curve    {} step {step}: neither its checkpoint nor its \
                             policy is here (a run restored from a carry has only the \
                             checkpoints the carry held); the curve chooses among the others",
                            run.name
                        ));
                        continue;
                    }
                    let before = self.executed;
                    if !self.evaluate(run, step, &kept_checkpoint(step), &curve, "curve   ")? {
                        return Ok(false);
                    }
                    if self.executed > before {
                        // The table so far, and what a later checkout continues from, in case
                        // this sitting ends before the run does.
                        self.write_results()?;
                        if step < run.steps {
                            self.carry(run)?;
                        }
                    }
                }
            }
            let mut seen = Vec::new();
            for (step, checkpoint, _) in final_checkpoints(plan, run)? {
                if !seen.contains(&step) {
                    seen.push(step);
                    if !self.evaluate(run, step, &checkpoint, &fin, "final   ")? {
                        return Ok(false);
                    }
                }
            }
        }
        if let Some(sweep) = plan.sweep_settings() {
            let partial = results::gather(plan, &self.timings, self.recorded)?;
            let stage = results::sweep_stage(plan, &partial, self.only);
            match stage {
                results::SweepStage::Waits if !self.busy.is_empty() => {
                    (self.log)("skipped  sweep (it waits for the runs left to another process)");
                    return Ok(true);
                }
                results::SweepStage::Waits if !self.untrained.is_empty() => {
                    (self.log)("skipped  sweep (it waits for the runs this file does not train)");
                    return Ok(true);
                }
                results::SweepStage::Waits => {
                    (self.log)(&format!(
                        "skipped  sweep (runs not named by {} are still to run)",
                        self.only.flags()
                    ));
                    return Ok(true);
                }
                results::SweepStage::NotNamed(run) => {
                    (self.log)(&format!(
                        "skipped  sweep of {} seed {} (not named by {})",
                        run.method,
                        run.seed,
                        self.only.flags()
                    ));
                    return Ok(true);
                }
                _ => {}
            }
            if let results::SweepStage::Due(run, step) = stage {
                let live = read_report(&plan.report_path(run, step, &sweep))?.is_some();
                if !live && self.recorded.sweep(plan, run, step).is_some() {
                    (self.log)(&format!(
                        "recorded sweep {} step {step} ({})",
                        run.name,
                        self.recorded.describe()
                    ));
                    return Ok(true);
                }
                let Some(_claim) = self.claim(run)? else {
                    return Ok(true);
                };
                if let Some(owner) = &plan.experiment.runs_of
                    && train_state(run)? != TrainState::Done
                {
                    (self.log)(&format!(
                        "skipped  sweep: it needs {}'s checkpoint at step {step}, which only its \
                         record names, and this file trains none (`{owner}`'s runs)",
                        run.name
                    ));
                    return Ok(true);
                }
                if train_state(run)? != TrainState::Done {
                    // Its record stands for the table, but the sweep needs its checkpoint.
                    (self.log)(&format!(
                        "the sweep needs {}'s checkpoint at step {step}, which only its record \
                         names: training it again",
                        run.name
                    ));
                    if !self.dataset(run.dataset)? || !self.train(run, run.steps)? {
                        return Ok(false);
                    }
                }
                let checkpoint = name_of(plan, run, step, Some("best"));
                if !self.evaluate(run, step, &checkpoint, &sweep, "sweep   ")? {
                    return Ok(false);
                }
            }
        }
        Ok(true)
    }
}

/// Moves the runs an earlier dtpipe left under other names ([`Plan::legacy_runs`]) to their
/// names: the policies and reports named after each, its timings, and last its directory (so a
/// run found under its name has moved completely, and a rename cut short is finished by the
/// next one).
pub fn rename_legacy_runs(
    plan: &Plan,
    timings: &mut Timings,
    log: &mut dyn FnMut(&str),
) -> Result<()> {
    for (run, legacy) in plan.legacy_runs() {
        let from = legacy
            .file_name()
            .and_then(|f| f.to_str())
            .context("a run directory's name is not UTF-8")?
            .to_string();
        let to = &run.name;
        for sub in ["policies", "evals"] {
            let dir = plan.work.join(sub);
            if !dir.is_dir() {
                continue;
            }
            let entries = std::fs::read_dir(&dir)
                .with_context(|| format!("cannot read {}", dir.display()))?;
            for entry in entries {
                let path = entry?.path();
                let Some(file) = path.file_name().and_then(|f| f.to_str()) else {
                    continue;
                };
                if let Some(rest) = file.strip_prefix(&format!("{from}-step")) {
                    let target = dir.join(format!("{to}-step{rest}"));
                    std::fs::rename(&path, &target).with_context(|| {
                        format!("cannot rename {} to {}", path.display(), target.display())
                    })?;
                }
            }
        }
        timings.rename_run(&plan.work, &from, to);
        timings.save(&plan.work)?;
        std::fs::rename(&legacy, &run.dir).with_context(|| {
            format!(
                "cannot rename {} to {}",
                legacy.display(),
                run.dir.display()
            )
        })?;
        log(&format!(
            "renamed  {from} → {to} (a run's key no longer covers the context lengths of the \
             other rows on its data)"
        ));
    }
    Ok(())
}

/// Brings the results directory's carries ([`carry`]) in line with the work directory: a run
/// whose results are whole drops its carry; every other run that has trained (paused by this
/// sitting, or by an earlier one in this work directory) has its state carried, except a run
/// another process holds now ([`holder_of`]), whose files may still be being written: its own
/// runner carries it when it stops.
fn sync_carries(
    plan: &Plan,
    results: &ExperimentResults,
    timings: &Timings,
    log: &mut dyn FnMut(&str),
) -> Result<()> {
    for run in &plan.runs {
        if holder_of(run)?.is_some() {
            continue;
        }
        let seed = results
            .methods
            .iter()
            .flat_map(|m| &m.seeds)
            .find(|s| s.run == run.name);
        if seed.is_some_and(|s| results::finished(plan, s)) {
            if carry::remove(plan, run)? {
                log(&format!("finished {}: its carry is removed", run.name));
            }
        } else if run.dir.join(dtpipe_core::run::CONFIG_FILE).exists()
            && checkpoint_step(&run.dir, "last")?.is_some()
            && carry::save(plan, run, timings)?
        {
            log(&format!(
                "carried  {} to {}",
                run.name,
                carry::carry_dir(plan, run).display()
            ));
        }
    }
    Ok(())
}

/// Runs what is left of `plan` (or, with `dry_run`, prints it), then writes the results
/// directory with everything finished so far.
pub fn run(
    plan: &Plan,
    exec: &mut dyn Executor,
    opts: &RunOptions,
    log: &mut dyn FnMut(&str),
) -> Result<(Outcome, Option<ExperimentResults>)> {
    opts.only.check(plan)?;
    std::fs::create_dir_all(&plan.work)
        .with_context(|| format!("cannot create {}", plan.work.display()))?;
    let mut timings = Timings::load(&plan.work)?;
    // What only reads the work directory sees the runs where an earlier dtpipe left them;
    // running renames them first.
    let view;
    let plan = if opts.dry_run || opts.report_only {
        let legacy = plan.legacy_runs().len();
        if legacy > 0 {
            log(&format!(
                "{legacy} run(s) are under the names an earlier dtpipe gave them; the next \
                 `dtpipe experiment` without --dry-run/--report-only renames them"
            ));
        }
        view = plan.with_legacy_names();
        &view
    } else {
        rename_legacy_runs(plan, &mut timings, log)?;
        plan
    };
    let recorded = if opts.ignore_recorded {
        Recorded::none()
    } else {
        Recorded::load(plan)?
    };
    if let Some(why) = &recorded.unused_because {
        log(&format!(
            "not using the record in {}: {why}; its runs are run again",
            recorded.describe()
        ));
    }
    if opts.dry_run {
        for run in &plan.runs {
            if let Some(c) = carry::load(plan, run)?
                && !run.dir.join(dtpipe_core::run::CONFIG_FILE).exists()
            {
                log(&format!(
                    "carried  {} at step {} in {} (restored once its dataset is made)",
                    run.name,
                    c.step,
                    carry::carry_dir(plan, run).display()
                ));
            }
        }
        for line in crate::results::estimate(plan, &timings, &recorded, &opts.only)? {
            log(&line);
        }
        return Ok((Outcome::Planned, None));
    }
    if opts.report_only {
        let results = results::gather(plan, &timings, &recorded)?;
        if !results.has_progress() {
            // The records live in the results directory: a report written to a fresh one,
            // away from the work directory, shows every row pending, which reads as lost runs.
            log(&format!(
                "nothing finished: no run has trained or been evaluated in {}, and {} records \
                 none, so every row is pending",
                plan.work.display(),
                plan.experiment.results_dir().join("results.json").display()
            ));
        }
        results.write(plan, &plan.experiment.results_dir(), &opts.command)?;
        return Ok((Outcome::Complete, Some(results)));
    }
    let mut runner = Runner {
        plan,
        exec,
        timings,
        recorded: &recorded,
        ready: BTreeSet::new(),
        executed: 0,
        only: &opts.only,
        command: &opts.command,
        busy: Vec::new(),
        untrained: Vec::new(),
        log,
    };
    let finished = runner.all()?;
    if !runner.busy.is_empty() {
        (runner.log)(&format!(
            "left     {} run(s) to the other process that holds them ({}); rerun `{}{}` once it \
             is done",
            runner.busy.len(),
            runner.busy.join(", "),
            opts.command,
            opts.only.args()
        ));
    }
    if !runner.untrained.is_empty() {
        (runner.log)(&format!(
            "left     {} run(s) untrained ({}): this file evaluates `{}`'s trained runs and \
             trains none; train them with that experiment's file (`--ignore-recorded` for a run \
             its results.json records but this work directory lacks: trained again, it is \
             another run than the recorded one unless on the same kind of CPU), then rerun \
             `{}{}`",
            runner.untrained.len(),
            runner.untrained.join(", "),
            plan.experiment.runs_of.as_deref().unwrap_or_default(),
            opts.command,
            opts.only.args()
        ));
    }
    let results = results::gather(plan, &runner.timings, &recorded)?;
    results.write(plan, &plan.experiment.results_dir(), &opts.command)?;
    sync_carries(plan, &results, &runner.timings, runner.log)?;
    Ok((
        if finished {
            Outcome::Complete
        } else {
            Outcome::Interrupted
        },
        Some(results),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_selection_names_rows_and_seeds_and_refuses_what_no_row_trains() {
        let plan = Plan::new(crate::plan::test_experiment("")).unwrap();
        let names = |sel: &Selection| -> Vec<(String, u64)> {
            plan.runs
                .iter()
                .filter(|r| sel.contains(r))
                .map(|r| (r.method.clone(), r.seed))
                .collect()
        };
        let all = Selection::default();
        assert!(all.check(&plan).is_ok());
        assert_eq!(names(&all).len(), plan.runs.len());
        let dt = Selection::methods(&["DT-3"]);
        assert_eq!(names(&dt), [("DT-3".into(), 0), ("DT-3".into(), 1)]);
        let dt_1 = Selection {
            methods: vec!["DT-3".into()],
            seeds: vec![1],
        };
        assert!(dt_1.check(&plan).is_ok());
        assert_eq!(names(&dt_1), [("DT-3".to_string(), 1)]);
        assert_eq!(dt_1.flags(), "--only/--seed");
        assert_eq!(dt_1.args(), " --only \"DT-3\" --seed 1");
        // Seed 0 alone: every row's seed 0, DT-3's seed 1 left out.
        let seed_0 = Selection {
            methods: Vec::new(),
            seeds: vec![0],
        };
        assert_eq!(names(&seed_0).len(), plan.runs.len() - 1);
        assert_eq!(seed_0.flags(), "--seed");
        // BC trains seed 0 only; DT-3 trains 1, so the experiment does, but not BC.
        let bc_1 = Selection {
            methods: vec!["BC".into()],
            seeds: vec![1],
        };
        let err = bc_1.check(&plan).unwrap_err().to_string();
        assert!(
            err.contains("--seed 1: no row named by --only trains that seed (their seeds: 0)"),
            "{err}"
        );
        let seed_7 = Selection {
            methods: Vec::new(),
            seeds: vec![7],
        };
        let err = seed_7.check(&plan).unwrap_err().to_string();
        assert!(err.contains("--seed 7: no row of the experiment"), "{err}");
        let err = Selection::methods(&["DT-4"]).check(&plan).unwrap_err();
        assert!(err.to_string().contains("no such method"), "{err}");
    }

    #[test]
    fn two_runners_saving_one_work_directory_keep_each_others_timings() {
        let dir = tempfile::tempdir().unwrap();
        let work = dir.path();
        let mut first = Timings::default();
        let shared = work.join("collect/ph.hdf5");
        first.record(&shared, 60.0, Work::FromTheStart);
        first.save(work).unwrap();
        // Two runners start from that file, each trains its own run, saving in turn.
        let mut a = Timings::load(work).unwrap();
        let mut b = Timings::load(work).unwrap();
        let run_a = work.join("runs/dt-3-s0-x/config.json");
        let run_b = work.join("runs/dt-3-s1-y/config.json");
        a.record(&run_a, 10.0, Work::FromTheStart);
        a.save(work).unwrap();
        b.record(&run_b, 20.0, Work::FromTheStart);
        b.save(work).unwrap();
        a.record(&run_a, 5.0, Work::Continues);
        a.save(work).unwrap();
        let saved = Timings::load(work).unwrap();
        assert_eq!(saved.get(&shared), Some(60.0));
        assert_eq!(saved.get(&run_a), Some(15.0));
        assert_eq!(saved.get(&run_b), Some(20.0), "a's save kept b's entry");
        // Each also reads the other's entries in when it saves, for its own table.
        assert_eq!(a.get(&run_b), Some(20.0));
        assert!(!a.machines_of(&run_b).is_empty());
    }

    #[test]
    fn a_resumed_stage_adds_its_seconds_and_a_redone_one_replaces_them() {
        let mut timings = Timings::default();
        let run = Path::new("w/runs/dt-3-s0-x/config.json");
        let report = Path::new("w/evals/dt-3-s0-x-step20-eval-0.json");
        timings.record(run, 10.0, Work::FromTheStart);
        timings.record(run, 5.0, Work::Continues);
        timings.record(report, 7.0, Work::FromTheStart);
        assert_eq!(timings.get(run), Some(15.0));
        // The training started over (its directory moved away) and the evaluation redone.
        timings.record(run, 4.0, Work::FromTheStart);
        timings.record(report, 3.0, Work::FromTheStart);
        assert_eq!(timings.get(run), Some(4.0));
        assert_eq!(timings.get(report), Some(3.0));
    }

    #[test]
    fn each_timing_names_the_machines_that_ran_it_and_old_ones_say_they_did_not() {
        let tmp = tempfile::tempdir().unwrap();
        let work = tmp.path();
        let here = crate::machine::this_machine().to_string();
        let run = work.join("runs/dt-3-s0-x/config.json");
        let report = work.join("evals/dt-3-s0-x-step20-eval-0.json");
        // timings.json as dtpipe wrote it before machines were recorded.
        let legacy = serde_json::json!({ run.display().to_string(): 10.0 });
        std::fs::write(work.join("timings.json"), legacy.to_string()).unwrap();
        let mut timings = Timings::load(work).unwrap();
        assert_eq!(timings.get(&run), Some(10.0));
        let unknown = BTreeSet::from([crate::machine::NOT_RECORDED.to_string()]);
        assert_eq!(timings.machines_of(&run), unknown);
        assert!(
            timings.machines_of(&report).is_empty(),
            "no timing, no machine"
        );
        // Continued here: both the old seconds' unknown machine and this one.
        timings.record(&run, 5.0, Work::Continues);
        timings.record(&report, 7.0, Work::FromTheStart);
        assert_eq!(
            timings.machines_of(&run),
            BTreeSet::from([crate::machine::NOT_RECORDED.to_string(), here.clone()])
        );
        timings.save(work).unwrap();
        let saved = Timings::load(work).unwrap();
        assert_eq!(saved, timings);
        assert_eq!(saved.get(&run), Some(15.0));
        assert_eq!(saved.machines_of(&report), BTreeSet::from([here.clone()]));
        // Started over here: only this machine ran what the seconds now count.
        timings.record(&run, 4.0, Work::FromTheStart);
        assert_eq!(timings.machines_of(&run), BTreeSet::from([here]));
        // A file of another kind is refused, not read as no timings.
        std::fs::write(
            work.join("timings.json"),
            r#"{"format": "other", "seconds": {}, "machines": {}}"#,
        )
        .unwrap();
        assert!(Timings::load(work).is_err());
    }

    #[test]
    fn runs_under_legacy_names_are_renamed_with_their_outputs() {
        let tmp = tempfile::tempdir().unwrap();
        let mut e = crate::plan::test_experiment("");
        e.work = Some(tmp.path().join("work"));
        let plan = Plan::new(e).unwrap();
        let runs_dir = plan.work.join("runs");
        // Seed 0 under the legacy name of the file as it is; seed 1 under the name an earlier
        // dtpipe gave it when the file's rows needed other context lengths (another dataset
        // directory, named in its config).
        let run = |seed| {
            let i = plan
                .runs
                .iter()
                .position(|r| r.method == "DT-3" && r.seed == seed);
            i.expect("planned")
        };
        let (ia, ib) = (run(0), run(1));
        let (a, b) = (&plan.runs[ia], &plan.runs[ib]);
        assert_ne!(a.name, a.legacy_name);
        let b_legacy = format!(
            "dt-3-s1-{}",
            crate::plan::run_key("0123456789ab", &b.identity, 1, 20)
        );
        let legacy_a = runs_dir.join(&a.legacy_name);
        let legacy_b = runs_dir.join(&b_legacy);
        for (dir, data) in [
            (&legacy_a, "w/data/ph-mg-ffffffffffff"),
            (&legacy_b, "w/data/ph-mg-0123456789ab"),
        ] {
            std::fs::create_dir_all(dir).unwrap();
            let config = serde_json::json!({"data": {"dir": data}});
            std::fs::write(dir.join("config.json"), config.to_string()).unwrap();
        }
        // An unplanned run whose hash matches nothing stays where it is.
        let stray = runs_dir.join("dt-3-s0-0123456789ab");
        std::fs::create_dir_all(&stray).unwrap();

        let view = plan.with_legacy_names();
        assert_eq!(view.runs[ia].name, a.name);
        assert_eq!(view.runs[ia].dir, legacy_a);
        assert_eq!(view.runs[ib].dir, legacy_b);
        let settings = plan.curve_settings();
        let old_report = view.report_path(&view.runs[ia], 20, &settings);
        let old_policy = view.policy_path(&view.runs[ia], 20);
        assert!(old_report.to_str().unwrap().contains(&a.legacy_name));
        for p in [&old_report, &old_policy] {
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, "x").unwrap();
        }
        // Another run's file whose name holds the legacy name, not as its start, stays.
        let other = plan
            .work
            .join(format!("evals/x{}-step20-eval-0.json", a.legacy_name));
        std::fs::write(&other, "y").unwrap();
        let mut timings = Timings::default();
        timings.add(&legacy_a.join("config.json"), 5.0);
        timings.add(&old_report, 2.0);
        timings.add(&other, 1.0);
        timings.save(&plan.work).unwrap();
        assert_eq!(plan.legacy_runs().len(), 2);

        let mut lines = Vec::new();
        rename_legacy_runs(&plan, &mut timings, &mut |l| lines.push(l.to_string())).unwrap();
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert!(a.dir.join("config.json").is_file() && !legacy_a.exists());
        assert!(b.dir.join("config.json").is_file() && !legacy_b.exists());
        assert!(stray.is_dir() && other.is_file());
        let report = plan.report_path(a, 20, &settings);
        assert!(plan.policy_path(a, 20).is_file() && report.is_file());
        assert!(!old_policy.exists() && !old_report.exists());
        let saved = Timings::load(&plan.work).unwrap();
        assert_eq!(saved.get(&a.dir.join("config.json")), Some(5.0));
        assert_eq!(saved.get(&report), Some(2.0));
        assert_eq!(saved.get(&other), Some(1.0));
        assert_eq!(saved.seconds.len(), 3);
        // The renamed entries keep the machine that ran them.
        let here = BTreeSet::from([crate::machine::this_machine().to_string()]);
        assert_eq!(saved.machines_of(&report), here);
        // Done once: nothing left to rename.
        assert!(plan.legacy_runs().is_empty());
    }

    /// A curve step training has passed, with neither its policy nor its checkpoint (a run
    /// restored from a carry), is not kept; either file, or training not there yet, keeps it.
    #[test]
    fn a_passed_step_without_its_checkpoint_or_policy_is_not_kept() {
        let tmp = tempfile::tempdir().unwrap();
        let mut e = crate::plan::test_experiment("");
        e.work = Some(tmp.path().join("work"));
        let plan = Plan::new(e).unwrap();
        let run = &plan.runs[0];
        let step = plan.curve_steps(run)[0];
        let lost = |state| rollout_lost(&plan, run, step, state).unwrap();
        assert!(lost(TrainState::Done));
        assert!(lost(TrainState::Resume { from: step + 1 }));
        assert!(
            !lost(TrainState::Resume { from: step }),
            "paused there: it is kept"
        );
        assert!(!lost(TrainState::Fresh { overwrite: false }));
        let weights = checkpoint_path(&run.dir, &kept_checkpoint(step));
        std::fs::create_dir_all(weights.parent().unwrap()).unwrap();
        std::fs::write(&weights, "w").unwrap();
        assert!(!lost(TrainState::Done), "its checkpoint is there");
        std::fs::remove_file(&weights).unwrap();
        let policy = plan.policy_path(run, step);
        std::fs::create_dir_all(policy.parent().unwrap()).unwrap();
        std::fs::write(&policy, "p").unwrap();
        assert!(!lost(TrainState::Done), "its policy is there");
    }

    /// An executor that records what it is asked to run and runs nothing.
    struct Refuses(Vec<String>);

    impl Executor for Refuses {
        fn run(&mut self, what: &str, _: &Invocation) -> Result<bool> {
            self.0.push(what.to_string());
            bail!("{what}: nothing may run here")
        }
    }

    /// A `runs-of` file trains none of its runs: on a work directory without them (a fresh
    /// checkout of the other experiment's recorded runs) it runs nothing, not even the data,
    /// says each run is untrained and what trains it, and its dry run counts no time for them.
    #[test]
    fn a_runs_of_file_leaves_runs_it_would_have_to_train() {
        let tmp = tempfile::tempdir().unwrap();
        let mut e = crate::plan::test_experiment("");
        e.work = Some(tmp.path().join("work"));
        e.results = Some(tmp.path().join("results"));
        let own = Plan::new(e.clone()).unwrap();
        assert_eq!(untrained_here(&own, &own.runs[0]).unwrap(), None);
        e.runs_of = Some("t-owner".into());
        let plan = Plan::new(e).unwrap();
        assert_eq!(
            untrained_here(&plan, &plan.runs[0]).unwrap().as_deref(),
            Some("not trained in this work directory")
        );
        let mut exec = Refuses(Vec::new());
        let mut lines = Vec::new();
        let opts = RunOptions {
            command: "dtpipe experiment t.toml".into(),
            ..RunOptions::default()
        };
        let (outcome, _) =
            run(&plan, &mut exec, &opts, &mut |l| lines.push(l.to_string())).unwrap();
        assert!(exec.0.is_empty(), "ran {:?}", exec.0);
        assert_eq!(outcome, Outcome::Complete);
        let untrained = lines.iter().filter(|l| l.starts_with("untrained ")).count();
        assert_eq!(untrained, plan.runs.len(), "{lines:#?}");
        assert!(
            lines.iter().any(|l| l
                .starts_with(&format!("left     {} run(s) untrained", plan.runs.len()))
                && l.contains("`t-owner`")),
            "{lines:#?}"
        );
        let md = std::fs::read_to_string(tmp.path().join("results/results.md")).unwrap();
        assert!(
            md.contains("This file trains none of its runs (they are `t-owner`'s)"),
            "{md}"
        );
        lines.clear();
        let dry = RunOptions {
            dry_run: true,
            ..opts
        };
        run(&plan, &mut exec, &dry, &mut |l| lines.push(l.to_string())).unwrap();
        assert!(
            lines
                .iter()
                .filter(|l| l.starts_with("untrained     "))
                .count()
                == plan.runs.len()
                && !lines.iter().any(|l| l.starts_with("todo")),
            "{lines:#?}"
        );
    }

    #[test]
    fn the_curve_chooses_the_most_successes_and_the_later_step_on_a_tie() {
        let p = |v: &[(u64, usize)]| -> Vec<(u64, Option<(usize, usize)>)> {
            v.iter().map(|&(s, k)| (s, Some((k, 10)))).collect()
        };
        assert_eq!(
            best_rollout_step(&p(&[(10, 3), (20, 7), (30, 5)])),
            Some(20)
        );
        assert_eq!(
            best_rollout_step(&p(&[(10, 7), (20, 7), (30, 5)])),
            Some(20)
        );
        assert_eq!(best_rollout_step(&[(10, Some((1, 2))), (20, None)]), None);
        assert_eq!(best_rollout_step(&[]), None);
    }
}
