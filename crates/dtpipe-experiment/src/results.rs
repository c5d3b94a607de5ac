//! What an experiment's outputs say together: per run its learning curve (rollout success at
//! each kept checkpoint, beside the validation loss) and three numbers on fresh starts (the
//! checkpoint the curve chose, the last, the best-validation one); per method each of
//! them pooled over seeds, with its interval; the sweep. Written as `results.md`,
//! `results.json` and figures, from whatever is finished (a row still running says so).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use anyhow::{Context, Result};
use dtpipe_core::digest::short_hash;
use dtpipe_core::{MetricsRow, read_metrics};
use dtpipe_eval::stats::{Z95, wilson_interval};
use serde::{Deserialize, Serialize};

use crate::plan::{Plan, RunPlan};
use crate::record::{Recorded, settings_json, sweep_settings_json};
use crate::runner::{Timings, TrainState, final_checkpoints, read_report, train_state};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    pub successes: usize,
    pub episodes: usize,
    pub rate: f64,
    pub ci95: [f64; 2],
}

impl Rate {
    pub fn new(successes: usize, episodes: usize) -> Self {
        Self {
            successes,
            episodes,
            rate: if episodes == 0 {
                0.0
            } else {
                successes as f64 / episodes as f64
            },
            ci95: wilson_interval(successes, episodes, Z95),
        }
    }

