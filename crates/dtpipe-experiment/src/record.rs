//! The committed `results/<name>/results.json` as a record of finished runs. The work directory
//! (collected data, datasets, checkpoints, reports) is large and not committed; a fresh checkout
//! has only the results. A run whose record is complete there is not trained or evaluated
//! again, and data only runs still to do need is collected again: a grid finished over several
//! machines keeps what each one finished, as long as its results were committed.
//!
//! A record stands for a run when its name matches (the name carries the hash of the run's
//! data, flags and seed; the name an earlier dtpipe gave it while the file's context lengths
//! were what they are now matches too, and the table is rewritten under the current one), the
//! experiment's curve and eval settings are the same, and it holds every curve point and final
//! evaluation the plan asks for. A code change that changes outcomes
//! under the same settings is not seen: `--ignore-recorded` runs everything again.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::Value;

use crate::plan::{Plan, RunPlan};
use crate::results::{ExperimentResults, RunCost, SeedResult, SourceResult, SweepResult};

/// What an earlier results file of the same experiment holds, when its settings still apply.
#[derive(Debug, Default)]
pub struct Recorded {
    results: Option<ExperimentResults>,
    /// The file read, for log lines.
    pub path: Option<PathBuf>,
    /// Why a file that exists is not used (settings changed).
    pub unused_because: Option<String>,
}

/// The curve and eval settings as the results file writes them; a record made under others
/// does not stand for this plan's runs.
pub fn settings_json(plan: &Plan) -> (Value, Value) {
    let e = &plan.experiment;
    let mut eval = serde_json::json!({
        "episodes": e.eval.episodes, "seed": e.eval.seed, "horizon": e.eval.horizon,
        "target_rtg": e.eval.target_rtg,
    });
    with_actions(&mut eval, plan);
    (
        serde_json::json!({
            "every": e.curve.every, "episodes": e.curve.episodes, "seed": e.curve.seed,
        }),
        eval,
    )
}

/// The sweep's settings as its record keeps them.
pub fn sweep_settings_json(plan: &Plan) -> Value {
    match &plan.experiment.sweep {
        Some(s) => {
            let mut settings = serde_json::json!({
                "targets": s.targets, "episodes": s.episodes,
                "horizon": plan.experiment.eval.horizon, "seed": plan.experiment.eval.seed,
            });
            with_actions(&mut settings, plan);
            settings
        }
        None => Value::Null,
    }
}

/// The action choice, as [`crate::spec::actions_key`] keeps it.
fn with_actions(settings: &mut Value, plan: &Plan) {
    if let Some(actions) = crate::spec::actions_key(plan.experiment.eval.actions) {
        settings["actions"] = serde_json::json!(actions);
    }
}

impl Recorded {
    /// No record (`--ignore-recorded`, or tests).
    pub fn none() -> Self {
        Self::default()
    }

