//! From an experiment file to its stages: where each output goes, keyed by a hash of what made
//! it, and the `dtpipe` command line that makes it. Nothing here runs anything.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use dtpipe_core::Method;
use dtpipe_runtime::ActionSelection;
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use crate::spec::{DataSource, Experiment, Flags, actions_key};

/// One `dtpipe` command line (the program itself is the caller's).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Invocation {
    pub args: Vec<String>,
}

impl Invocation {
    fn new(subcommand: &str) -> Self {
        Self {
            args: vec![subcommand.to_string()],
        }
    }

    pub(crate) fn flag(mut self, name: &str, value: impl ToString) -> Self {
        self.args.push(format!("--{name}"));
        self.args.push(value.to_string());
        self
    }

    fn path(self, name: &str, value: &Path) -> Self {
        self.flag(name, value.display())
    }

    fn switch(mut self, name: &str) -> Self {
        self.args.push(format!("--{name}"));
        self
    }

    /// `--key value` for every entry (`--key` alone for `true`, nothing for `false`).
    fn flags(mut self, flags: &Flags) -> Result<Self> {
        for (key, value) in flags {
            match value {
                toml::Value::Boolean(true) => self = self.switch(key),
                toml::Value::Boolean(false) => {}
                toml::Value::String(s) => self = self.flag(key, s),
                toml::Value::Integer(i) => self = self.flag(key, i),
                toml::Value::Float(f) => self = self.flag(key, f),
                toml::Value::Array(items) => {
                    let items: Vec<String> =
                        items.iter().map(scalar_text).collect::<Result<_>>()?;
                    self = self.flag(key, items.join(","));
                }
                other => bail!("`{key} = {other}`: a flag takes a string, number or boolean"),
            }
        }
        Ok(self)
    }

    /// The line as a user would type it.
    pub fn display(&self) -> String {
        let mut line = String::from("dtpipe");
        for a in &self.args {
            line.push(' ');
            if a.is_empty()
                || a.chars()
                    .any(|c| c.is_whitespace() || "'\"$\\;&|".contains(c))
            {
                line.push_str(&format!("'{}'", a.replace('\'', "'\\''")));
            } else {
                line.push_str(a);
            }
        }
        line
    }
}

fn scalar_text(v: &toml::Value) -> Result<String> {
    Ok(match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Integer(i) => i.to_string(),
        toml::Value::Float(f) => f.to_string(),
        other => bail!("`{other}`: a list item must be a string or a number"),
    })
}

/// The first 12 hex digits of the sha256 of `identity` (canonical: keys sorted by the types).
pub fn key_of(identity: &Value) -> String {
    let digest = Sha256::digest(identity.to_string().as_bytes());
    digest.iter().take(6).map(|b| format!("{b:02x}")).collect()
}

/// A run's key: its dataset's (a [`DatasetPlan::identity`]; an earlier dtpipe's runs, a
/// [`DatasetPlan::key`]), its training flags, seed and checkpoint interval.
pub(crate) fn run_key(dataset: &str, identity: &Value, seed: u64, keep_every: u64) -> String {
    key_of(&json!({
        "dataset": dataset,
        "train": identity,
        "seed": seed,
        "keep_every": keep_every,
    }))
}

/// The key in the name of the dataset directory a run's `config.json` names
/// (`<tags>-<key>`).
fn dataset_key_of(run_dir: &Path) -> Option<String> {
    let text = std::fs::read_to_string(run_dir.join(dtpipe_core::run::CONFIG_FILE)).ok()?;
    let config: Value = serde_json::from_str(&text).ok()?;
    let dir = Path::new(config["data"]["dir"].as_str()?);
    let name = dir.file_name()?.to_str()?;
    Some(name.rsplit_once('-')?.1.to_string())
}

/// `DT-20 (Gaussian)` → `dt-20-gaussian`.
fn slug(name: &str) -> String {
    let mut out = String::new();
    for c in name.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('-') && !out.is_empty() {
            out.push('-');
        }
    }
    out.trim_end_matches('-').to_string()
}