    /// `81/100 · 81.0% [72.2, 87.5]`: how results.md writes a rate, and what a document
    /// quoting it must match.
    pub fn text(&self) -> String {
        format!(
            "{}/{} · {:.1}% [{:.1}, {:.1}]",
            self.successes,
            self.episodes,
            100.0 * self.rate,
            100.0 * self.ci95[0],
            100.0 * self.ci95[1]
        )
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub step: u64,
    pub success: Rate,
    /// The validation loss logged at this step (or the latest before it).
    pub val_loss: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluated {
    /// `best rollout`, `last` or `best validation`.
    pub checkpoint: String,
    pub step: u64,
    pub success: Rate,
    pub mean_return: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedResult {
    pub seed: u64,
    pub run: String,
    pub steps: u64,
    pub trained: bool,
    /// Where a run still training stands (its last checkpoint's step); absent once it is
    /// trained or before it starts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained_to: Option<u64>,
    /// The curve so far of a run an earlier sitting left unfinished, kept from the record: the
    /// work directory's run of the same settings, if any, is another one, not yet as far.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub earlier_sitting: bool,
    pub curve: Vec<CurvePoint>,
    /// Curve steps whose checkpoint this run no longer has and that were never rolled out
    /// under these settings ([`crate::runner::curve`]): the curve chose among the others.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub not_kept: Vec<u64>,
    pub finals: Vec<Evaluated>,
    /// By source tag, the sha256 of each file the run's training data was made from, as the
    /// dataset's manifest says: seeds trained on different machines are the same experiment
    /// only if these agree. Empty in records made before dtpipe kept it.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub data_sha256: BTreeMap<String, String>,
}

impl SeedResult {
    pub fn final_of(&self, checkpoint: &str) -> Option<&Evaluated> {
        self.finals.iter().find(|e| e.checkpoint == checkpoint)
    }
}

/// One of a method's three fresh-episode numbers pooled over the seeds that have it.
#[derive(Debug, Clone, PartialEq)]
pub struct PooledFinal {
    pub success: Rate,
    pub seeds: usize,
    /// The evaluated checkpoint's step in each of those seeds.
    pub steps: Vec<u64>,
}

impl PooledFinal {
    /// `70.5% (step 24000)` for one seed, `68.2% (3 seeds)` for several.
    fn text(&self) -> String {
        match self.steps.as_slice() {
            [step] => format!("{:.1}% (step {step})", 100.0 * self.success.rate),
            _ => format!("{:.1}% ({} seeds)", 100.0 * self.success.rate, self.seeds),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodResult {
    pub name: String,
    /// The seed paper's success rate for this row, in percent.
    pub paper: Option<f64>,
    pub data: Vec<String>,
    /// What `dtpipe train` was told (besides data, out, seed, keep-every).
    pub flags: serde_json::Value,
    pub seeds: Vec<SeedResult>,
    /// The chosen checkpoints' fresh episodes, pooled over the seeds that have them.
    pub selected: Option<Rate>,
    pub selected_seeds: usize,
}

impl MethodResult {
    /// `checkpoint`'s (`best rollout`, `last` or `best validation`) fresh episodes, pooled over
    /// the seeds that have evaluated it; `None` before any has.
    pub fn pooled_final(&self, checkpoint: &str) -> Option<PooledFinal> {
        let finals: Vec<&Evaluated> = self
            .seeds
            .iter()
            .filter_map(|s| s.final_of(checkpoint))
            .collect();
        if finals.is_empty() {
            return None;
        }
        Some(PooledFinal {
            success: Rate::new(
                finals.iter().map(|f| f.success.successes).sum(),
                finals.iter().map(|f| f.success.episodes).sum(),
            ),
            seeds: finals.len(),
            steps: finals.iter().map(|f| f.step).collect(),
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceResult {
    pub tag: String,
    pub file: String,
    pub episodes: usize,
    pub successful: usize,
    pub steps: usize,
    /// The file's sha256 (from the first dataset made of it); absent from records made
    /// before dtpipe kept it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    pub target: String,
    pub target_rtg: Option<f32>,
    pub success: Rate,
    pub mean_return: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepResult {
    pub method: String,
    pub run: String,
    pub step: u64,
    pub rows: Vec<SweepRow>,
    /// The sweep's targets, episodes, horizon and seed (a record stands only for the same).
    #[serde(default)]
    pub settings: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExperimentResults {
    pub name: String,
    pub description: String,
    pub sources: Vec<SourceResult>,
    pub curve: serde_json::Value,
    pub eval: serde_json::Value,
    pub methods: Vec<MethodResult>,
    pub sweep: Option<SweepResult>,
    /// Every stage done.
    pub complete: bool,
    /// Seconds per run: training (all sittings) and its evaluations. Not part of the result.
    pub wall_s: BTreeMap<String, [f64; 2]>,
    /// Per run, the machines its training and evaluations ran on (see [`crate::machine`]);
    /// absent from results written before machines were recorded. Not part of the result.
    #[serde(default)]
    pub machines: BTreeMap<String, BTreeSet<String>>,
}

impl ExperimentResults {
    /// Whether any run has trained, started training or been evaluated.
    pub fn has_progress(&self) -> bool {
        self.methods.iter().flat_map(|m| &m.seeds).any(|s| {
            s.trained || s.trained_to.is_some() || !s.curve.is_empty() || !s.finals.is_empty()
        })
    }
}

/// What a run cost and where: its `wall_s` and `machines` entries.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunCost {
    /// Training (all sittings) and evaluation seconds.
    pub wall: [f64; 2],
    pub machines: BTreeSet<String>,
}

fn val_loss_at(rows: &[MetricsRow], step: u64) -> Option<f64> {
    rows.iter()
        .filter(|r| r.step <= step)
        .filter_map(|r| r.val_loss)
        .next_back()
}

fn seed_result(
    plan: &Plan,
    run: &RunPlan,
    timings: &Timings,
    datasets: &[Option<DatasetRead>],
) -> Result<(SeedResult, RunCost)> {
    let state = train_state(run)?;
    let trained = state == TrainState::Done;
    let trained_to = match state {
        TrainState::Resume { from } => Some(from),
        _ => None,
    };
    let metrics = read_metrics(&run.dir)?;
    let mut eval_s = 0.0;
    let mut machines = BTreeSet::new();
    let curve_settings = plan.curve_settings();
    let mut curve = Vec::new();
    let (points, not_kept) = crate::runner::curve(plan, run)?;
    for (step, r) in points {
        if let Some((successes, finished)) = r {
            curve.push(CurvePoint {
                step,
                success: Rate::new(successes, finished),
                val_loss: val_loss_at(&metrics, step),
            });
            let path = plan.report_path(run, step, &curve_settings);
            eval_s += timings.get(&path).unwrap_or(0.0);
            machines.extend(timings.machines_of(&path));
        }
    }
    let mut finals = Vec::new();
    let settings = plan.final_settings();
    if trained {
        for (step, _, label) in final_checkpoints(plan, run)? {
            let path = plan.report_path(run, step, &settings);
            if let Some(report) = read_report(&path)? {
                let r = &report.results[0];
                finals.push(Evaluated {
                    checkpoint: label.into(),
                    step,
                    success: Rate::new(r.successes, r.finished),
                    mean_return: r.mean_return,
                });
                eval_s += timings.get(&path).unwrap_or(0.0);
                machines.extend(timings.machines_of(&path));
            }
        }
    }
    let config = run.dir.join(dtpipe_core::run::CONFIG_FILE);
    let data_sha256 = trained_on(run, &config, datasets[run.dataset].as_ref())?;
    let train_s = timings.get(&config).unwrap_or(0.0);
    machines.extend(timings.machines_of(&config));
    Ok((
        SeedResult {
            seed: run.seed,
            run: run.name.clone(),
            steps: run.steps,
            trained,
            trained_to,
            earlier_sitting: false,
            curve,
            not_kept,
            finals,
            data_sha256,
        },
        RunCost {
            wall: [train_s, eval_s],
            machines,
        },
    ))
}

/// A dataset of the work directory as the table reads it: its manifest and that file's
/// sha256 (what a run's config names). Read once per table, not once per run.
struct DatasetRead {
    manifest: dtpipe_dataset::Manifest,
    sha256: String,
}

impl DatasetRead {
    /// `None` when the dataset is not made (yet, or in this checkout).
    fn of(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(dtpipe_dataset::MANIFEST_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let sha256 = dtpipe_dataset::sha256_file(&path)
            .with_context(|| format!("cannot hash {}", path.display()))?;
        Ok(Some(Self {
            manifest: dtpipe_dataset::Manifest::load(dir)?,
            sha256,
        }))
    }

    /// The sha256 of the input file of source `tag`.
    fn input_sha256(&self, tag: &str) -> Option<&str> {
        let input = self.manifest.inputs.iter().find(|i| i.tag == tag)?;
        Some(&input.sha256)
    }
}

/// The sha256 of each source file `run` was trained on, by tag: its dataset's inputs, when
/// that manifest is the one the run's config names (a dataset made again since is another).
/// Empty before the run starts.
fn trained_on(
    run: &RunPlan,
    config: &Path,
    dataset: Option<&DatasetRead>,
) -> Result<BTreeMap<String, String>> {
    let Some(dataset) = dataset.filter(|_| config.exists()) else {
        return Ok(BTreeMap::new());
    };
    let trained = dtpipe_core::RunConfig::load(&run.dir)
        .with_context(|| format!("cannot read the run config of {}", run.dir.display()))?;
    if trained.data.manifest_sha256 != dataset.sha256 {
        return Ok(BTreeMap::new());
    }
    Ok(dataset
        .manifest
        .inputs
        .iter()
        .map(|i| (i.tag.clone(), i.sha256.clone()))
        .collect())
}

/// Whether a run's result holds everything the plan asks of it.
pub(crate) fn finished(plan: &Plan, seed: &SeedResult) -> bool {
    seed.trained
        && seed.final_of("best rollout").is_some()
        && (!plan.experiment.eval.all_checkpoints || seed.final_of("last").is_some())
}

/// Reads what is finished of `plan` into one table: from the work directory, and for what it
/// does not hold (a fresh checkout), from the record of an earlier results file.
pub fn gather(plan: &Plan, timings: &Timings, recorded: &Recorded) -> Result<ExperimentResults> {
    let e = &plan.experiment;
    let datasets = plan
        .datasets
        .iter()
        .map(|d| DatasetRead::of(&d.dir))
        .collect::<Result<Vec<_>>>()?;
    let mut sources = Vec::new();
    for s in &plan.sources {
        let file = s
            .collect
            .as_ref()
            .map(|inv| inv.display())
            .unwrap_or_else(|| s.file.display().to_string());
        // The counts of the first dataset that holds the source.
        let read = plan
            .datasets
            .iter()
            .zip(&datasets)
            .find_map(|(d, read)| read.as_ref().filter(|_| d.tags.contains(&s.tag)));
        let counts = match read {
            Some(d) => d.manifest.counts_per_source.get(&s.tag).map(|c| {
                let sha256 = d.input_sha256(&s.tag).map(str::to_string);
                (c.episodes, c.successful_episodes, c.steps, sha256)
            }),
            None => recorded
                .source(&s.tag, &file)
                .map(|r| (r.episodes, r.successful, r.steps, r.sha256.clone())),
        };
        if let Some((episodes, successful, steps, sha256)) = counts {
            sources.push(SourceResult {
                tag: s.tag.clone(),
                file,
                episodes,
                successful,
                steps,
                sha256,
            });
        }
    }
    let mut methods: Vec<MethodResult> = Vec::new();
    let (mut wall_s, mut machines) = (BTreeMap::new(), BTreeMap::new());
    let mut complete = true;
    for spec in &e.method {
        let mut row: Option<MethodResult> = None;
        for run in plan.runs.iter().filter(|r| r.method == spec.name) {
            let (mut seed, mut cost) = seed_result(plan, run, timings, &datasets)?;
            if !finished(plan, &seed) {
                if let Some((record, recorded_cost)) = recorded.run(plan, run) {
                    (seed, cost) = (record.clone(), recorded_cost);
                    // A record made under the run's legacy name is the run's under this one.
                    seed.run = run.name.clone();
                } else if let Some((record, recorded_cost)) = recorded.unfinished(plan, run)
                    && record.curve.len() > seed.curve.len()
                {
                    // The curve so far of an earlier sitting, until this one's run passes it.
                    (seed, cost) = (record.clone(), recorded_cost);
                    seed.run = run.name.clone();
                    seed.earlier_sitting = true;
                }
            }
            wall_s.insert(run.name.clone(), cost.wall);
            if !cost.machines.is_empty() {
                machines.insert(run.name.clone(), cost.machines);
            }
            complete &= finished(plan, &seed);
            row.get_or_insert_with(|| MethodResult {
                name: spec.name.clone(),
                paper: spec.paper,
                data: plan.datasets[run.dataset].tags.clone(),
                flags: serde_json::to_value(&run.flags).expect("TOML values are JSON values"),
                seeds: Vec::new(),
                selected: None,
                selected_seeds: 0,
            })
            .seeds
            .push(seed);
        }
        methods.extend(row);
    }
    for m in &mut methods {
        if let Some(chosen) = m.pooled_final("best rollout") {
            m.selected = Some(chosen.success);
            m.selected_seeds = chosen.seeds;
        }
    }
    let (curve, eval) = settings_json(plan);
    let mut results = ExperimentResults {
        name: e.name.clone(),
        description: e.description.clone(),
        sources,
        curve,
        eval,
        methods,
        sweep: None,
        complete,
        wall_s,
        machines,
    };
    if let (Some(settings), Some((run, step))) =
        (plan.sweep_settings(), sweep_choice(plan, &results))
    {
        let path = plan.report_path(run, step, &settings);
        match read_report(&path)? {
            Some(report) => {
                results.sweep = Some(SweepResult {
                    method: run.method.clone(),
                    run: run.name.clone(),
                    step,
                    rows: report
                        .results
                        .iter()
                        .map(|r| SweepRow {
                            target: r.target.clone(),
                            target_rtg: r.target_rtg,
                            success: Rate::new(r.successes, r.finished),
                            mean_return: r.mean_return,
                        })
                        .collect(),
                    settings: sweep_settings_json(plan),
                });
            }
            None => match recorded.sweep(plan, run, step) {
                Some(record) => {
                    results.sweep = Some(SweepResult {
                        run: run.name.clone(),
                        ..record.clone()
                    })
                }
                None => results.complete = false,
            },
        }
    }
    Ok(results)
}

/// The run and step the sweep evaluates: the named method's (else the DT row with the best
/// pooled final success) first seed, at the checkpoint its curve chose; once that is known.
pub fn sweep_choice<'p>(plan: &'p Plan, results: &ExperimentResults) -> Option<(&'p RunPlan, u64)> {
    let sweep = plan.experiment.sweep.as_ref()?;
    let method = match &sweep.method {
        Some(m) => results.methods.iter().find(|r| &r.name == m)?,
        None => {
            results
                .methods
                .iter()
                .filter(|m| plan.runs.iter().any(|r| r.method == m.name && r.is_dt))
                .filter_map(|m| m.selected.as_ref().map(|s| (s.rate, m)))
                .max_by(|a, b| a.0.total_cmp(&b.0))?
                .1
        }
    };
    let seed = method.seeds.first()?;
    let step = seed.final_of("best rollout")?.step;
    let run = plan.runs.iter().find(|r| r.name == seed.run)?;
    Some((run, step))
}

/// What the RTG sweep does in a sitting that runs the rows `only` names (`--only`; empty: every
/// row). The runner and the dry run both ask here, so the plan they print is the work done.
pub enum SweepStage<'p> {
    /// The experiment has no sweep, or no DT row has a chosen checkpoint to sweep.
    Absent,
    /// Rows are still to run: the best DT of a partial table may not be the table's.
    Waits,
    /// The sweep's run is not one of the rows `--only` names: sweeping it is that row's work,
    /// and may need data the named rows do not (Can's MG tier for a DT-3 sweep after
    /// `--only "BC (PH only)"`).
    NotNamed(&'p RunPlan),
    /// The run and checkpoint step to sweep ([`sweep_choice`]).
    Due(&'p RunPlan, u64),
}

/// The sweep's stage for the table `results` under `only` ([`SweepStage`]).
pub fn sweep_stage<'p>(
    plan: &'p Plan,
    results: &ExperimentResults,
    only: &crate::runner::Selection,
) -> SweepStage<'p> {
    if plan.experiment.sweep.is_none() {
        return SweepStage::Absent;
    }
    let every_row = results
        .methods
        .iter()
        .all(|m| m.seeds.iter().all(|s| finished(plan, s)));
    if !every_row {
        return SweepStage::Waits;
    }
    match sweep_choice(plan, results) {
        None => SweepStage::Absent,
        Some((run, _)) if !only.contains(run) => SweepStage::NotNamed(run),
        Some((run, step)) => SweepStage::Due(run, step),
    }
}

fn flag_text(flags: &serde_json::Value, key: &str) -> Option<String> {
    flags.get(key).map(|v| match v {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    })
}

fn minutes(s: f64) -> String {
    if s <= 0.0 {
        "–".into()
    } else {
        format!("{:.0} min", s / 60.0)
    }
}

impl ExperimentResults {
    /// What results.md says under the data table about the bytes each run was trained on:
    /// runs whose files differ from the table's (seeds that are not the same experiment), and
    /// runs recorded without their files' hashes (made by the same command lines, not checked).
    pub fn data_notes(&self) -> Vec<String> {
        let table: BTreeMap<&str, &str> = self
            .sources
            .iter()
            .filter_map(|s| Some((s.tag.as_str(), s.sha256.as_deref()?)))
            .collect();
        let mut notes = Vec::new();
        let mut unrecorded = Vec::new();
        for seed in self.methods.iter().flat_map(|m| &m.seeds) {
            if seed.data_sha256.is_empty() {
                if seed.trained || seed.trained_to.is_some() {
                    unrecorded.push(format!("`{}`", seed.run));
                }
                continue;
            }
            let differ: Vec<String> = seed
                .data_sha256
                .iter()
                .filter_map(|(tag, sha)| {
                    let here = table.get(tag.as_str())?;
                    (here != sha).then(|| {
                        format!(
                            "{tag} {} (the table's: {})",
                            short_hash(sha),
                            short_hash(here)
                        )
                    })
                })
                .collect();
            if !differ.is_empty() {
                notes.push(format!(
                    "**`{}` was trained on other bytes**: {}. Its numbers are not those of the \
                     files above; collect them again or rerun it here.",
                    seed.run,
                    differ.join(", ")
                ));
            }
        }
        if !unrecorded.is_empty() {
            notes.push(format!(
                "The data of {} is not recorded (trained before dtpipe kept the files' sha256s): \
                 made by the same command lines, not checked to be the same bytes.",
                unrecorded.join(", ")
            ));
        }
        notes
    }

    /// Every success rate results.md shows: each run's curve points and fresh-episode finals,
    /// each row's pooled numbers (curve points; the curve's choice, last, best validation) and
    /// the sweep's rows. What a document may quote from these results.
    pub fn rates(&self) -> Vec<Rate> {
        let mut rates = Vec::new();
        for method in &self.methods {
            let mut steps = BTreeSet::new();
            for seed in &method.seeds {
                rates.extend(seed.curve.iter().map(|p| p.success.clone()));
                rates.extend(seed.finals.iter().map(|f| f.success.clone()));
                steps.extend(seed.curve.iter().map(|p| p.step));
            }
            if method.seeds.len() > 1 {
                rates.extend(steps.into_iter().map(|step| {
                    let (k, n) = pooled_at(method, step);
                    Rate::new(k, n)
                }));
            }
            rates.extend(method.selected.clone());
            for checkpoint in ["best rollout", "last", "best validation"] {
                rates.extend(method.pooled_final(checkpoint).map(|p| p.success));
            }
        }
        if let Some(sweep) = &self.sweep {
            rates.extend(sweep.rows.iter().map(|r| r.success.clone()));
        }
        rates
    }

    /// `results.md`.
    pub fn markdown(&self, plan: &Plan, command: &str) -> String {
        let e = &plan.experiment;
        let mut md = format!("# {}\n\n", self.name);
        if !self.description.is_empty() {
            md.push_str(&format!("{}\n\n", self.description.trim()));
        }
        md.push_str(&format!(
            "Made by `{command}` (every stage's command line is printed as it runs; \
             `--dry-run` lists them). {}\n\n",
            match (self.complete, &e.runs_of) {
                (true, _) => "Every stage is done.".to_string(),
                (false, None) => "**Not every stage is done yet**: rows without numbers are \
                                  still to run; rerun the command to continue."
                    .to_string(),
                (false, Some(owner)) => format!(
                    "**Not every stage is done yet**: rows without numbers are still to run. \
                     This file trains none of its runs (they are `{owner}`'s): one not trained \
                     in the work directory waits for `{owner}`'s file to train it; rerun the \
                     command then."
                ),
            }
        ));
        md.push_str("## Data\n\n| source | made by | episodes | successful | steps | sha256 |\n|---|---|---:|---:|---:|---|\n");
        for s in &self.sources {
            md.push_str(&format!(
                "| {} | `{}` | {} | {} | {} | {} |\n",
                s.tag,
                s.file,
                s.episodes,
                s.successful,
                s.steps,
                s.sha256.as_deref().map_or("–", short_hash)
            ));
        }
        for note in self.data_notes() {
            md.push_str(&format!("\n{note}\n"));
        }
        // Parsed as dtpipe-core's enum, so the note follows the one definition of the signal.
        let signal = e
            .preprocess
            .get("success-signal")
            .and_then(|v| v.clone().try_into::<dtpipe_core::SuccessSignal>().ok());
        if signal == Some(dtpipe_core::SuccessSignal::Dones) {
            md.push_str(
                "\n**successful** counts the demos the success signal gives a bonus: under \
                 `dones` that is every demo (each one's last step is flagged), not the ones that \
                 succeeded, which the `dtpipe collect` line reports as it runs.\n",
            );
        }
        let ev = &e.eval;
        md.push_str(&format!(
            "\n## Results\n\n**ours**: success on {} fresh episodes per training seed (eval seed \
             {}, horizon {}, target return {}, {}) of the checkpoint each run's \
             learning curve chose (most successes over {} episodes on other starts, eval seed \
             {}, every {} steps); seeds pooled, 95% Wilson interval. The interval counts \
             episodes, not training seeds: **per seed** shows how far the seeds differ. **last** \
             and **best val**: the same fresh episodes on each run's last checkpoint and on its \
             best-validation-loss checkpoint, seeds pooled. The seed paper's column is its \
             reported success rate.\n\n",
            ev.episodes,
            ev.seed,
            ev.horizon,
            ev.target_rtg,
            crate::spec::describe_actions(ev.actions),
            e.curve.episodes,
            e.curve.seed,
            e.curve.every
        ));
        md.push_str("| method | seed paper | ours | seeds | per seed | last | best val | schedule | train wall (per seed) |\n|---|---:|---|---:|---|---|---|---|---:|\n");
        for m in &self.methods {
            let per_seed: Vec<String> = m
                .seeds
                .iter()
                .filter_map(|s| {
                    s.final_of("best rollout")
                        .map(|f| format!("{:.0}%", 100.0 * f.success.rate))
                })
                .collect();
            let first = m.seeds.first();
            let other = |label: &str| {
                m.pooled_final(label)
                    .map(|f| f.text())
                    .unwrap_or_else(|| "–".into())
            };
            let mut schedule = format!(
                "{} steps, batch {}, warmup {}, {}, {}",
                first.map_or(0, |s| s.steps),
                flag_text(&m.flags, "batch").unwrap_or_else(|| "256".into()),
                flag_text(&m.flags, "warmup-steps").unwrap_or_else(|| "2000".into()),
                flag_text(&m.flags, "schedule").unwrap_or_else(|| "constant".into()),
                flag_text(&m.flags, "preset").unwrap_or_else(|| "small".into()),
            );
            if let Some(oversample) = flag_text(&m.flags, "oversample") {
                schedule.push_str(&format!(", oversample {oversample}"));
            }
            if let Some(decay) = flag_text(&m.flags, "ema-decay") {
                schedule.push_str(&format!(", weight average (EMA {decay})"));
            }
            // An interrupted training's wall so far is not what the run costs.
            let walls: Vec<f64> = m
                .seeds
                .iter()
                .filter(|s| s.trained)
                .filter_map(|s| self.wall_s.get(&s.run).map(|w| w[0]))
                .filter(|w| *w > 0.0)
                .collect();
            let wall = if walls.is_empty() {
                "–".into()
            } else {
                minutes(walls.iter().sum::<f64>() / walls.len() as f64)
            };
            md.push_str(&format!(
                "| {} | {} | {} | {}/{} | {} | {} | {} | {} | {} |\n",
                m.name,
                m.paper
                    .map(|p| format!("{p:.0}%"))
                    .unwrap_or_else(|| "–".into()),
                m.selected
                    .as_ref()
                    .map(Rate::text)
                    .unwrap_or_else(|| "pending".into()),
                m.selected_seeds,
                m.seeds.len(),
                if per_seed.is_empty() {
                    "–".into()
                } else {
                    per_seed.join(", ")
                },
                other("last"),
                other("best validation"),
                schedule,
                wall
            ));
        }
        md.push_str("\n![final success](final.png)\n\n## Runs\n\n| method | seed | run | trained | chosen step | best rollout | last | best val | eval wall | machine |\n|---|---:|---|---|---:|---|---|---|---:|---|\n");
        // Machines by a short label (M1, M2, …), listed under the table: a wall time is only
        // comparable on the same one.
        let labels: BTreeMap<&str, String> = self
            .machines
            .values()
            .flatten()
            .filter(|m| m.as_str() != crate::machine::NOT_RECORDED)
            .collect::<BTreeSet<_>>()
            .into_iter()
            .enumerate()
            .map(|(i, m)| (m.as_str(), format!("M{}", i + 1)))
            .collect();
        let machine_of = |run: &str| match self.machines.get(run) {
            Some(ms) => ms
                .iter()
                .map(|m| labels.get(m.as_str()).cloned().unwrap_or_else(|| m.clone()))
                .collect::<Vec<_>>()
                .join(", "),
            None => "–".into(),
        };
        for m in &self.methods {
            for s in &m.seeds {
                let f = |label: &str| {
                    s.final_of(label)
                        .map(|f| format!("{} (step {})", f.success.text(), f.step))
                        .unwrap_or_else(|| "–".into())
                };
                md.push_str(&format!(
                    "| {} | {} | `{}` | {} | {} | {} | {} | {} | {} | {} |\n",
                    m.name,
                    s.seed,
                    s.run,
                    match (s.trained, s.trained_to) {
                        (true, _) => "yes".to_string(),
                        (false, Some(step)) if s.earlier_sitting => {
                            format!("to step {step} of {} in an earlier sitting", s.steps)
                        }
                        (false, Some(step)) => format!("to step {step} of {}", s.steps),
                        (false, None) => "no".to_string(),
                    },
                    s.final_of("best rollout")
                        .map(|f| f.step.to_string())
                        .unwrap_or_else(|| "–".into()),
                    f("best rollout"),
                    f("last"),
                    f("best validation"),
                    minutes(self.wall_s.get(&s.run).map_or(0.0, |w| w[1])),
                    machine_of(&s.run)
                ));
            }
        }
        if !labels.is_empty() {
            md.push_str(
                "\nMachines the wall times were measured on (a run that crossed sittings may \
                 name several; \"not recorded\": seconds measured before dtpipe recorded the \
                 machine):\n\n",
            );
            for (machine, label) in &labels {
                md.push_str(&format!("- {label}: {machine}\n"));
            }
        }
        md.push_str(&format!(
            "\n## Learning curves\n\nRollout success at each kept checkpoint ({} episodes per \
             point and seed, eval seed {}; seeds pooled, 95% Wilson interval, then each seed's \
             successes where a row has several), and the validation loss logged there (first \
             seed).\n\n![learning curves](curves.png)\n\n",
            e.curve.episodes, e.curve.seed
        ));
        let steps: std::collections::BTreeSet<u64> = self
            .methods
            .iter()
            .flat_map(|m| {
                m.seeds.iter().flat_map(|s| {
                    s.curve
                        .iter()
                        .map(|p| p.step)
                        .chain(s.not_kept.iter().copied())
                })
            })
            .collect();
        md.push_str("| step |");
        for m in &self.methods {
            md.push_str(&format!(" {} |", m.name));
        }
        md.push_str("\n|---:|");
        md.push_str(&"---|".repeat(self.methods.len()));
        md.push('\n');
        for step in steps {
            md.push_str(&format!("| {step} |"));
            for m in &self.methods {
                let (k, n) = pooled_at(m, step);
                let val = m
                    .seeds
                    .first()
                    .and_then(|s| s.curve.iter().find(|p| p.step == step))
                    .and_then(|p| p.val_loss);
                // Pooled seeds hide how far apart they are: a row of several says each one's.
                let per_seed: Vec<String> = m
                    .seeds
                    .iter()
                    .filter_map(|s| s.curve.iter().find(|p| p.step == step))
                    .map(|p| p.success.successes.to_string())
                    .collect();
                let lost: Vec<String> = m
                    .seeds
                    .iter()
                    .filter(|s| s.not_kept.contains(&step))
                    .map(|s| s.seed.to_string())
                    .collect();
                let lost = match lost.len() {
                    0 => String::new(),
                    1 => format!("seed {} not kept", lost[0]),
                    _ => format!("seeds {} not kept", lost.join(", ")),
                };
                if n == 0 && lost.is_empty() {
                    md.push_str(" |");
                } else if n == 0 {
                    md.push_str(&format!(" {lost} |"));
                } else {
                    md.push_str(&format!(
                        " {}{}{}{} |",
                        Rate::new(k, n).text(),
                        if per_seed.len() > 1 {
                            format!("; per seed {}", per_seed.join(" / "))
                        } else {
                            String::new()
                        },
                        val.map(|v| format!(", val {v:.3}")).unwrap_or_default(),
                        if lost.is_empty() {
                            lost
                        } else {
                            format!("; {lost}")
                        }
                    ));
                }
            }
            md.push('\n');
        }
        if self
            .methods
            .iter()
            .any(|m| m.seeds.iter().any(|s| !s.not_kept.is_empty()))
        {
            md.push_str(
                "\n**not kept**: that seed's run no longer has the checkpoint, and it was not \
                 rolled out under these settings before (a run restored from a carry holds only \
                 the checkpoints the carry did: its last, and those its final evaluations \
                 exported); its curve chose among the steps it has.\n",
            );
        }
        if let Some(s) = &self.sweep {
            md.push_str(&format!(
                "\n## Return conditioning\n\n{} (`{}`, step {}) on the fresh starts, {} episodes \
                 per target.\n\n| target | return | success | mean return |\n|---|---:|---|---:|\n",
                s.method,
                s.run,
                s.step,
                e.sweep.as_ref().map_or(0, |s| s.episodes)
            ));
            for r in &s.rows {
                md.push_str(&format!(
                    "| {} | {} | {} | {:.1} |\n",
                    r.target,
                    r.target_rtg.map(|t| format!("{t:.0}")).unwrap_or_default(),
                    r.success.text(),
                    r.mean_return
                ));
            }
            md.push_str("\n![return sweep](sweep.png)\n");
        }
        md
    }

    /// `results.md`, `results.json`, `curves.png`, `final.png` and `sweep.png` into `dir`.
    pub fn write(&self, plan: &Plan, dir: &Path, command: &str) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let json = serde_json::to_string_pretty(self)?;
        dtpipe_core::write_atomic(&dir.join("results.json"), json.as_bytes())?;
        dtpipe_core::write_atomic(
            &dir.join("results.md"),
            self.markdown(plan, command).as_bytes(),
        )?;
        crate::plot::curves(self, &dir.join("curves.png"))?;
        crate::plot::finals(self, &dir.join("final.png"))?;
        if let (Some(settings), Some(s)) = (plan.sweep_settings(), &self.sweep) {
            let run = plan.runs.iter().find(|r| r.name == s.run).expect("planned");
            let figure = plan
                .report_path(run, s.step, &settings)
                .with_extension("png");
            if figure.exists() {
                std::fs::copy(&figure, dir.join("sweep.png"))
                    .with_context(|| format!("cannot copy {}", figure.display()))?;
            }
        }
        Ok(())
    }
}

/// A method's curve successes at `step`, pooled over its seeds.
pub fn pooled_at(m: &MethodResult, step: u64) -> (usize, usize) {
    m.seeds
        .iter()
        .filter_map(|s| s.curve.iter().find(|p| p.step == step))
        .fold((0, 0), |(k, n), p| {
            (k + p.success.successes, n + p.success.episodes)
        })
}

/// Training samples per second measured by the runs of the same preset and K, with what it is:
/// the median of the rows this machine logged where there are any (another CPU trains at
/// another rate: a run carried across sittings can hold both), else of every row.
fn measured_rate(plan: &Plan, run: &RunPlan) -> Result<Option<(f64, &'static str)>> {
    let same = |r: &RunPlan| {
        r.flags.get("preset") == run.flags.get("preset")
            && crate::plan::context_of(&r.flags).ok() == crate::plan::context_of(&run.flags).ok()
    };
    let here = crate::machine::this_machine();
    let (mut mine, mut all) = (Vec::new(), Vec::new());
    for r in plan.runs.iter().filter(|r| same(r)) {
        for row in read_metrics(&r.dir)? {
            if row.machine.as_deref() == Some(here) {
                mine.push(row.samples_per_s);
            }
            all.push(row.samples_per_s);
        }
    }
    let (mut rates, note) = if mine.is_empty() {
        (all, "measured on other machines")
    } else {
        (mine, "measured here")
    };
    if rates.is_empty() {
        return Ok(None);
    }
    rates.sort_by(f64::total_cmp);
    Ok(Some((rates[rates.len() / 2], note)))
}

/// Env steps a collected demo takes (failed attempts aside): the mean demo length of dtpipe's
/// scripted collections at seed 0 (Lift PH 36, MH 69; Can PH 130, MH 218: `num_samples` of the
/// collected files); an MG rollout runs to its horizon.
fn demo_steps(c: &crate::spec::CollectSpec) -> f64 {
    match (c.task.as_str(), c.tier.as_str()) {
        (_, "mg") => c.horizon.unwrap_or(150) as f64,
        ("can", "ph") => 130.0,
        ("can", _) => 218.0,
        (_, "ph") => 36.0,
        _ => 69.0,
    }
}

/// The dry run: every stage, whether it is done, and the CPU time of what is left, from rates
/// measured by this experiment's finished stages where there are any; with `only` (`--only`),
/// of the named rows' runs and the data they need.
pub fn estimate(
    plan: &Plan,
    timings: &Timings,
    recorded: &Recorded,
    only: &crate::runner::Selection,
) -> Result<Vec<String>> {
    let e = &plan.experiment;
    let mut lines = Vec::new();
    let mut total = 0.0;
    let selected = |r: &RunPlan| only.contains(r);
    // The runs another process holds now: a sitting leaves them, and the data only they need.
    let mut busy = BTreeMap::new();
    for run in plan.runs.iter().filter(|r| selected(r)) {
        if let Some(holder) = crate::runner::holder_of(run)? {
            busy.insert(run.name.clone(), holder);
        }
    }
    // The runs a `runs-of` file leaves to the experiment that trains them.
    let mut untrained = BTreeMap::new();
    for run in plan.runs.iter().filter(|r| selected(r)) {
        if let Some(why) = crate::runner::untrained_here(plan, run)? {
            untrained.insert(run.name.clone(), why);
        }
    }
    // Data is needed only by runs the record does not hold.
    let pending: Vec<&RunPlan> = plan
        .runs
        .iter()
        .filter(|r| {
            selected(r)
                && recorded.run(plan, r).is_none()
                && !busy.contains_key(&r.name)
                && !untrained.contains_key(&r.name)
        })
        .collect();
    let needed = |tag: &str| {
        pending
            .iter()
            .any(|r| plan.datasets[r.dataset].tags.iter().any(|t| t == tag))
    };
    // env steps/s: the mean over the reports already written, else a 2-worker guess.
    let mut env_rates = Vec::new();
    for run in &plan.runs {
        for step in plan.curve_steps(run) {
            if let Some(r) = read_report(&plan.report_path(run, step, &plan.curve_settings()))? {
                env_rates.push(r.throughput.env_steps_per_s);
            }
        }
    }
    let (env_rate, env_note) = if env_rates.is_empty() {
        (100.0, "guessed: 100 env steps/s")
    } else {
        (
            env_rates.iter().sum::<f64>() / env_rates.len() as f64,
            "measured here",
        )
    };
    for s in &plan.sources {
        match &s.collect {
            Some(inv) if !s.file.exists() && !needed(&s.tag) => lines.push(format!(
                "unneeded      {} (its runs are recorded or not named by {})",
                inv.display(),
                only.flags()
            )),
            Some(inv) if !s.file.exists() => {
                let c = e
                    .data
                    .iter()
                    .find(|d| d.tag == s.tag)
                    .and_then(|d| d.collect.as_ref());
                let n = c.and_then(|c| c.episodes).unwrap_or(300) as f64;
                let per = c.map_or(120.0, demo_steps);
                let secs = n * per / 90.0;
                total += secs;
                lines.push(format!("todo  {:>6}  {}", minutes(secs), inv.display()));
            }
            Some(inv) => lines.push(format!("done  {:>6}  {}", "", inv.display())),
            None => lines.push(format!("given         {}", s.file.display())),
        }
    }
    for (i, d) in plan.datasets.iter().enumerate() {
        let state = if d.dir.exists() {
            "done"
        } else if pending.iter().any(|r| r.dataset == i) {
            "todo"
        } else {
            "unneeded"
        };
        lines.push(format!("{state}  {:>6}  {}", "", d.invocation.display()));
    }
    let eval_secs = |episodes: usize| episodes as f64 * e.eval.horizon as f64 * 0.7 / env_rate;
    for run in &plan.runs {
        if !selected(run) {
            lines.push(format!(
                "skipped       {} (not named by {})",
                run.name,
                only.flags()
            ));
            continue;
        }
        if recorded.run(plan, run).is_some() {
            lines.push(format!(
                "recorded      {} ({})",
                run.name,
                recorded.describe()
            ));
            continue;
        }
        if let Some(holder) = busy.get(&run.name) {
            lines.push(format!(
                "busy          {} ({} {holder}; left to it)",
                run.name,
                holder.role.doing()
            ));
            continue;
        }
        if let Some(why) = untrained.get(&run.name) {
            lines.push(format!(
                "untrained     {} ({why}; this file trains none: `{}`'s runs)",
                run.name,
                e.runs_of.as_deref().unwrap_or_default()
            ));
            continue;
        }
        let batch = run
            .flags
            .get("batch")
            .and_then(|v| v.as_integer())
            .unwrap_or(256) as f64;
        let (rate, note) = match measured_rate(plan, run)? {
            Some(measured) => measured,
            None => {
                let k = crate::plan::context_of(&run.flags)?.1 as f64;
                let preset = run
                    .flags
                    .get("preset")
                    .and_then(|v| v.as_str())
                    .unwrap_or("small");
                let base = match preset {
                    "tiny" => 40_000.0,
                    "large" => 400.0,
                    _ => 2_100.0,
                };
                (base * (3.0 / k.max(3.0)), "guessed")
            }
        };
        // A run this work directory lacks but the results directory carries resumes from its
        // carry, with the carry's curve reports.
        let train = train_state(run)?;
        let carried = match train {
            TrainState::Fresh { .. } => crate::carry::load(plan, run)?,
            _ => None,
        };
        let (state, left) = match (train, &carried) {
            (TrainState::Done, _) => ("done".to_string(), 0),
            (TrainState::Fresh { .. }, Some(c)) => (
                format!("carried at {}", c.step),
                run.steps.saturating_sub(c.step),
            ),
            (TrainState::Fresh { .. }, None) => ("todo".to_string(), run.steps),
            (TrainState::Resume { from }, _) => (format!("at {from}"), run.steps - from),
        };
        let secs = left as f64 * batch / rate;
        total += secs;
        lines.push(format!(
            "{state:<5} {:>6}  {}  ({:.0} samples/s {note})",
            minutes(secs),
            run.invocation.display(),
            rate
        ));
        let (points, not_kept) = crate::runner::curve(plan, run)?;
        let curve_settings = plan.curve_settings();
        let left_points = points
            .iter()
            .filter(|(step, r)| {
                r.is_none()
                    && !carried.as_ref().is_some_and(|c| {
                        c.holds(plan, &plan.report_path(run, *step, &curve_settings))
                    })
            })
            .count();
        let finals: usize = if e.eval.all_checkpoints { 3 } else { 1 };
        let done_finals = if train == TrainState::Done {
            let settings = plan.final_settings();
            final_checkpoints(plan, run)?
                .iter()
                .filter(|(step, _, _)| plan.report_path(run, *step, &settings).exists())
                .count()
        } else {
            0
        };
        let secs = eval_secs(left_points * e.curve.episodes)
            + eval_secs(finals.saturating_sub(done_finals) * e.eval.episodes);
        total += secs;
        lines.push(format!(
            "      {:>6}  eval {}: {} of {} curve points{} and {} final evaluations left \
             ({env_note})",
            minutes(secs),
            run.name,
            left_points,
            points.len(),
            if not_kept.is_empty() {
                String::new()
            } else {
                format!(" ({} not kept)", not_kept.len())
            },
            finals.saturating_sub(done_finals)
        ));
    }
    if let (Some(sweep), Some(settings)) = (e.sweep.as_ref(), plan.sweep_settings()) {
        let n = sweep
            .targets
            .rsplit(':')
            .next()
            .and_then(|n| n.parse().ok())
            .unwrap_or(1);
        let todo = format!("sweep {} targets × {} episodes", n, sweep.episodes);
        // Once the table is whole its sweep's run is known, and may be swept already.
        let done = match sweep_stage(plan, &gather(plan, timings, recorded)?, only) {
            SweepStage::Absent => None,
            SweepStage::Waits if !busy.is_empty() => {
                lines.push(
                    "skipped       sweep (it waits for the runs left to another process)".into(),
                );
                None
            }
            SweepStage::Waits if !untrained.is_empty() => {
                lines.push(
                    "skipped       sweep (it waits for the runs this file does not train)".into(),
                );
                None
            }
            SweepStage::Waits if plan.runs.iter().all(selected) => Some(false),
            SweepStage::Waits => {
                lines.push(format!(
                    "skipped       sweep (runs not named by {} are still to run)",
                    only.flags()
                ));
                None
            }
            SweepStage::NotNamed(run) => {
                lines.push(format!(
                    "skipped       sweep of {} seed {} (not named by {})",
                    run.method,
                    run.seed,
                    only.flags()
                ));
                None
            }
            SweepStage::Due(run, step) => Some(
                read_report(&plan.report_path(run, step, &settings))?.is_some()
                    || recorded.sweep(plan, run, step).is_some(),
            ),
        };
        match done {
            Some(true) => lines.push(format!("done          {todo}")),
            Some(false) => {
                let secs = eval_secs(n * sweep.episodes);
                total += secs;
                lines.push(format!("      {:>6}  {todo}", minutes(secs)));
            }
            None => {}
        }
    }
    lines.push(format!(
        "left: about {:.1} CPU hours on this machine (estimates from the rates named on each line)",
        total / 3600.0
    ));
    Ok(lines)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seed(seed: u64, finals: &[(&str, u64, usize)]) -> SeedResult {
        SeedResult {
            seed,
            run: format!("dt-3-s{seed}"),
            steps: 24000,
            trained: true,
            trained_to: None,
            earlier_sitting: false,
            data_sha256: BTreeMap::new(),
            curve: Vec::new(),
            not_kept: Vec::new(),
            finals: finals
                .iter()
                .map(|&(checkpoint, step, successes)| Evaluated {
                    checkpoint: checkpoint.into(),
                    step,
                    success: Rate::new(successes, 200),
                    mean_return: 0.0,
                })
                .collect(),
        }
    }

    /// An experiment's results with one row, DT-3, of `seeds`.
    fn one_row(sources: Vec<SourceResult>, seeds: Vec<SeedResult>) -> ExperimentResults {
        ExperimentResults {
            name: "t".into(),
            description: String::new(),
            sources,
            curve: serde_json::Value::Null,
            eval: serde_json::Value::Null,
            methods: vec![MethodResult {
                name: "DT-3".into(),
                paper: None,
                data: Vec::new(),
                flags: serde_json::Value::Null,
                seeds,
                selected: None,
                selected_seeds: 0,
            }],
            sweep: None,
            complete: false,
            wall_s: BTreeMap::new(),
            machines: BTreeMap::new(),
        }
    }

    /// The dry run's training rate is this machine's where it has logged one: a run carried
    /// from another CPU also holds that CPU's rows, which would skew the median.
    #[test]
    fn the_measured_rate_is_this_machines_where_it_has_one() {
        let tmp = tempfile::tempdir().unwrap();
        let mut e = crate::plan::test_experiment("");
        e.work = Some(tmp.path().join("work"));
        let plan = Plan::new(e).unwrap();
        let dt = |seed| {
            plan.runs
                .iter()
                .find(|r| r.method == "DT-3" && r.seed == seed)
                .unwrap()
        };
        let row = |step, samples_per_s, machine: Option<&str>| MetricsRow {
            step,
            train_loss: 1.0,
            val_loss: None,
            lr: 1e-4,
            grad_norm: 1.0,
            samples_per_s,
            data_wait: 0.0,
            machine: machine.map(str::to_string),
        };
        let write = |run: &RunPlan, rows: &[MetricsRow]| {
            std::fs::create_dir_all(&run.dir).unwrap();
            let lines: Vec<String> = rows
                .iter()
                .map(|r| serde_json::to_string(r).unwrap())
                .collect();
            std::fs::write(
                run.dir.join(dtpipe_core::run::METRICS_FILE),
                lines.join("\n"),
            )
            .unwrap();
        };
        assert_eq!(measured_rate(&plan, dt(0)).unwrap(), None);
        let other = Some("another CPU, 64 CPUs");
        write(
            dt(0),
            &[
                row(10, 900.0, other),
                row(20, 800.0, other),
                row(30, 700.0, None),
            ],
        );
        assert_eq!(
            measured_rate(&plan, dt(1)).unwrap(),
            Some((800.0, "measured on other machines")),
            "the other seed's rows count for a run of the same preset and K"
        );
        let here = Some(crate::machine::this_machine());
        write(dt(1), &[row(10, 300.0, here), row(20, 320.0, here)]);
        assert_eq!(
            measured_rate(&plan, dt(0)).unwrap(),
            Some((320.0, "measured here"))
        );
        // BC (K = 1) has measured nothing.
        let bc = plan.runs.iter().find(|r| r.method == "BC").unwrap();
        assert_eq!(measured_rate(&plan, bc).unwrap(), None);
    }

    #[test]
    fn fresh_episode_numbers_pool_over_the_seeds_that_have_them() {
        let method = MethodResult {
            name: "DT-3".into(),
            paper: None,
            data: Vec::new(),
            flags: serde_json::Value::Null,
            seeds: vec![
                seed(0, &[("best rollout", 12000, 183), ("last", 24000, 141)]),
                seed(1, &[("best rollout", 20000, 150), ("last", 24000, 120)]),
                // Still training: nothing evaluated yet.
                seed(2, &[]),
            ],
            selected: None,
            selected_seeds: 0,
        };
        let last = method.pooled_final("last").unwrap();
        assert_eq!((last.success.successes, last.success.episodes), (261, 400));
        assert_eq!((last.seeds, last.steps.clone()), (2, vec![24000, 24000]));
        assert_eq!(last.text(), "65.2% (2 seeds)");
        let chosen = method.pooled_final("best rollout").unwrap();
        assert_eq!(chosen.success, Rate::new(333, 400));
        assert_eq!(chosen.steps, vec![12000, 20000]);
        assert!(method.pooled_final("best validation").is_none());

        let alone = MethodResult {
            seeds: method.seeds[..1].to_vec(),
            ..method
        };
        assert_eq!(
            alone.pooled_final("last").unwrap().text(),
            "70.5% (step 24000)"
        );
    }

    /// A curve step one seed no longer has is said in the curve table, beside the others'.
    #[test]
    fn curve_steps_a_seed_does_not_keep_are_named_in_the_curve_table() {
        let plan = Plan::new(crate::plan::test_experiment("")).unwrap();
        let point = |step, successes| CurvePoint {
            step,
            success: Rate::new(successes, 50),
            val_loss: None,
        };
        let mut restored = seed(2, &[("best rollout", 24000, 150)]);
        restored.curve = vec![point(16000, 20), point(24000, 40)];
        restored.not_kept = vec![4000];
        let mut whole = seed(0, &[("best rollout", 24000, 160)]);
        whole.curve = vec![point(4000, 1), point(16000, 30), point(24000, 45)];
        let results = |seeds| one_row(Vec::new(), seeds);
        let md = results(vec![restored.clone()]).markdown(&plan, "dtpipe experiment t.toml");
        assert!(md.contains("| 4000 | seed 2 not kept |"), "{md}");
        assert!(md.contains("**not kept**"), "{md}");
        let md = results(vec![whole.clone(), restored.clone()]).markdown(&plan, "x");
        let one = format!("| 4000 | {}; seed 2 not kept |", Rate::new(1, 50).text());
        assert!(md.contains(&one), "{md}");
        assert!(md.contains("| 16000 | 50/100"), "{md}");
        let md = results(vec![whole]).markdown(&plan, "x");
        assert!(!md.contains("not kept"), "{md}");
        // A record read back keeps the steps.
        let text = serde_json::to_string(&restored).unwrap();
        assert_eq!(serde_json::from_str::<SeedResult>(&text).unwrap(), restored);
    }

    /// Seeds made on machines whose collected files differ are named under the data table;
    /// seeds without hashes (older records) are listed as unchecked; agreeing seeds say nothing.
    #[test]
    fn seeds_trained_on_other_bytes_are_named() {
        let hashes = |mg: &str| {
            BTreeMap::from([
                ("mg".to_string(), mg.to_string()),
                ("ph".into(), "ab".repeat(32)),
            ])
        };
        let mut same = seed(0, &[]);
        same.data_sha256 = hashes(&"cd".repeat(32));
        let mut other = seed(1, &[]);
        other.data_sha256 = hashes(&"ef".repeat(32));
        let older = seed(2, &[]);
        let source = |tag: &str, sha: String| SourceResult {
            tag: tag.into(),
            file: format!("{tag}.hdf5"),
            episodes: 1,
            successful: 1,
            steps: 1,
            sha256: Some(sha),
        };
        let mut results = one_row(
            vec![source("ph", "ab".repeat(32)), source("mg", "cd".repeat(32))],
            vec![same.clone(), other, older],
        );
        let notes = results.data_notes();
        assert_eq!(notes.len(), 2, "{notes:?}");
        assert!(notes[0].starts_with("**`dt-3-s1` was trained on other bytes**: mg efefefefefef (the table's: cdcdcdcdcdcd)"), "{}", notes[0]);
        assert!(
            notes[1].contains("The data of `dt-3-s2` is not recorded"),
            "{}",
            notes[1]
        );
        // A record read back keeps the hashes.
        let text = serde_json::to_string(&results).unwrap();
        let back: ExperimentResults = serde_json::from_str(&text).unwrap();
        assert_eq!(back, results);
        results.methods[0].seeds = vec![same];
        assert!(results.data_notes().is_empty());
    }
}
