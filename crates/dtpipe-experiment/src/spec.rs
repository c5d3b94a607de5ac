//! The experiment file (`pipelines/*.toml`), as written by a user. Stage options are kept as
//! the stage's own flag names (`warmup-steps = 2000` is `dtpipe train --warmup-steps 2000`), so
//! the file says exactly what each stage is told; the CLI checks them against the stages' flags.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use dtpipe_runtime::ActionSelection;
use serde::Deserialize;

/// A stage's options: flag name (without `--`) → value. Sorted, so a key hashes the same
/// whatever order the file lists them in.
pub type Flags = BTreeMap<String, toml::Value>;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct Experiment {
    /// Names `results/<name>/` and the default work directory.
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Where stage outputs go (not committed) (default: `out/experiments/<name>`, with collected
    /// data shared across experiments in out/experiments/collect).
    pub work: Option<PathBuf>,
    /// Use the default work directory of the experiment of this name (its data, trained runs
    /// and policies) instead of one's own: for an experiment that evaluates another's runs
    /// differently. Stages are keyed by their settings, so its own rollouts sit beside the
    /// other's without replacing them. Collected data stays shared.
    pub runs_of: Option<String>,
    /// Where the table and figures go (committed) (default: `results/<name>`).
    pub results: Option<PathBuf>,
    /// Env workers for collection and evaluation.
    #[serde(default = "default_workers")]
    pub workers: usize,
    /// The data sources, each a tag (`ph`, `mh`, `mg`) and either a collection or a file.
    pub data: Vec<DataSource>,
    /// `dtpipe preprocess` flags shared by every dataset (not `input`, `output`, `context`).
    #[serde(default)]
    pub preprocess: Flags,
    /// `dtpipe train` flags every method starts from (a method's own keys win).
    #[serde(default)]
    pub train: Flags,
    /// Training seeds of a method that names none.
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    pub method: Vec<MethodSpec>,
    /// Rollouts during training: every `every` steps, `episodes` episodes on fixed starts.
    pub curve: CurveSpec,
    /// The final evaluation: fresh starts on the checkpoints the curve chose.
    pub eval: EvalSpec,
    /// A target-return sweep of the best DT's chosen checkpoint.
    pub sweep: Option<SweepSpec>,
}

fn default_workers() -> usize {
    2
}

fn default_seeds() -> Vec<u64> {
    vec![0]
}

/// One data source: `collect = { … }` (made here) or `path = "…"` (a robomimic file).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct DataSource {
    pub tag: String,
    pub collect: Option<CollectSpec>,
    pub path: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct CollectSpec {
    pub task: String,
    pub tier: String,
    /// [default: robomimic's size for the tier]
    pub episodes: Option<usize>,
    #[serde(default)]
    pub seed: u64,
    pub horizon: Option<usize>,
}

/// A named row of the table: a method's training flags, the data tags it trains on, its seeds.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub struct MethodSpec {
    /// The row's name (`DT-20`, `BC (PH only)`).
    pub name: String,
    /// Tags of the sources it trains on [default: all].
    pub data: Option<Vec<String>>,
    /// [default: the experiment's `seeds`]
    pub seeds: Option<Vec<u64>>,
    /// The seed paper's success rate for this row, in percent, shown beside ours.
    pub paper: Option<f64>,
    /// Every other key is a `dtpipe train` flag.
    #[serde(flatten)]
    pub train: Flags,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct CurveSpec {
    /// Steps between kept checkpoints (`dtpipe train --keep-every`).
    pub every: u64,
    pub episodes: usize,
    /// Eval seed of the curve's starts; the final evaluation must use another.
    pub seed: u64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct EvalSpec {
    pub episodes: usize,
    pub seed: u64,
    #[serde(default = "default_horizon")]
    pub horizon: usize,
    #[serde(default = "default_target")]
    pub target_rtg: String,
    /// Also evaluate the last and the best-validation checkpoints on the fresh starts.
    #[serde(default = "yes")]
    pub all_checkpoints: bool,
    /// How a GMM or Gaussian policy picks its action in every rollout of the experiment
    /// (curve, final and sweep): `dtpipe eval --select` with this name [default: sample].
    #[serde(default, deserialize_with = "selection_by_name")]
    pub actions: ActionSelection,
}

/// `[eval] actions`: a rule by the runtime's name for it (`dtpipe eval --select`).
fn selection_by_name<'de, D: serde::Deserializer<'de>>(d: D) -> Result<ActionSelection, D::Error> {
    let name = String::deserialize(d)?;
    name.parse().map_err(serde::de::Error::custom)
}

/// What report keys and record settings hold of the action rule: nothing for sampling, which is
/// what every report and record made before the choice existed did.
pub fn actions_key(actions: ActionSelection) -> Option<&'static str> {
    match actions {
        ActionSelection::Sample => None,
        other => Some(other.name()),
    }
}

/// The rule as results.md names it.
pub fn describe_actions(actions: ActionSelection) -> &'static str {
    match actions {
        ActionSelection::Sample => "actions sampled",
        ActionSelection::Mode => "actions: the mode of the most likely component",
        ActionSelection::ComponentMean => {
            "actions: the mean of a component drawn by its weight (robomimic's GMM evaluation)"
        }
    }
}