fn toml_to_json(flags: &Flags) -> Value {
    serde_json::to_value(flags).expect("TOML values are JSON values")
}

#[derive(Debug, Clone)]
pub struct SourcePlan {
    pub tag: String,
    pub file: PathBuf,
    pub key: String,
    /// `None` for a file the experiment was given.
    pub collect: Option<Invocation>,
}

#[derive(Debug, Clone)]
pub struct DatasetPlan {
    pub tags: Vec<String>,
    pub dir: PathBuf,
    /// Names the directory: the sources, the preprocess flags and the context lengths it holds.
    pub key: String,
    /// What any one context's windows are made of: the key without the context lengths. A
    /// run's key takes this one (its own K is among its flags), since `windows/k=K`, the steps,
    /// the split and the statistics do not depend on which other lengths were preprocessed
    /// beside it; so a row with a new K does not re-key the finished runs on the same data.
    pub identity: String,
    pub contexts: Vec<usize>,
    pub invocation: Invocation,
}

#[derive(Debug, Clone)]
pub struct RunPlan {
    /// The method's row name.
    pub method: String,
    pub seed: u64,
    /// `<work>/runs/<stem>`.
    pub dir: PathBuf,
    /// The run's name: its row, seed and key. Results and records know it by this.
    pub name: String,
    /// Names its directory, policies and reports: the name, except in the read-only view of a
    /// work directory that an earlier dtpipe left ([`Plan::with_legacy_names`]).
    pub stem: String,
    pub key: String,
    /// The training flags that make the key (`steps` left out under a constant schedule).
    pub identity: Value,
    /// The name dtpipe 0.1 gave this run while the file's context lengths are what they are
    /// now (its key covered the context lengths of every row on its data); records made under
    /// it still stand for the run.
    pub legacy_name: String,
    pub dataset: usize,
    /// What `dtpipe train` is told (the experiment's flags, the method's over them).
    pub flags: Flags,
    pub steps: u64,
    /// `dt` rows; the sweep picks among them.
    pub is_dt: bool,
    /// A fresh run's command line (resuming is `--out DIR --resume --steps N`).
    pub invocation: Invocation,
}

