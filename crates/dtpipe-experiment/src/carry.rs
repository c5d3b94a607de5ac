//! Runs carried from one checkout to the next through the committed results directory.
//!
//! The work directory (data, datasets, checkpoints, reports) is not committed, so a fresh
//! checkout has only `results/<name>/`. A run finished there is taken from `results.json`
//! ([`crate::record`]); a run only part-trained would start over, and a run longer than a
//! sitting would never finish. So the runner keeps, for each unfinished run that has trained,
//! `results/<name>/carried/<run>/`: the run's config and metrics, its last checkpoint in full
//! (weights, AdamW moments and trainer state: what `--resume` continues bit for bit), as
//! weights only the checkpoints a final evaluation exports (the best-validation one, the one
//! its curve so far chooses, the end of training once reached), and every complete evaluation
//! report of the run. A checkout
//! without the run restores these into its work directory once the run's dataset is made
//! again, and only if that dataset's manifest is the one the run was trained on (collection and
//! preprocessing are byte-reproducible for this reason). A run that finishes drops its carry.
//!
//! What it is not: a copy of the work directory. Checkpoints other than those three, the
//! exported policies and the data are made again.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use dtpipe_core::digest::short_hash;
use dtpipe_core::run::{CONFIG_FILE, METRICS_FILE, MODEL_PREFIX};
use dtpipe_core::{RunConfig, checkpoint_path, kept_checkpoint};
use serde::{Deserialize, Serialize};

use crate::plan::{Plan, RunPlan};
use crate::runner::{Timings, checkpoint_step, read_report};

pub const CARRY_DIR: &str = "carried";
pub const CARRY_FILE: &str = "carry.json";
const CARRY_FORMAT: &str = "dtpipe-carry";
const CARRY_VERSION: u32 = 1;

/// `carry.json`: what a carry holds, so a restore can check it is whole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CarryManifest {
    pub format: String,
    pub version: u32,
    pub run: String,
    /// The step of the carried last checkpoint.
    pub step: u64,
    /// The sha256 of the dataset manifest the run was trained on (its `config.json` says so
    /// too; here so a mismatch is told before anything is copied).
    pub manifest_sha256: String,
    /// Each carried file by its path under the work directory, with its sha256 and size.
    pub files: BTreeMap<String, CarriedFile>,
    /// What the run's stages cost so far (`timings.json` entries, by path under the work
    /// directory), so the table's wall times stay the whole run's.
    pub timings: BTreeMap<String, f64>,
    /// The machines that ran those stages, by the same paths (absent in carries made before
    /// machines were recorded).
    #[serde(default)]
    pub machines: BTreeMap<String, BTreeSet<String>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CarriedFile {
    pub sha256: String,
    pub bytes: u64,
}

impl CarryManifest {
    /// Whether the carry holds `path` (a file under the plan's work directory).
    pub fn holds(&self, plan: &Plan, path: &Path) -> bool {
        path.strip_prefix(&plan.work)
            .ok()
            .and_then(|rel| rel.to_str())
            .is_some_and(|rel| self.files.contains_key(rel))
    }
}

/// `<results>/carried/<run>`.
pub fn carry_dir(plan: &Plan, run: &RunPlan) -> PathBuf {
    plan.experiment
        .results_dir()
        .join(CARRY_DIR)
        .join(&run.name)
}

/// The carry of `run`, if the results directory holds one.
pub fn load(plan: &Plan, run: &RunPlan) -> Result<Option<CarryManifest>> {
    let path = carry_dir(plan, run).join(CARRY_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let carry: CarryManifest = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a carry this dtpipe reads", path.display()))?;
    ensure!(
        carry.format == CARRY_FORMAT && carry.version == CARRY_VERSION,
        "{}: format {} version {}, this dtpipe reads {CARRY_FORMAT} version {CARRY_VERSION}",
        path.display(),
        carry.format,
        carry.version
    );
    Ok(Some(carry))
}

/// How a file is carried: as it is, or with only the policy's weights and the step (a
/// checkpoint that is exported, never resumed from).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Copy {
    Whole,
    WeightsOnly,
}