fn default_horizon() -> usize {
    200
}

fn default_target() -> String {
    "p95".into()
}

fn yes() -> bool {
    true
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct SweepSpec {
    /// `dtpipe eval --sweep-rtg` (e.g. `0:500:6`).
    pub targets: String,
    pub episodes: usize,
    /// The method to sweep [default: the DT row with the best final success].
    pub method: Option<String>,
}

/// Reads one file as a TOML table (a syntax error is shown with its line).
fn read_table(path: &Path) -> Result<(String, toml::Table)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let table = toml::from_str(&text)
        .with_context(|| format!("{}: not a valid experiment file", path.display()))?;
    Ok((text, table))
}

/// One experiment file's table with its `base` (followed to the end of the chain) merged under
/// it. `seen` holds the files already on the chain, so that a loop is an error.
fn with_base(path: &Path, mut table: toml::Table, seen: &mut Vec<PathBuf>) -> Result<toml::Table> {
    let Some(base) = table.remove(BASE_KEY) else {
        ensure!(
            !table.contains_key(UNSET_KEY),
            "{}: `{UNSET_KEY}` removes keys of a base, and the file names no `{BASE_KEY}`",
            path.display()
        );
        return Ok(table);
    };
    let base = base.as_str().with_context(|| {
        format!(
            "{}: `{BASE_KEY}` must be a file name (a string)",
            path.display()
        )
    })?;
    ensure!(
        table.contains_key("name"),
        "{}: a file with `{BASE_KEY}` must give its own `name` (its results go to \
         results/<name>/, and the base's are not to be written over)",
        path.display()
    );
    let base_path = path.parent().unwrap_or(Path::new("")).join(base);
    let identity = base_path.canonicalize().with_context(|| {
        format!(
            "{}: cannot read its base {}",
            path.display(),
            base_path.display()
        )
    })?;
    ensure!(
        !seen.contains(&identity),
        "{}: its `{BASE_KEY}` chain comes back to {}",
        path.display(),
        base_path.display()
    );
    seen.push(identity);
    let mut merged = read_table(&base_path)
        .and_then(|(_, base_table)| with_base(&base_path, base_table, seen))
        .with_context(|| format!("{}: in its base {}", path.display(), base_path.display()))?;
    for key in OWN_KEYS {
        merged.remove(key);
    }
    let unset = match table.remove(UNSET_KEY) {
        None => Vec::new(),
        Some(list) => list
            .as_array()
            .and_then(|a| a.iter().map(|v| v.as_str()).collect::<Option<Vec<_>>>())
            .with_context(|| {
                format!(
                    "{}: `{UNSET_KEY}` must be a list of key names, e.g. [\"train.threads\"]",
                    path.display()
                )
            })?
            .into_iter()
            .map(str::to_owned)
            .collect(),
    };
    for key in &unset {
        unset_key(&mut merged, &table, key).with_context(|| {
            format!(
                "{}: cannot unset `{key}` of its base {}",
                path.display(),
                base_path.display()
            )
        })?;
    }
    for (key, value) in table {
        match (merged.get_mut(&key), value) {
            (Some(toml::Value::Table(under)), toml::Value::Table(over))
                if MERGED_TABLES.contains(&key.as_str()) =>
            {
                under.extend(over);
            }
            (_, value) => {
                merged.insert(key, value);
            }
        }
    }
    Ok(merged)
}