    /// `<results dir>/results.json` if there is one. A file that does not parse is an error
    /// (it is committed work: it is not overwritten silently).
    pub fn load(plan: &Plan) -> Result<Self> {
        let path = plan.experiment.results_dir().join("results.json");
        if !path.exists() {
            return Ok(Self::none());
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let results: ExperimentResults = serde_json::from_str(&text).with_context(|| {
            format!(
                "{} is not a results file this dtpipe reads; move it away, or pass \
                 --ignore-recorded to run every stage again and replace it",
                path.display()
            )
        })?;
        let (curve, eval) = settings_json(plan);
        let unused_because = if results.name != plan.experiment.name {
            Some(format!("it is experiment `{}`'s", results.name))
        } else if results.curve != curve || results.eval != eval {
            Some("its curve or eval settings differ from the file's".to_string())
        } else {
            None
        };
        Ok(Self {
            results: unused_because.is_none().then_some(results),
            path: Some(path),
            unused_because,
        })
    }

    /// The run's record, when it holds everything the plan asks of the run.
    pub fn run(&self, plan: &Plan, run: &RunPlan) -> Option<(&SeedResult, RunCost)> {
        let (seed, cost) = self.seed_of(run)?;
        let curve: Vec<u64> = seed.curve.iter().map(|p| p.step).collect();
        let finished = crate::results::finished(plan, seed)
            && seed.steps == run.steps
            && curve == plan.curve_steps(run);
        finished.then_some((seed, cost))
    }

    /// The record of `run` (under its name or its legacy one), its wall times and machines.
    fn seed_of(&self, run: &RunPlan) -> Option<(&SeedResult, RunCost)> {
        let results = self.results.as_ref()?;
        let seed = results
            .methods
            .iter()
            .flat_map(|m| &m.seeds)
            .find(|s| s.run == run.name || s.run == run.legacy_name)?;
        let wall = results.wall_s.get(&seed.run).copied().unwrap_or([0.0; 2]);
        // A record from before machines were recorded: its wall times name none.
        let machines = crate::machine::of_timing(results.machines.get(&seed.run), wall != [0.0; 2]);
        Some((seed, RunCost { wall, machines }))
    }

    /// A run an earlier sitting left unfinished, when its record holds curve points (the
    /// first of the run's own, same length of schedule): the table keeps them until the work
    /// directory's run has as many. The run itself is not continued from them.
    pub fn unfinished(&self, plan: &Plan, run: &RunPlan) -> Option<(&SeedResult, RunCost)> {
        let (seed, cost) = self.seed_of(run)?;
        let steps = plan.curve_steps(run);
        let first_points = seed.curve.len() <= steps.len()
            && seed.curve.iter().zip(&steps).all(|(p, s)| p.step == *s);
        (!seed.curve.is_empty() && first_points && seed.steps == run.steps).then_some((seed, cost))
    }

    /// A source's counts, when recorded for the same collect line (or given file).
    pub fn source(&self, tag: &str, file: &str) -> Option<&SourceResult> {
        self.results
            .as_ref()?
            .sources
            .iter()
            .find(|s| s.tag == tag && s.file == file)
    }

    /// The sweep's record, when it is of this run and step under the same sweep settings.
    pub fn sweep(&self, plan: &Plan, run: &RunPlan, step: u64) -> Option<&SweepResult> {
        self.results
            .as_ref()?
            .sweep
            .as_ref()
            .filter(|s| (s.run == run.name || s.run == run.legacy_name) && s.step == step)
            .filter(|s| s.settings == sweep_settings_json(plan))
    }

    /// Where the record came from, for log lines.
    pub fn describe(&self) -> String {
        self.path
            .as_deref()
            .map(Path::display)
            .map(|p| p.to_string())
            .unwrap_or_else(|| "no record".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::results::{CurvePoint, Evaluated, Rate, gather};
    use crate::runner::Timings;
    use crate::spec::Experiment;

    fn plan(dir: &Path, eval_episodes: usize) -> Plan {
        plan_with(dir, eval_episodes, "")
    }

    /// [`plan`] with `extra` TOML at its end.
    fn plan_with(dir: &Path, eval_episodes: usize, extra: &str) -> Plan {
        let text = format!(
            r#"
name = "t"
work = "{work}"
results = "{results}"
[[data]]
tag = "ph"
collect = {{ task = "lift", tier = "ph", episodes = 4 }}
[train]
preset = "tiny"
steps = 40
[[method]]
name = "BC"
method = "bc"
[[method]]
name = "DT-3"
context = 3
[curve]
every = 20
episodes = 2
seed = 1
[eval]
episodes = {eval_episodes}
seed = 2
{extra}
"#,
            work = dir.join("work").display(),
            results = dir.join("results").display(),
        );
        let e: Experiment = toml::from_str(&text).unwrap();
        e.validate().unwrap();
        Plan::new(e).unwrap()
    }

    /// The table of `plan` with its first run finished (as a results file records it).
    fn with_first_run_finished(plan: &Plan) -> ExperimentResults {
        let mut r = gather(plan, &Timings::default(), &Recorded::none()).unwrap();
        finish(plan, &mut r, 0);
        r
    }

    /// Marks the `i`-th row's first run of `r` finished, as a results file records it.
    fn finish(plan: &Plan, r: &mut ExperimentResults, i: usize) {
        let seed = &mut r.methods[i].seeds[0];
        seed.trained = true;
        seed.curve = plan
            .curve_steps(&plan.runs[0])
            .into_iter()
            .map(|step| CurvePoint {
                step,
                success: Rate::new(1, 2),
                val_loss: None,
            })
            .collect();
        seed.finals = ["best rollout", "last", "best validation"]
            .map(|checkpoint| Evaluated {
                checkpoint: checkpoint.into(),
                step: 40,
                success: Rate::new(2, 3),
                mean_return: 1.0,
            })
            .into();
    }

    fn save(plan: &Plan, results: &ExperimentResults) {
        let dir = plan.experiment.results_dir();
        std::fs::create_dir_all(&dir).unwrap();
        let text = serde_json::to_string(results).unwrap();
        std::fs::write(dir.join("results.json"), text).unwrap();
    }

    #[test]
    fn a_finished_run_is_recorded_and_the_table_reads_it_back() {
        let tmp = tempfile::tempdir().unwrap();
        let p = plan(tmp.path(), 3);
        assert!(Recorded::load(&p).unwrap().path.is_none());
        let finished = with_first_run_finished(&p);
        save(&p, &finished);
        let recorded = Recorded::load(&p).unwrap();
        assert!(recorded.unused_because.is_none());
        assert!(recorded.run(&p, &p.runs[0]).is_some());
        assert!(recorded.run(&p, &p.runs[1]).is_none(), "not finished");
        // With an empty work directory, the table is the record's.
        let table = gather(&p, &Timings::default(), &recorded).unwrap();
        assert_eq!(table.methods[0].seeds[0], finished.methods[0].seeds[0]);
        assert_eq!(table.methods[0].selected, Some(Rate::new(2, 3)));
        assert!(!table.complete);
    }

    /// `--only` runs the sweep only once the table is whole and only if it names the swept
    /// row; the runner and the dry run read the same [`sweep_stage`].
    #[test]
    fn only_skips_a_sweep_of_a_row_it_does_not_name() {
        use crate::results::{SweepStage, estimate, sweep_stage};
        let tmp = tempfile::tempdir().unwrap();
        let p = plan_with(
            tmp.path(),
            3,
            "[sweep]\ntargets = \"0:500:2\"\nepisodes = 1\n",
        );
        let names = |n: &[&str]| crate::runner::Selection::methods(n);
        // Tables as a fresh checkout reads them back from a results file.
        let read_back = |r: &ExperimentResults| {
            save(&p, r);
            gather(&p, &Timings::default(), &Recorded::load(&p).unwrap()).unwrap()
        };
        let bc_only = with_first_run_finished(&p);
        assert!(matches!(
            sweep_stage(&p, &read_back(&bc_only), &names(&[])),
            SweepStage::Waits
        ));
        let mut written = bc_only.clone();
        finish(&p, &mut written, 1);
        let whole = read_back(&written);
        let dt = &p.runs[1];
        assert!(dt.is_dt && !p.runs[0].is_dt);
        assert!(
            matches!(sweep_stage(&p, &whole, &names(&[])), SweepStage::Due(r, 40) if r.name == dt.name)
        );
        assert!(matches!(
            sweep_stage(&p, &whole, &names(&["DT-3"])),
            SweepStage::Due(r, 40) if r.name == dt.name
        ));
        assert!(matches!(
            sweep_stage(&p, &whole, &names(&["BC"])),
            SweepStage::NotNamed(r) if r.name == dt.name
        ));
        // The dry run of a fresh checkout holding that record says the same.
        save(&p, &written);
        let recorded = Recorded::load(&p).unwrap();
        let plan_of = |only: &[&str]| {
            estimate(&p, &Timings::default(), &recorded, &names(only))
                .unwrap()
                .join("\n")
        };
        let all = plan_of(&[]);
        assert!(
            all.contains("sweep 2 targets × 1 episodes") && !all.contains("skipped"),
            "{all}"
        );
        let bc = plan_of(&["BC"]);
        assert!(
            bc.contains("skipped       sweep of DT-3 seed 0 (not named by --only)")
                && !bc.contains("sweep 2 targets"),
            "{bc}"
        );
        assert!(plan_of(&["DT-3"]).contains("sweep 2 targets"));
        // A partial table: an `--only` sitting waits for the rest, a whole sitting sweeps after.
        save(&p, &bc_only);
        let recorded = Recorded::load(&p).unwrap();
        let waits = estimate(&p, &Timings::default(), &recorded, &names(&["BC"]))
            .unwrap()
            .join("\n");
        assert!(
            waits.contains("skipped       sweep (runs not named"),
            "{waits}"
        );
        let all = estimate(&p, &Timings::default(), &recorded, &names(&[]))
            .unwrap()
            .join("\n");
        assert!(
            all.contains("sweep 2 targets") && !all.contains("skipped"),
            "{all}"
        );
    }

    #[test]
    fn a_record_missing_a_curve_point_or_a_final_does_not_stand_for_its_run() {
        let tmp = tempfile::tempdir().unwrap();
        let p = plan(tmp.path(), 3);
        let mut partial = with_first_run_finished(&p);
        partial.methods[0].seeds[0].curve.pop();
        save(&p, &partial);
        assert!(Recorded::load(&p).unwrap().run(&p, &p.runs[0]).is_none());
        let mut partial = with_first_run_finished(&p);
        partial.methods[0].seeds[0].finals.remove(1);
        save(&p, &partial);
        assert!(Recorded::load(&p).unwrap().run(&p, &p.runs[0]).is_none());
    }

    /// A fresh checkout keeps the curve so far of a run that an earlier sitting did not finish,
    /// until the run here has as many points of its own.
    #[test]
    fn an_unfinished_run_keeps_its_recorded_curve_points() {
        let tmp = tempfile::tempdir().unwrap();
        let p = plan(tmp.path(), 3);
        let mut r = with_first_run_finished(&p);
        let seed = &mut r.methods[0].seeds[0];
        seed.trained = false;
        seed.trained_to = Some(20);
        seed.finals.clear();
        seed.curve.truncate(1);
        let recorded_curve = seed.curve.clone();
        save(&p, &r);
        let recorded = Recorded::load(&p).unwrap();
        assert!(recorded.run(&p, &p.runs[0]).is_none(), "not finished");
        assert!(recorded.unfinished(&p, &p.runs[0]).is_some());
        let table = gather(&p, &Timings::default(), &recorded).unwrap();
        let seed = &table.methods[0].seeds[0];
        assert_eq!(seed.curve, recorded_curve);
        assert!(!seed.trained && seed.finals.is_empty());
        assert_eq!(seed.trained_to, Some(20));
        assert!(seed.earlier_sitting, "marked as an earlier sitting's run");
        let md = table.markdown(&p, "dtpipe experiment x.toml");
        assert!(
            md.contains("to step 20 of "),
            "the runs table says how far it got"
        );
        assert!(
            md.contains("in an earlier sitting"),
            "and that it was another sitting's run"
        );
        assert!(!table.complete);
        // Points that are not the run's first ones (another curve) are not taken.
        let mut other = r.clone();
        other.methods[0].seeds[0].curve[0].step = 7;
        save(&p, &other);
        assert!(
            Recorded::load(&p)
                .unwrap()
                .unfinished(&p, &p.runs[0])
                .is_none()
        );
    }

    #[test]
    fn a_record_made_under_other_eval_settings_is_not_used() {
        let tmp = tempfile::tempdir().unwrap();
        save(
            &plan(tmp.path(), 3),
            &with_first_run_finished(&plan(tmp.path(), 3)),
        );
        let p = plan(tmp.path(), 200);
        let recorded = Recorded::load(&p).unwrap();
        assert!(recorded.unused_because.is_some());
        assert!(recorded.run(&p, &p.runs[0]).is_none());
    }

    #[test]
    fn only_a_finished_training_has_a_train_wall_in_the_table() {
        let tmp = tempfile::tempdir().unwrap();
        let p = plan(tmp.path(), 3);
        let mut r = with_first_run_finished(&p);
        r.wall_s.insert(p.runs[0].name.clone(), [600.0, 60.0]);
        // The second run was interrupted after 21 minutes of training.
        r.wall_s.insert(p.runs[1].name.clone(), [1260.0, 0.0]);
        let md = r.markdown(&p, "dtpipe experiment t.toml");
        let row = |name: &str| {
            md.lines()
                .find(|l| l.starts_with(&format!("| {name} |")))
                .unwrap()
                .to_string()
        };
        assert!(row("BC").ends_with("| 10 min |"), "{}", row("BC"));
        assert!(row("DT-3").ends_with("| – |"), "{}", row("DT-3"));
    }

    #[test]
    fn the_curve_table_gives_each_point_its_count_and_interval() {
        let tmp = tempfile::tempdir().unwrap();
        let p = plan(tmp.path(), 3);
        let mut r = with_first_run_finished(&p);
        r.methods[0].seeds[0].curve[0].success = Rate::new(41, 150);
        r.methods[0].seeds[0].curve[0].val_loss = Some(-0.4622);
        let md = r.markdown(&p, "dtpipe experiment t.toml");
        let curves = md.split("## Learning curves").nth(1).unwrap();
        let row = |step: u64| {
            curves
                .lines()
                .find(|l| l.starts_with(&format!("| {step} |")))
                .unwrap()
                .to_string()
        };
        assert_eq!(
            row(20),
            "| 20 | 41/150 · 27.3% [20.8, 35.0], val -0.462 | |"
        );
        assert_eq!(row(40), "| 40 | 1/2 · 50.0% [9.5, 90.5] | |");

        // A second seed: the pooled point, then each seed's successes in seed order.
        let mut second = r.methods[0].seeds[0].clone();
        second.seed = 1;
        second.curve[0].success = Rate::new(7, 150);
        r.methods[0].seeds.push(second);
        let md = r.markdown(&p, "dtpipe experiment t.toml");
        let curves = md.split("## Learning curves").nth(1).unwrap();
        let row20 = curves.lines().find(|l| l.starts_with("| 20 |")).unwrap();
        assert_eq!(
            row20,
            "| 20 | 48/300 · 16.0% [12.3, 20.6]; per seed 41 / 7, val -0.462 | |"
        );
    }

    /// What a document may quote (`ExperimentResults::rates`) covers the pooled curve points the
    /// curve table shows, not only each seed's.
    #[test]
    fn the_quotable_rates_include_the_curve_tables_pooled_points() {
        let tmp = tempfile::tempdir().unwrap();
        let p = plan(tmp.path(), 3);
        let mut r = with_first_run_finished(&p);
        let mut second = r.methods[0].seeds[0].clone();
        second.seed = 1;
        second.curve[0].success = Rate::new(2, 2);
        r.methods[0].seeds.push(second);
        let pooled = Rate::new(3, 4);
        let md = r.markdown(&p, "dtpipe experiment t.toml");
        assert!(md.contains(&pooled.text()), "{md}");
        assert!(r.rates().contains(&pooled));
    }

    #[test]
    fn the_runs_table_names_each_runs_machines_and_lists_them() {
        let tmp = tempfile::tempdir().unwrap();
        let p = plan(tmp.path(), 3);
        let mut r = with_first_run_finished(&p);
        let (zen5, zen4) = (
            "AMD EPYC (family 26), 2 CPUs",
            "AMD EPYC (family 25), 2 CPUs",
        );
        let set = |ms: &[&str]| ms.iter().map(|m| m.to_string()).collect();
        r.machines.insert(p.runs[0].name.clone(), set(&[zen5]));
        // Trained across two sittings, the first one's seconds from before machines were kept.
        r.machines.insert(
            p.runs[1].name.clone(),
            set(&[zen4, crate::machine::NOT_RECORDED]),
        );
        let md = r.markdown(&p, "dtpipe experiment t.toml");
        let run_row = |run: &str| {
            md.lines()
                .find(|l| l.starts_with('|') && l.contains(&format!("`{run}`")))
                .unwrap()
                .to_string()
        };
        assert!(run_row(&p.runs[0].name).ends_with("| M2 |"), "{md}");
        assert!(
            run_row(&p.runs[1].name).ends_with("| M1, not recorded |"),
            "{md}"
        );
        assert!(
            md.contains(&format!("- M1: {zen4}\n- M2: {zen5}\n")),
            "{md}"
        );
        // Runs without a record of either say so.
        let mut bare = with_first_run_finished(&p);
        bare.machines.clear();
        let md = bare.markdown(&p, "dtpipe experiment t.toml");
        assert!(!md.contains("Machines the wall times"), "{md}");
    }

    /// Under the `dones` signal every demo gets a bonus, so the data table's "successful"
    /// column would read as if every MG rollout had succeeded; the table says what it counts.
    #[test]
    fn the_data_table_says_what_successful_counts_under_dones() {
        let tmp = tempfile::tempdir().unwrap();
        let base = plan(tmp.path(), 3);
        let md_of = |p: &Plan| {
            gather(p, &Timings::default(), &Recorded::none())
                .unwrap()
                .markdown(p, "dtpipe experiment t.toml")
        };
        assert!(!md_of(&base).contains("under `dones`"));
        let mut e = base.experiment.clone();
        e.preprocess
            .insert("success-signal".into(), toml::Value::String("dones".into()));
        let md = md_of(&Plan::new(e).unwrap());
        assert!(md.contains("under `dones` that is every demo"), "{md}");
    }

    /// The schedule column says how the learning rate moves, which sources are oversampled and
    /// whether the policy is a weight average, so rows that differ only there do not read alike.
    #[test]
    fn the_schedule_column_names_the_decay_the_oversampling_and_the_average() {
        let tmp = tempfile::tempdir().unwrap();
        let base = plan(tmp.path(), 3);
        let mut e = base.experiment.clone();
        let mut cosine = e.method[1].clone();
        cosine.name = "DT-3, cosine".into();
        cosine
            .train
            .insert("schedule".into(), toml::Value::String("cosine".into()));
        cosine
            .train
            .insert("oversample".into(), toml::Value::String("ph=4".into()));
        e.method.push(cosine);
        let mut averaged = e.method[1].clone();
        averaged.name = "DT-3, EMA".into();
        averaged
            .train
            .insert("ema-decay".into(), toml::Value::Float(0.999));
        e.method.push(averaged);
        let p = Plan::new(e).unwrap();
        let md = gather(&p, &Timings::default(), &Recorded::none())
            .unwrap()
            .markdown(&p, "dtpipe experiment t.toml");
        let row = |name: &str| {
            md.lines()
                .find(|l| l.starts_with(&format!("| {name} |")))
                .unwrap()
                .to_string()
        };
        assert!(
            row("DT-3").contains("warmup 2000, constant, tiny |"),
            "{}",
            row("DT-3")
        );
        assert!(
            row("DT-3, cosine").contains("warmup 2000, cosine, tiny, oversample ph=4 |"),
            "{}",
            row("DT-3, cosine")
        );
        assert!(
            row("DT-3, EMA").contains("constant, tiny, weight average (EMA 0.999) |"),
            "{}",
            row("DT-3, EMA")
        );
    }

    #[test]
    fn a_results_file_that_does_not_parse_is_refused_with_its_path() {
        let tmp = tempfile::tempdir().unwrap();
        let p = plan(tmp.path(), 3);
        let dir = p.experiment.results_dir();
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("results.json"), "{ not json").unwrap();
        let e = format!("{:#}", Recorded::load(&p).unwrap_err());
        assert!(
            e.contains("results.json") && e.contains("--ignore-recorded"),
            "{e}"
        );
    }
}