/// What one evaluation is: the starts, their number, the target(s).
#[derive(Debug, Clone, PartialEq)]
pub struct EvalSettings {
    pub episodes: usize,
    pub seed: u64,
    pub horizon: usize,
    pub target: Target,
    pub actions: ActionSelection,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Target {
    One(String),
    Sweep(String),
}

#[derive(Debug, Clone)]
pub struct Plan {
    pub experiment: Experiment,
    pub work: PathBuf,
    pub sources: Vec<SourcePlan>,
    pub datasets: Vec<DatasetPlan>,
    pub runs: Vec<RunPlan>,
}

/// The context length a run's flags give (`dtpipe train`'s defaults: dt, K = 20; the baselines
/// use 1).
pub fn context_of(flags: &Flags) -> Result<(bool, usize)> {
    let method = match flags.get("method") {
        None => "dt",
        Some(toml::Value::String(m)) => m.as_str(),
        Some(other) => bail!("method = {other}: expected a string"),
    };
    if method != "dt" {
        return Ok((false, 1));
    }
    let k = match flags.get("context") {
        None => dtpipe_core::config::DEFAULT_CONTEXT,
        Some(toml::Value::Integer(k)) if *k >= 1 => *k as usize,
        Some(other) => bail!("context = {other}: expected a positive integer"),
    };
    Ok((true, k))
}

/// `steps` as the run will be told it (`dtpipe train`'s default otherwise).
fn steps_of(flags: &Flags) -> Result<u64> {
    match flags.get("steps") {
        None => Ok(dtpipe_core::config::TrainConfig::default().steps),
        Some(toml::Value::Integer(s)) if *s >= 1 => Ok(*s as u64),
        Some(other) => bail!("steps = {other}: expected a positive integer"),
    }
}

impl Plan {
    pub fn new(experiment: Experiment) -> Result<Self> {
        let work = experiment.work_dir();
        let sources = experiment
            .data
            .iter()
            .map(|d| source_plan(d, &experiment.collect_dir(), experiment.workers))
            .collect::<Result<Vec<_>>>()?;

        // Every method and seed: the merged flags; the datasets they need, with the union of
        // their context lengths.
        let mut wanted: Vec<(Vec<String>, BTreeSet<usize>)> = Vec::new();
        let mut rows = Vec::new();
        for m in &experiment.method {
            let mut flags = experiment.train.clone();
            flags.extend(m.train.clone());
            let (is_dt, k) = context_of(&flags).with_context(|| format!("method `{}`", m.name))?;
            let steps = steps_of(&flags).with_context(|| format!("method `{}`", m.name))?;
            let tags: Vec<String> = match &m.data {
                Some(tags) => experiment
                    .data
                    .iter()
                    .filter(|d| tags.contains(&d.tag))
                    .map(|d| d.tag.clone())
                    .collect(),
                None => experiment.data.iter().map(|d| d.tag.clone()).collect(),
            };
            let at = match wanted.iter().position(|(t, _)| *t == tags) {
                Some(at) => at,
                None => {
                    wanted.push((tags, BTreeSet::new()));
                    wanted.len() - 1
                }
            };
            wanted[at].1.insert(k);
            rows.push((m, flags, is_dt, steps, at));
        }

        let datasets: Vec<DatasetPlan> = wanted
            .into_iter()
            .map(|(tags, contexts)| dataset_plan(&experiment, &work, &sources, tags, contexts))
            .collect::<Result<_>>()?;

        let mut runs = Vec::new();
        for (m, flags, is_dt, steps, at) in rows {
            for &seed in m.seeds.as_ref().unwrap_or(&experiment.seeds) {
                // A constant schedule does not depend on its length, so a longer `steps`
                // continues the same run (resumed bit for bit) instead of starting another.
                let cosine = flags.get("schedule").and_then(|v| v.as_str()) == Some("cosine");
                let mut identity = flags.clone();
                if !cosine {
                    identity.remove("steps");
                }
                let mut identity = toml_to_json(&identity);
                let method = flags.get("method").and_then(|v| v.as_str());
                let revision = method.and_then(Method::parse).map_or(0, Method::revision);
                if revision > 0 {
                    // A run of the method's earlier definition keeps its old key.
                    identity["method_revision"] = json!(revision);
                }
                let keep_every = experiment.curve.every;
                let key = run_key(&datasets[at].identity, &identity, seed, keep_every);
                let name = format!("{}-s{seed}-{key}", slug(&m.name));
                let legacy_name = format!(
                    "{}-s{seed}-{}",
                    slug(&m.name),
                    run_key(&datasets[at].key, &identity, seed, keep_every)
                );
                let dir = work.join("runs").join(&name);
                let invocation = Invocation::new("train")
                    .path("data", &datasets[at].dir)
                    .path("out", &dir)
                    .flags(&flags)
                    .with_context(|| format!("method `{}`", m.name))?
                    .flag("seed", seed)
                    .flag("keep-every", experiment.curve.every);
                runs.push(RunPlan {
                    method: m.name.clone(),
                    seed,
                    dir,
                    stem: name.clone(),
                    name,
                    key,
                    identity,
                    legacy_name,
                    dataset: at,
                    flags: flags.clone(),
                    steps,
                    is_dt,
                    invocation,
                });
            }
        }
        // Every method's first seed before any method's second: a grid finished over several
        // sittings has a whole table of one seed first.
        let rank = |r: &RunPlan| {
            let m = experiment
                .method
                .iter()
                .find(|m| m.name == r.method)
                .expect("planned");
            let seeds = m.seeds.as_ref().unwrap_or(&experiment.seeds);
            seeds.iter().position(|s| *s == r.seed).expect("planned")
        };
        runs.sort_by_key(rank);
        Ok(Self {
            experiment,
            work,
            sources,
            datasets,
            runs,
        })
    }