/// Removes `key` (a top-level key, or `table.key` inside one of [`MERGED_TABLES`]) from the
/// base's merged table, before the variant's own keys are laid over it.
fn unset_key(merged: &mut toml::Table, variant: &toml::Table, key: &str) -> Result<()> {
    let removed = match key.split_once('.') {
        None => {
            ensure!(
                !variant.contains_key(key),
                "the file sets it too (a key is either unset or set)"
            );
            merged.remove(key)
        }
        Some((table, inner)) => {
            ensure!(
                MERGED_TABLES.contains(&table),
                "only the keys of [{}] are unset one by one",
                MERGED_TABLES.join("], [")
            );
            ensure!(
                !variant
                    .get(table)
                    .and_then(toml::Value::as_table)
                    .is_some_and(|t| t.contains_key(inner)),
                "the file sets it too (a key is either unset or set)"
            );
            merged
                .get_mut(table)
                .and_then(toml::Value::as_table_mut)
                .and_then(|t| t.remove(inner))
        }
    };
    ensure!(removed.is_some(), "the base does not set it");
    Ok(())
}

/// Where experiments keep their stage outputs unless told otherwise (not committed).
const WORK_ROOT: &str = "out/experiments";

/// The key by which a variant names the experiment file it starts from.
const BASE_KEY: &str = "base";

/// The key by which a variant lists the base's keys it removes (`["train.threads", "sweep"]`).
const UNSET_KEY: &str = "unset";

/// Tables a variant merges key by key into its base's (its own keys win); every other key it
/// gives, `[[data]]` and `[[method]]` included, replaces the base's whole.
const MERGED_TABLES: [&str; 5] = ["preprocess", "train", "curve", "eval", "sweep"];

/// Keys a variant never takes from its base: they name its own table and directories, so that
/// an ablation cannot write over the results it is compared with.
const OWN_KEYS: [&str; 5] = ["name", "description", "work", "runs-of", "results"];

/// Whether a `pipelines/` file's text is an experiment (`dtpipe experiment`) rather than a
/// training configuration (`dtpipe train --config`): an experiment must give its `name`, where a
/// variant may give no `[[method]]`.
pub fn is_experiment_text(text: &str) -> bool {
    toml::from_str::<toml::Table>(text).is_ok_and(|t| t.contains_key("name"))
}

impl Experiment {
    /// Reads an experiment file. A file with `base = "other.toml"` (a path relative to the file)
    /// is that experiment with this file's keys laid over it: an ablation says only what it
    /// changes. The variant must give its own `name`.
    pub fn load(path: &Path) -> Result<Self> {
        let (text, table) = read_table(path)?;
        let parsed: Result<Self, _> =
            if table.contains_key(BASE_KEY) || table.contains_key(UNSET_KEY) {
                toml::Value::Table(with_base(path, table, &mut Vec::new())?).try_into()
            } else {
                // Straight from the text, so that a mistake is shown with its line.
                toml::from_str(&text)
            };
        let spec =
            parsed.with_context(|| format!("{}: not a valid experiment file", path.display()))?;
        spec.validate()
            .with_context(|| format!("{}: not a valid experiment", path.display()))?;
        Ok(spec)
    }

    pub fn work_dir(&self) -> PathBuf {
        self.work.clone().unwrap_or_else(|| {
            Path::new(WORK_ROOT).join(self.runs_of.as_deref().unwrap_or(&self.name))
        })
    }

    /// Where collected data goes. Its files are named by the hash of their collect settings, so
    /// by default every experiment shares one directory: Lift-All's grid and its longer-schedule
    /// rows collect the same demos once. An experiment with its own `work` keeps its data there.
    pub fn collect_dir(&self) -> PathBuf {
        match &self.work {
            Some(work) => work.join("collect"),
            None => Path::new(WORK_ROOT).join("collect"),
        }
    }