/// The files of `run` a later checkout needs, by path under the work directory.
fn carried_files(plan: &Plan, run: &RunPlan) -> Result<Vec<(PathBuf, Copy)>> {
    let rel = |p: &Path| -> Result<PathBuf> {
        Ok(p.strip_prefix(&plan.work)
            .with_context(|| format!("{} is not under {}", p.display(), plan.work.display()))?
            .to_path_buf())
    };
    // The last checkpoint whole even when training is done: a longer `steps` under a
    // constant schedule resumes it.
    let mut files = vec![
        (rel(&run.dir.join(CONFIG_FILE))?, Copy::Whole),
        (rel(&checkpoint_path(&run.dir, "last"))?, Copy::Whole),
    ];
    if run.dir.join(METRICS_FILE).exists() {
        files.push((rel(&run.dir.join(METRICS_FILE))?, Copy::Whole));
    }
    // The kept checkpoints a final evaluation would export: the curve's choice so far (most
    // successes, the later step on a tie), and the best-validation step when a kept
    // checkpoint stands for it (the export then names that one, not `best`).
    let mut kept_steps = Vec::new();
    if let Some(best) = checkpoint_step(&run.dir, "best")? {
        files.push((rel(&checkpoint_path(&run.dir, "best"))?, Copy::WeightsOnly));
        kept_steps.push(best);
    }
    let settings = plan.curve_settings();
    let mut chosen: Option<(usize, u64)> = None;
    for step in plan.curve_steps(run) {
        if let Some(r) = read_report(&plan.report_path(run, step, &settings))? {
            let point = (r.results[0].successes, step);
            if chosen.is_none_or(|c| point >= c) {
                chosen = Some(point);
            }
        }
    }
    kept_steps.extend(chosen.map(|(_, step)| step));
    // And the end of training, which the `last` evaluation exports by its kept name.
    kept_steps.push(run.steps);
    kept_steps.sort_unstable();
    kept_steps.dedup();
    for step in kept_steps {
        let kept = checkpoint_path(&run.dir, &kept_checkpoint(step));
        if kept.exists() {
            files.push((rel(&kept)?, Copy::WeightsOnly));
        }
    }
    // Every complete report of the run (curve, final, sweep): `<stem>-step…`.
    let evals = plan.work.join("evals");
    if evals.is_dir() {
        let prefix = format!("{}-step", run.stem);
        let mut reports: Vec<PathBuf> = std::fs::read_dir(&evals)
            .with_context(|| format!("cannot read {}", evals.display()))?
            .map(|e| e.map(|e| e.path()))
            .collect::<std::io::Result<_>>()?;
        reports.sort();
        for path in reports {
            let name = path.file_name().and_then(|f| f.to_str()).unwrap_or("");
            if name.starts_with(&prefix) && name.ends_with(".json") && read_report(&path)?.is_some()
            {
                files.push((rel(&path)?, Copy::Whole));
            }
        }
    }
    Ok(files)
}