    /// Runs an earlier dtpipe left under another name, with where: nothing under the run's
    /// name, and `runs/<legacy name>`, or any `runs/<row>-s<seed>-<hash>` whose hash is this
    /// run's key on the dataset its `config.json` names (dtpipe 0.1 keyed a run by the dataset
    /// directory's key, which covered the context lengths of every row then in the file, so a
    /// row added since does not hide it). Renamed by the next `dtpipe experiment`.
    pub fn legacy_runs(&self) -> Vec<(&RunPlan, PathBuf)> {
        let runs_dir = self.work.join("runs");
        let planned: BTreeSet<&str> = self.runs.iter().map(|r| r.name.as_str()).collect();
        let others: Vec<(String, PathBuf)> = std::fs::read_dir(&runs_dir)
            .into_iter()
            .flatten()
            .filter_map(|e| e.ok())
            .filter_map(|e| Some((e.file_name().into_string().ok()?, e.path())))
            .filter(|(name, path)| !planned.contains(name.as_str()) && path.is_dir())
            .collect();
        let mut found = Vec::new();
        for run in &self.runs {
            if run.dir.exists() {
                continue;
            }
            let prefix = &run.name[..run.name.len() - run.key.len()];
            let hit = others.iter().find(|(name, path)| {
                let Some(hash) = name.strip_prefix(prefix) else {
                    return false;
                };
                *name == run.legacy_name
                    || dataset_key_of(path).is_some_and(|data| {
                        run_key(&data, &run.identity, run.seed, self.experiment.curve.every) == hash
                    })
            });
            if let Some((_, path)) = hit {
                found.push((run, path.clone()));
            }
        }
        found
    }

    /// The plan as an earlier dtpipe left the work directory: the runs [`Plan::legacy_runs`]
    /// finds keep their names but point at where they are, for what reads the work directory
    /// without changing it (`--dry-run`, `--report-only`).
    pub fn with_legacy_names(&self) -> Plan {
        let moved: Vec<(String, PathBuf)> = self
            .legacy_runs()
            .into_iter()
            .map(|(r, p)| (r.name.clone(), p))
            .collect();
        let mut view = self.clone();
        for (name, path) in moved {
            let run = view
                .runs
                .iter_mut()
                .find(|r| r.name == name)
                .expect("planned");
            run.stem = path
                .file_name()
                .and_then(|f| f.to_str())
                .expect("a UTF-8 directory name")
                .to_string();
            run.dir = path;
        }
        view
    }

    /// The steps whose kept checkpoints the curve evaluates.
    pub fn curve_steps(&self, run: &RunPlan) -> Vec<u64> {
        let every = self.experiment.curve.every;
        (1..=run.steps / every).map(|i| i * every).collect()
    }

    pub fn curve_settings(&self) -> EvalSettings {
        let (c, e) = (&self.experiment.curve, &self.experiment.eval);
        EvalSettings {
            episodes: c.episodes,
            seed: c.seed,
            horizon: e.horizon,
            target: Target::One(e.target_rtg.clone()),
            actions: e.actions,
        }
    }

    pub fn final_settings(&self) -> EvalSettings {
        let e = &self.experiment.eval;
        EvalSettings {
            episodes: e.episodes,
            seed: e.seed,
            horizon: e.horizon,
            target: Target::One(e.target_rtg.clone()),
            actions: e.actions,
        }
    }

    pub fn sweep_settings(&self) -> Option<EvalSettings> {
        let (s, e) = (self.experiment.sweep.as_ref()?, &self.experiment.eval);
        Some(EvalSettings {
            episodes: s.episodes,
            seed: e.seed,
            horizon: e.horizon,
            target: Target::Sweep(s.targets.clone()),
            actions: e.actions,
        })
    }

    /// The ONNX policy of `run`'s checkpoint at `step`.
    pub fn policy_path(&self, run: &RunPlan, step: u64) -> PathBuf {
        self.work
            .join("policies")
            .join(format!("{}-step{step}.onnx", run.stem))
    }