    pub fn results_dir(&self) -> PathBuf {
        self.results
            .clone()
            .unwrap_or_else(|| Path::new("results").join(&self.name))
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            !self.name.is_empty()
                && self
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
            "name `{}`: use letters, digits, - and _ (it names directories)",
            self.name
        );
        ensure!(self.workers >= 1, "workers must be at least 1");
        ensure!(
            self.work.is_none() || self.runs_of.is_none(),
            "`work` and `runs-of` both name a work directory: give one"
        );
        ensure!(!self.data.is_empty(), "no [[data]] source");
        let mut tags = Vec::new();
        for d in &self.data {
            ensure!(
                !d.tag.is_empty() && d.tag.chars().all(|c| c.is_ascii_alphanumeric()),
                "data tag `{}`: use letters and digits",
                d.tag
            );
            ensure!(!tags.contains(&&d.tag), "data tag `{}` given twice", d.tag);
            tags.push(&d.tag);
            match (&d.collect, &d.path) {
                (Some(_), None) | (None, Some(_)) => {}
                _ => bail!(
                    "data `{}`: give exactly one of `collect = {{ … }}` and `path = \"…\"`",
                    d.tag
                ),
            }
        }
        for key in ["input", "output", "context", "overwrite"] {
            ensure!(
                !self.preprocess.contains_key(key),
                "[preprocess] `{key}` is the experiment's to set"
            );
        }
        ensure!(!self.method.is_empty(), "no [[method]]");
        let mut names = Vec::new();
        for m in &self.method {
            ensure!(!names.contains(&&m.name), "method `{}` given twice", m.name);
            names.push(&m.name);
            for tag in m.data.iter().flatten() {
                ensure!(
                    tags.contains(&tag),
                    "method `{}`: no data source tagged `{tag}`",
                    m.name
                );
            }
            ensure!(
                m.seeds.as_ref().is_none_or(|s| !s.is_empty()),
                "method `{}`: empty seeds",
                m.name
            );
        }
        for flags in std::iter::once(&self.train).chain(self.method.iter().map(|m| &m.train)) {
            for key in [
                "data",
                "out",
                "config",
                "seed",
                "keep-every",
                "resume",
                "overwrite",
            ] {
                ensure!(
                    !flags.contains_key(key),
                    "train `{key}` is the experiment's to set (seeds: `seeds = [...]`; \
                     kept checkpoints: [curve] every)"
                );
            }
        }
        ensure!(!self.seeds.is_empty(), "empty seeds");
        ensure!(self.curve.every >= 1, "[curve] every must be at least 1");
        ensure!(
            self.curve.episodes >= 1 && self.eval.episodes >= 1,
            "episodes must be at least 1"
        );
        ensure!(
            self.curve.seed != self.eval.seed,
            "[eval] seed must differ from [curve] seed: the final number comes from fresh starts"
        );
        if let Some(sweep) = &self.sweep {
            ensure!(sweep.episodes >= 1, "[sweep] episodes must be at least 1");
            if let Some(m) = &sweep.method {
                ensure!(
                    names.contains(&m),
                    "[sweep] method `{m}` is not a [[method]]"
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY: &str = r#"
name = "tiny"
[[data]]
tag = "ph"
collect = { task = "lift", tier = "ph", episodes = 2 }
[train]
preset = "tiny"
steps = 20
[[method]]
name = "BC"
method = "bc"
[curve]
every = 10
episodes = 2
seed = 1
[eval]
episodes = 2
seed = 2
"#;

    /// Writes `text` to `dir/file` and loads it.
    fn write_and_load(dir: &Path, file: &str, text: &str) -> Result<Experiment> {
        let path = dir.join(file);
        std::fs::write(&path, text).unwrap();
        Experiment::load(&path)
    }

    /// The error, with its whole context, of loading `text` written to `dir/file`.
    fn load_error(dir: &Path, file: &str, text: &str) -> String {
        format!("{:#}", write_and_load(dir, file, text).unwrap_err())
    }

    fn parse(text: &str) -> Result<Experiment> {
        let spec: Experiment = toml::from_str(text)?;
        spec.validate()?;
        Ok(spec)
    }

    #[test]
    fn every_experiment_file_shipped_loads_with_its_own_name_and_directories() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines");
        let mut names = std::collections::BTreeSet::new();
        let mut found = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap_or_default();
            // Training configurations (`dtpipe train --config`) live here too.
            if path.extension().is_none_or(|e| e != "toml") || !is_experiment_text(&text) {
                continue;
            }
            let spec = Experiment::load(&path).unwrap_or_else(|e| panic!("{e:#}"));
            assert!(
                names.insert(spec.name.clone()),
                "{}: name used twice",
                spec.name
            );
            assert!(
                spec.work_dir()
                    .ends_with(spec.runs_of.as_deref().unwrap_or(&spec.name))
            );
            assert!(spec.results_dir().ends_with(&spec.name));
            found += 1;
        }
        assert!(found >= 5, "{found} experiment files in {}", dir.display());
    }

    #[test]
    fn a_methods_other_keys_are_its_train_flags() {
        let spec = parse(TINY).unwrap();
        assert_eq!(spec.method[0].train["method"].as_str(), Some("bc"));
        assert_eq!(spec.work_dir(), Path::new("out/experiments/tiny"));
        assert_eq!(spec.collect_dir(), Path::new("out/experiments/collect"));
        assert_eq!(spec.eval.horizon, 200);
    }

    /// A variant keeps its base's sources, schedule and evaluation, lays its own keys over the
    /// base's tables, replaces the method list it gives, and names its own results.
    #[test]
    fn a_variant_is_its_base_with_its_own_keys_laid_over() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
        std::fs::create_dir(dir.path().join("ablations")).unwrap();
        let variant = dir.path().join("ablations/tiny-longer.toml");
        std::fs::write(
            &variant,
            r#"
base = "../tiny.toml"
name = "tiny-longer"
[train]
steps = 40
[[method]]
name = "DT-3"
context = 3
[eval]
episodes = 5
"#,
        )
        .unwrap();
        let base = Experiment::load(&dir.path().join("tiny.toml")).unwrap();
        let spec = Experiment::load(&variant).unwrap();
        assert_eq!(spec.name, "tiny-longer");
        assert_eq!(spec.results_dir(), Path::new("results/tiny-longer"));
        assert_eq!(spec.data.len(), 1);
        assert_eq!(spec.data[0].collect, base.data[0].collect);
        assert_eq!(spec.train["preset"].as_str(), Some("tiny"));
        assert_eq!(spec.train["steps"].as_integer(), Some(40));
        assert_eq!(spec.method.len(), 1);
        assert_eq!(spec.method[0].name, "DT-3");
        assert_eq!((spec.eval.episodes, spec.eval.seed), (5, base.eval.seed));
        assert_eq!(spec.curve.every, base.curve.every);

        // A variant of the variant follows the chain.
        let twice = dir.path().join("ablations/tiny-longest.toml");
        std::fs::write(
            &twice,
            "base = \"tiny-longer.toml\"\nname = \"tiny-longest\"\n[train]\nsteps = 80\n",
        )
        .unwrap();
        let spec = Experiment::load(&twice).unwrap();
        assert_eq!(spec.train["steps"].as_integer(), Some(80));
        assert_eq!(spec.method[0].name, "DT-3");
        assert_eq!(spec.eval.episodes, 5);
    }