/// `bytes` of a safetensors checkpoint with only the policy's weights (`model.*`) and the
/// trainer's scalars (`trainer.*`): a third of the whole, enough to export.
fn weights_only(bytes: &[u8], path: &Path) -> Result<Vec<u8>> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .with_context(|| format!("{} is not a safetensors file", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(bytes)
        .with_context(|| format!("{} is not a safetensors file", path.display()))?;
    let kept: Vec<(String, safetensors::tensor::TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(name, _)| name.starts_with(MODEL_PREFIX) || name.starts_with("trainer."))
        .collect();
    ensure!(
        kept.iter().any(|(n, _)| n.starts_with(MODEL_PREFIX)),
        "{}: no `{MODEL_PREFIX}*` tensors",
        path.display()
    );
    safetensors::serialize(kept, header.metadata().clone())
        .with_context(|| format!("cannot write the weights of {}", path.display()))
}

fn sha256(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The `timings.json` entries of `run`'s outputs, by path under the work directory: seconds,
/// and the machines that ran them.
type RunTimings = (BTreeMap<String, f64>, BTreeMap<String, BTreeSet<String>>);

fn run_timings(plan: &Plan, run: &RunPlan, timings: &Timings) -> RunTimings {
    let work = plan.work.display().to_string();
    let (mut seconds, mut machines) = (BTreeMap::new(), BTreeMap::new());
    for (path, s, m) in timings.of_run(&plan.work, &run.stem) {
        if let Some(rel) = path.strip_prefix(&work) {
            let rel = rel.trim_start_matches('/').to_string();
            seconds.insert(rel.clone(), s);
            machines.insert(rel, m);
        }
    }
    (seconds, machines)
}

/// Writes (or brings up to date) the carry of `run`, which has trained; `Ok(false)` when the
/// carry already holds this state.
pub fn save(plan: &Plan, run: &RunPlan, timings: &Timings) -> Result<bool> {
    let files = carried_files(plan, run)?;
    let step = checkpoint_step(&run.dir, "last")?.context("no last checkpoint")?;
    let config = RunConfig::load(&run.dir).with_context(|| format!("run `{}`", run.name))?;
    let dir = carry_dir(plan, run);
    if let Some(old) = load(plan, run)? {
        let same_files = old
            .files
            .keys()
            .map(PathBuf::from)
            .eq(files.iter().map(|f| f.0.clone()));
        if old.step == step && same_files {
            return Ok(false);
        }
    }
    let parent = dir.parent().expect("carry_dir has a parent");
    std::fs::create_dir_all(parent)
        .with_context(|| format!("cannot create {}", parent.display()))?;
    let partial = parent.join(format!(".{}.partial-{}", run.name, std::process::id()));
    if partial.exists() {
        std::fs::remove_dir_all(&partial)
            .with_context(|| format!("cannot remove {}", partial.display()))?;
    }
    let (timings, machines) = run_timings(plan, run, timings);
    let mut manifest = CarryManifest {
        format: CARRY_FORMAT.into(),
        version: CARRY_VERSION,
        run: run.name.clone(),
        step,
        manifest_sha256: config.data.manifest_sha256.clone(),
        files: BTreeMap::new(),
        timings,
        machines,
    };
    for (rel, how) in &files {
        let source = plan.work.join(rel);
        let bytes =
            std::fs::read(&source).with_context(|| format!("cannot read {}", source.display()))?;
        let bytes = match how {
            Copy::Whole => bytes,
            Copy::WeightsOnly => weights_only(&bytes, &source)?,
        };
        let target = partial.join(rel);
        std::fs::create_dir_all(target.parent().expect("a file path"))
            .with_context(|| format!("cannot create {}", partial.display()))?;
        std::fs::write(&target, &bytes)
            .with_context(|| format!("cannot write {}", target.display()))?;
        manifest.files.insert(
            rel.display().to_string(),
            CarriedFile {
                sha256: sha256(&bytes),
                bytes: bytes.len() as u64,
            },
        );
    }
    let text = serde_json::to_string_pretty(&manifest)?;
    std::fs::write(partial.join(CARRY_FILE), text)
        .with_context(|| format!("cannot write {}", partial.display()))?;
    // The old carry goes only once the new one is whole.
    let old = parent.join(format!(".{}.old-{}", run.name, std::process::id()));
    if dir.exists() {
        std::fs::rename(&dir, &old)
            .with_context(|| format!("cannot move {} aside", dir.display()))?;
    }
    std::fs::rename(&partial, &dir)
        .with_context(|| format!("cannot rename {} to {}", partial.display(), dir.display()))?;
    if old.exists() {
        std::fs::remove_dir_all(&old)
            .with_context(|| format!("cannot remove {}", old.display()))?;
    }
    Ok(true)
}

/// Removes the carry of `run` (it finished, and its record stands for it).
pub fn remove(plan: &Plan, run: &RunPlan) -> Result<bool> {
    let dir = carry_dir(plan, run);
    if !dir.exists() {
        return Ok(false);
    }
    std::fs::remove_dir_all(&dir).with_context(|| format!("cannot remove {}", dir.display()))?;
    let parent = dir.parent().expect("carry_dir has a parent");
    if std::fs::read_dir(parent).is_ok_and(|mut d| d.next().is_none()) {
        let _ = std::fs::remove_dir(parent);
    }
    Ok(true)
}

/// Puts the carry of `run` into the work directory when the work directory does not hold the
/// run; `Ok(Some(step))`: restored at that step. The run's dataset must exist: a carry made on
/// other data is refused, with what to do.
pub fn restore(plan: &Plan, run: &RunPlan, timings: &mut Timings) -> Result<Option<u64>> {
    if run.dir.join(CONFIG_FILE).exists() {
        return Ok(None);
    }
    let Some(carry) = load(plan, run)? else {
        return Ok(None);
    };
    let dir = carry_dir(plan, run);
    let dataset = &plan.datasets[run.dataset].dir;
    let manifest = dataset.join(dtpipe_dataset::MANIFEST_FILE);
    let sha = dtpipe_dataset::sha256_file(&manifest)
        .with_context(|| format!("cannot hash {}", manifest.display()))?;
    if sha != carry.manifest_sha256 {
        bail!(
            "{}: run `{}` (step {}) was trained on a dataset whose manifest has sha256 {}, but \
             {} made here has {}: the data differ (other collected files, or another \
             dtpipe's preprocessing). Remove {} to train the run from the start",
            dir.join(CARRY_FILE).display(),
            run.name,
            carry.step,
            short_hash(&carry.manifest_sha256),
            manifest.display(),
            short_hash(&sha),
            dir.display()
        );
    }
    // Check every file before any is copied: a carry cut short is refused whole.
    let mut contents = Vec::new();
    for (rel, file) in &carry.files {
        let path = dir.join(rel);
        let bytes =
            std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
        if bytes.len() as u64 != file.bytes || sha256(&bytes) != file.sha256 {
            bail!(
                "{}: does not match {} (size or sha256); the carry is damaged. Remove {} to \
                 train the run from the start",
                path.display(),
                dir.join(CARRY_FILE).display(),
                dir.display()
            );
        }
        contents.push((plan.work.join(rel), bytes));
    }
    // The config goes last: a run directory with a config is a restored one.
    contents.sort_by_key(|(path, _)| path.ends_with(CONFIG_FILE));
    for (path, bytes) in contents {
        std::fs::create_dir_all(path.parent().expect("a file path"))
            .with_context(|| format!("cannot create the directory of {}", path.display()))?;
        dtpipe_core::write_atomic(&path, &bytes)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    for (rel, seconds) in &carry.timings {
        let machines = carry.machines.get(rel).cloned().unwrap_or_default();
        timings.restore(&plan.work.join(rel), *seconds, machines);
    }
    Ok(Some(carry.step))
}