    /// `checkpoint` is how export-onnx names it (`step-N`, `best`, `last`).
    pub fn export(&self, run: &RunPlan, step: u64, checkpoint: &str) -> Invocation {
        Invocation::new("export-onnx")
            .path("run", &run.dir)
            .flag("checkpoint", checkpoint)
            .path("output", &self.policy_path(run, step))
    }

    /// The report of evaluating `run` at `step` with `settings`.
    pub fn report_path(&self, run: &RunPlan, step: u64, settings: &EvalSettings) -> PathBuf {
        let target = match &settings.target {
            Target::One(t) => json!({"target": t}),
            Target::Sweep(s) => json!({"sweep": s}),
        };
        let mut key = json!({
            "episodes": settings.episodes,
            "seed": settings.seed,
            "horizon": settings.horizon,
            "target": target,
        });
        if let Some(actions) = actions_key(settings.actions) {
            key["actions"] = json!(actions);
        }
        let key = key_of(&key);
        let kind = match settings.target {
            Target::One(_) => "eval",
            Target::Sweep(_) => "sweep",
        };
        self.work
            .join("evals")
            .join(format!("{}-step{step}-{kind}-{key}.json", run.stem))
    }

    pub fn eval(&self, run: &RunPlan, step: u64, settings: &EvalSettings) -> Invocation {
        let inv = Invocation::new("eval")
            .path("policy", &self.policy_path(run, step))
            .flag("episodes", settings.episodes)
            .flag("seed", settings.seed)
            .flag("horizon", settings.horizon)
            .flag("workers", self.experiment.workers);
        let inv = match &settings.target {
            Target::One(t) => inv.flag("target-rtg", t),
            Target::Sweep(s) => inv.flag("sweep-rtg", s),
        };
        let inv = match settings.actions {
            ActionSelection::Sample => inv,
            other => inv.flag("select", other),
        };
        inv.path("report", &self.report_path(run, step, settings))
    }
}

fn source_plan(d: &DataSource, collect_dir: &Path, workers: usize) -> Result<SourcePlan> {
    if let Some(path) = &d.path {
        // A given file is keyed by where it is, its size and its modification time: cheap, and
        // a replaced file makes a new dataset.
        let meta = std::fs::metadata(path)
            .with_context(|| format!("data `{}`: cannot read {}", d.tag, path.display()))?;
        let modified = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_nanos() as u64);
        let key = key_of(&json!({
            "path": path.display().to_string(),
            "len": meta.len(),
            "modified": modified,
        }));
        return Ok(SourcePlan {
            tag: d.tag.clone(),
            file: path.clone(),
            key,
            collect: None,
        });
    }
    let c = d.collect.as_ref().expect("validated: collect or path");
    let key = key_of(&serde_json::to_value(c).expect("a plain struct"));
    let file = collect_dir.join(format!("{}-{}-{}-{key}.hdf5", d.tag, c.task, c.tier));
    let mut inv = Invocation::new("collect")
        .flag("task", &c.task)
        .flag("tier", &c.tier);
    if let Some(n) = c.episodes {
        inv = inv.flag("episodes", n);
    }
    if let Some(h) = c.horizon {
        inv = inv.flag("horizon", h);
    }
    let inv = inv
        .flag("seed", c.seed)
        .flag("workers", workers)
        .path("output", &file);
    Ok(SourcePlan {
        tag: d.tag.clone(),
        file,
        key,
        collect: Some(inv),
    })
}