    /// `unset` removes what a variant must not inherit, one key of a table or a whole key.
    #[test]
    fn a_variant_unsets_the_base_keys_it_names() {
        let dir = tempfile::tempdir().unwrap();
        let with_sweep = format!("{TINY}[sweep]\ntargets = \"0:500:2\"\nepisodes = 1\n");
        std::fs::write(dir.path().join("tiny.toml"), with_sweep).unwrap();
        let base = Experiment::load(&dir.path().join("tiny.toml")).unwrap();
        assert!(base.train.contains_key("preset") && base.sweep.is_some());
        let variant = dir.path().join("bare.toml");
        std::fs::write(
            &variant,
            "base = \"tiny.toml\"\nname = \"bare\"\nunset = [\"train.preset\", \"sweep\"]\n",
        )
        .unwrap();
        let spec = Experiment::load(&variant).unwrap();
        assert!(!spec.train.contains_key("preset"), "{:?}", spec.train);
        assert_eq!(spec.train["steps"], base.train["steps"]);
        assert!(spec.sweep.is_none());

        let e = load_error(
            dir.path(),
            "absent.toml",
            "base = \"tiny.toml\"\nname = \"absent\"\nunset = [\"train.device\"]\n",
        );
        assert!(
            e.contains("absent.toml") && e.contains("train.device") && e.contains("does not set"),
            "{e}"
        );
        let e = load_error(
            dir.path(),
            "both.toml",
            "base = \"tiny.toml\"\nname = \"both\"\nunset = [\"train.steps\"]\n[train]\nsteps = 9\n",
        );
        assert!(
            e.contains("train.steps") && e.contains("sets it too"),
            "{e}"
        );
        let e = load_error(
            dir.path(),
            "deep.toml",
            "base = \"tiny.toml\"\nname = \"deep\"\nunset = [\"data.tag\"]\n",
        );
        assert!(e.contains("one by one"), "{e}");
        let e = load_error(
            dir.path(),
            "text.toml",
            "base = \"tiny.toml\"\nname = \"text\"\nunset = \"sweep\"\n",
        );
        assert!(e.contains("list of key names"), "{e}");
        let e = load_error(
            dir.path(),
            "baseless.toml",
            &format!("unset = [\"sweep\"]\n{TINY}"),
        );
        assert!(
            e.contains("baseless.toml") && e.contains("no `base`"),
            "{e}"
        );
    }