fn dataset_plan(
    experiment: &Experiment,
    work: &Path,
    sources: &[SourcePlan],
    tags: Vec<String>,
    contexts: BTreeSet<usize>,
) -> Result<DatasetPlan> {
    let used: Vec<&SourcePlan> = sources.iter().filter(|s| tags.contains(&s.tag)).collect();
    let contexts: Vec<usize> = contexts.into_iter().collect();
    let sources_json: Vec<Value> = used.iter().map(|s| json!([s.tag, s.key])).collect();
    let key = key_of(&json!({
        "sources": sources_json,
        "preprocess": toml_to_json(&experiment.preprocess),
        "contexts": contexts,
    }));
    let identity = key_of(&json!({
        "sources": sources_json,
        "preprocess": toml_to_json(&experiment.preprocess),
    }));
    let dir = work.join("data").join(format!("{}-{key}", tags.join("-")));
    let mut inv = Invocation::new("preprocess");
    for s in &used {
        inv = inv.flag("input", format!("{}={}", s.tag, s.file.display()));
    }
    let context: Vec<String> = contexts.iter().map(|k| k.to_string()).collect();
    let inv = inv
        .path("output", &dir)
        .flag("context", context.join(","))
        .flags(&experiment.preprocess)?;
    Ok(DatasetPlan {
        tags,
        dir,
        key,
        identity,
        contexts,
        invocation: inv,
    })
}