    /// `runs-of` works in another experiment's work directory, keeps the shared collection, and
    /// is not inherited by a file that starts from it.
    #[test]
    fn an_experiment_can_evaluate_another_ones_runs() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
        let mode = write_and_load(
            dir.path(),
            "tiny-mode.toml",
            "base = \"tiny.toml\"\nname = \"tiny-mode\"\nruns-of = \"tiny\"\n[eval]\nactions = \"mode\"\n",
        )
        .unwrap();
        assert_eq!(mode.work_dir(), Path::new("out/experiments/tiny"));
        assert_eq!(mode.collect_dir(), Path::new("out/experiments/collect"));
        assert_eq!(mode.results_dir(), Path::new("results/tiny-mode"));
        assert_eq!(mode.eval.actions, ActionSelection::Mode);
        let next = write_and_load(
            dir.path(),
            "tiny-mode-longer.toml",
            "base = \"tiny-mode.toml\"\nname = \"tiny-mode-longer\"\n[train]\nsteps = 40\n",
        )
        .unwrap();
        assert_eq!(
            next.work_dir(),
            Path::new("out/experiments/tiny-mode-longer")
        );
        assert_eq!(next.eval.actions, ActionSelection::Mode);
        let e = write_and_load(
            dir.path(),
            "both-dirs.toml",
            "base = \"tiny.toml\"\nname = \"both-dirs\"\nruns-of = \"tiny\"\nwork = \"w\"\n",
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("give one"), "{e:#}");
    }

    #[test]
    fn a_variants_mistakes_name_its_file() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
        let e = load_error(dir.path(), "nameless.toml", "base = \"tiny.toml\"\n");
        assert!(
            e.contains("nameless.toml") && e.contains("own `name`"),
            "{e}"
        );
        let e = load_error(
            dir.path(),
            "lost.toml",
            "base = \"gone.toml\"\nname = \"lost\"\n",
        );
        assert!(e.contains("lost.toml") && e.contains("gone.toml"), "{e}");
        let e = load_error(
            dir.path(),
            "loop.toml",
            "base = \"loop.toml\"\nname = \"loop\"\n",
        );
        assert!(e.contains("comes back to"), "{e}");
        let e = load_error(
            dir.path(),
            "typo.toml",
            "base = \"tiny.toml\"\nname = \"typo\"\n[curve]\nevery_n = 3\n",
        );
        assert!(e.contains("typo.toml") && e.contains("every_n"), "{e}");
        // What a variant inherits is checked too: validation runs on the merged file.
        std::fs::write(
            dir.path().join("bad.toml"),
            TINY.replace("seed = 2", "seed = 1"),
        )
        .unwrap();
        let e = load_error(
            dir.path(),
            "on-bad.toml",
            "base = \"bad.toml\"\nname = \"on-bad\"\n",
        );
        assert!(
            e.contains("on-bad.toml") && e.contains("fresh starts"),
            "{e}"
        );
    }

    #[test]
    fn mistakes_are_named() {
        let same_seed = TINY.replace("seed = 2", "seed = 1");
        let e = format!("{:#}", parse(&same_seed).unwrap_err());
        assert!(e.contains("fresh starts"), "{e}");
        let unknown_tag = TINY.replace("method = \"bc\"", "method = \"bc\"\ndata = [\"mg\"]");
        let e = format!("{:#}", parse(&unknown_tag).unwrap_err());
        assert!(e.contains("no data source tagged `mg`"), "{e}");
        let own_seed = TINY.replace("steps = 20", "steps = 20\nseed = 3");
        let e = format!("{:#}", parse(&own_seed).unwrap_err());
        assert!(e.contains("`seed`"), "{e}");
        let typo = TINY.replace("[curve]", "[curve]\nevery_n = 3");
        assert!(parse(&typo).is_err());
    }
}