/// The small experiment the unit tests plan: ph and mg sources, BC, DT-3 with seeds 0 and 1,
/// BC on ph alone, work directory `w` (tests that touch it set their own).
#[cfg(test)]
pub(crate) fn test_experiment(extra: &str) -> Experiment {
    let text = format!(
        r#"
name = "t"
work = "w"
[[data]]
tag = "ph"
collect = {{ task = "lift", tier = "ph", episodes = 4 }}
[[data]]
tag = "mg"
collect = {{ task = "lift", tier = "mg", episodes = 4, horizon = 20 }}
[train]
preset = "tiny"
steps = 40
[[method]]
name = "BC"
method = "bc"
[[method]]
name = "DT-3"
context = 3
seeds = [0, 1]
[[method]]
name = "BC (PH)"
method = "bc"
data = ["ph"]
[curve]
every = 20
episodes = 2
seed = 1
[eval]
episodes = 3
seed = 2
{extra}
"#
    );
    let e: Experiment = toml::from_str(&text).unwrap();
    e.validate().unwrap();
    e
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datasets_are_shared_and_hold_every_context_their_runs_need() {
        let plan = Plan::new(test_experiment("")).unwrap();
        assert_eq!(plan.datasets.len(), 2);
        assert_eq!(plan.datasets[0].tags, ["ph", "mg"]);
        assert_eq!(plan.datasets[0].contexts, [1, 3]);
        assert_eq!(plan.datasets[1].contexts, [1]);
        assert_eq!(plan.runs.len(), 4);
        // Every method's first seed first.
        let order: Vec<(&str, u64)> = plan
            .runs
            .iter()
            .map(|r| (r.method.as_str(), r.seed))
            .collect();
        assert_eq!(order, [("BC", 0), ("DT-3", 0), ("BC (PH)", 0), ("DT-3", 1)]);
        assert_eq!(plan.runs[2].dataset, 1);
        let line = plan.runs[1].invocation.display();
        assert!(
            line.starts_with("dtpipe train --data w/data/ph-mg-")
                && line.contains("--context 3 --preset tiny --steps 40 --seed 0 --keep-every 20"),
            "{line}"
        );
        assert_eq!(plan.curve_steps(&plan.runs[0]), [20, 40]);
        let collect = plan.sources[1].collect.as_ref().unwrap().display();
        assert!(
            collect.contains("--tier mg --episodes 4 --horizon 20 --seed 0 --workers 2"),
            "{collect}"
        );
    }

    #[test]
    fn keys_follow_what_changes_the_output() {
        let base = Plan::new(test_experiment("")).unwrap();
        // Same file again: same keys.
        let again = Plan::new(test_experiment("")).unwrap();
        assert_eq!(base.runs[1].key, again.runs[1].key);
        assert_ne!(base.runs[1].key, base.runs[3].key, "seeds differ");
        // A longer constant schedule continues the same run.
        let mut e = test_experiment("");
        e.train.insert("steps".into(), toml::Value::Integer(80));
        let longer = Plan::new(e).unwrap();
        assert_eq!(longer.runs[1].key, base.runs[1].key);
        assert_eq!(longer.runs[1].steps, 80);
        // Anything else makes another run, and another dataset changes every run on it.
        let mut e = test_experiment("");
        e.train.insert("lr".into(), toml::Value::Float(1e-3));
        assert_ne!(Plan::new(e).unwrap().runs[1].key, base.runs[1].key);
        let mut e = test_experiment("");
        e.preprocess
            .insert("valid-fraction".into(), toml::Value::Float(0.2));
        let other = Plan::new(e).unwrap();
        assert_ne!(other.datasets[0].key, base.datasets[0].key);
        assert_ne!(other.runs[0].key, base.runs[0].key);
        // The final evaluation and the curve's are different reports.
        let run = &base.runs[0];
        assert_ne!(
            base.report_path(run, 20, &base.curve_settings()),
            base.report_path(run, 20, &base.final_settings())
        );
    }

    /// A method whose definition changed (rcbc, revision 1) gets runs of other keys than its
    /// earlier runs had; every other method's keys stay as they were.
    #[test]
    fn a_revised_method_changes_its_runs_keys_only() {
        let base = Plan::new(test_experiment("")).unwrap();
        assert!(
            base.runs
                .iter()
                .all(|r| r.identity.get("method_revision").is_none())
        );
        let mut e = test_experiment("");
        let row: crate::spec::MethodSpec =
            toml::from_str("name = \"RCBC\"\nmethod = \"rcbc\"").unwrap();
        e.method.push(row);
        let grown = Plan::new(e).unwrap();
        let rcbc = grown.runs.iter().find(|r| r.method == "RCBC").unwrap();
        assert_eq!(rcbc.identity["method_revision"], 1);
        let mut unrevised = rcbc.identity.clone();
        unrevised.as_object_mut().unwrap().remove("method_revision");
        let dataset = &grown.datasets[rcbc.dataset].identity;
        let old_key = run_key(dataset, &unrevised, rcbc.seed, grown.experiment.curve.every);
        assert_ne!(rcbc.key, old_key);
        assert_eq!(grown.runs[0].key, base.runs[0].key);
    }

    #[test]
    fn a_row_with_a_new_context_length_keeps_the_other_runs() {
        let base = Plan::new(test_experiment("")).unwrap();
        let mut e = test_experiment("");
        let row: crate::spec::MethodSpec =
            toml::from_str("name = \"DT-10\"\ncontext = 10").unwrap();
        e.method.push(row);
        let grown = Plan::new(e).unwrap();
        // The shared dataset now also holds K = 10: another directory, the same runs.
        assert_eq!(grown.datasets[0].contexts, [1, 3, 10]);
        assert_ne!(grown.datasets[0].dir, base.datasets[0].dir);
        assert_eq!(grown.datasets[0].identity, base.datasets[0].identity);
        for run in &base.runs {
            let same = grown
                .runs
                .iter()
                .find(|r| r.method == run.method && r.seed == run.seed)
                .unwrap();
            assert_eq!(same.name, run.name, "{}", run.method);
            // The legacy names followed the context lengths, which is why they were dropped.
            if run.dataset == 0 {
                assert_ne!(same.legacy_name, run.legacy_name, "{}", run.method);
            }
        }
        // Another preprocess flag is other data, for every run on it.
        let mut e = test_experiment("");
        e.preprocess
            .insert("valid-fraction".into(), toml::Value::Float(0.2));
        assert_ne!(
            Plan::new(e).unwrap().datasets[0].identity,
            base.datasets[0].identity
        );
    }

    /// A rule other than sampling reaches every rollout's command line (`--select RULE`) and
    /// keys its reports apart; sampling (the default) keeps the keys reports had before the
    /// choice existed.
    #[test]
    fn action_rules_are_passed_on_and_keyed_apart() {
        let sample = Plan::new(test_experiment("")).unwrap();
        let run = &sample.runs[1];
        let mut paths = vec![sample.report_path(run, 20, &sample.final_settings())];
        for (actions, name) in [
            (ActionSelection::Mode, "mode"),
            (ActionSelection::ComponentMean, "component-mean"),
        ] {
            let mut e = test_experiment("");
            e.eval.actions = actions;
            let other = Plan::new(e).unwrap();
            assert_eq!(other.runs[1].name, run.name, "the same trained run");
            for (s, o) in [
                (sample.curve_settings(), other.curve_settings()),
                (sample.final_settings(), other.final_settings()),
            ] {
                let (si, oi) = (sample.eval(run, 20, &s), other.eval(run, 20, &o));
                assert!(!si.args.iter().any(|a| a == "--select"), "{:?}", si.args);
                let at = oi
                    .args
                    .iter()
                    .position(|a| a == "--select")
                    .expect("--select");
                assert_eq!(oi.args[at + 1], name, "{:?}", oi.args);
            }
            paths.push(other.report_path(run, 20, &other.final_settings()));
        }
        paths.sort();
        paths.dedup();
        assert_eq!(paths.len(), 3, "each rule keys its own reports: {paths:?}");
        // The sample key is the one written before `actions` existed.
        let settings = sample.final_settings();
        let legacy = key_of(&json!({
            "episodes": settings.episodes,
            "seed": settings.seed,
            "horizon": settings.horizon,
            "target": {"target": "p95"},
        }));
        assert!(
            sample
                .report_path(run, 20, &settings)
                .to_string_lossy()
                .ends_with(&format!("-eval-{legacy}.json"))
        );
        // And the mode's is the one its reports had when mode was the only other rule.
        let mode_key = key_of(&json!({
            "episodes": settings.episodes,
            "seed": settings.seed,
            "horizon": settings.horizon,
            "target": {"target": "p95"},
            "actions": "mode",
        }));
        assert!(
            paths.iter().any(|p| p
                .to_string_lossy()
                .ends_with(&format!("-eval-{mode_key}.json"))),
            "{paths:?}"
        );
    }

    /// The shipped experiments' committed records were made under the legacy names: each
    /// recorded run is a planned run's legacy name, so a fresh checkout still finds them.
    #[test]
    fn committed_records_are_found_under_their_legacy_names() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let mut checked = 0;
        for entry in std::fs::read_dir(root.join("pipelines")).unwrap() {
            let path = entry.unwrap().path();
            let Ok(e) = Experiment::load(&path) else {
                continue; // a `dtpipe train --config` file
            };
            let record = root.join("results").join(&e.name).join("results.json");
            let Ok(text) = std::fs::read_to_string(&record) else {
                continue;
            };
            let plan = Plan::new(e).unwrap();
            let json: Value = serde_json::from_str(&text).unwrap();
            for m in json["methods"].as_array().unwrap() {
                for seed in m["seeds"].as_array().unwrap() {
                    let name = seed["run"].as_str().unwrap();
                    assert!(
                        plan.runs
                            .iter()
                            .any(|r| r.legacy_name == name || r.name == name),
                        "{}: recorded run {name} is no planned run's name",
                        record.display()
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked >= 8, "only {checked} recorded runs found");
        // Names an earlier dtpipe gave, as its work directories hold them.
        for (file, method, legacy) in [
            ("lift-all.toml", "BC", "bc-s0-dfd2e367ea11"),
            ("lift-all.toml", "DT-3", "dt-3-s0-c9c75155ad4f"),
            (
                "lift-all.toml",
                "BC (PH only)",
                "bc-ph-only-s0-8a0c68f96969",
            ),
        ] {
            let plan = Plan::new(Experiment::load(&root.join("pipelines").join(file)).unwrap());
            let run = plan.unwrap().runs.into_iter().find(|r| r.method == method);
            assert_eq!(run.unwrap().legacy_name, legacy, "{file} {method}");
        }
    }

    #[test]
    fn command_lines_quote_what_a_shell_would_split() {
        let inv = Invocation::new("eval").flag("report", "a b.json");
        assert_eq!(inv.display(), "dtpipe eval --report 'a b.json'");
        assert_eq!(slug("DT-20 (Gaussian)"), "dt-20-gaussian");
    }
}
