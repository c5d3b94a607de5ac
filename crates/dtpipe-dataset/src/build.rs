//! Building a dataset directory from episodes: shaping, statistics, steps and window shards.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result, bail, ensure};
use arrow::array::RecordBatch;
use dtpipe_core::{
    Episode, FeatureStats, PrevActionRule, RewardSpec, ShapedEpisode, percentiles_0_to_100,
};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::manifest::{
    Counts, EpisodeRef, FORMAT, FORMAT_VERSION, InputInfo, MANIFEST_FILE, Manifest, ObsKey,
    ReturnDistribution, Returns, Shard, Split, SplitRule, Stats, StepsTable, WindowsTable,
};
use crate::tables::{self, ROW_GROUP_ROWS};
use crate::windows::ContextWindow;

/// The mask that marks held-out episodes.
pub const VALID_MASK: &str = "valid";
/// The share of each source's episodes held out when no demo carries the `valid` mask.
pub const DEFAULT_VALID_FRACTION: f64 = 0.1;

/// One input file, as the manifest records it.
pub type InputSource = InputInfo;

/// How to build a dataset.
#[derive(Debug, Clone)]
pub struct BuildConfig {
    /// Context lengths K to materialize windows for.
    pub contexts: Vec<usize>,
    /// Observation keys (name, dim) in concatenation order.
    pub obs_keys: Vec<(String, usize)>,
    pub reward: RewardSpec,
    /// Rows per Parquet file (steps: whole episodes up to about this many rows).
    pub shard_rows: usize,
    /// Seeds the shuffle of window rows across shards (and a fraction split's draw).
    pub seed: u64,
    /// When a token's previous action is zero.
    pub prev_action: PrevActionRule,
    /// Held out of each source when no demo carries the `valid` mask.
    pub valid_fraction: f64,
}

/// An episode with its shaped rewards.
struct Shaped<'a> {
    episode: &'a Episode,
    shaped: ShapedEpisode,
    valid: bool,
}

/// One unit of parallel work: a steps shard or a windows shard.
enum Job<'a> {
    Steps {
        source: &'a str,
        part: usize,
        episodes: Vec<usize>,
    },
    Windows {
        k: usize,
        part: usize,
        rows: &'a [(u32, u32)],
    },
}

/// Builds the dataset into `dir` (which must exist and be empty) and writes its manifest.
/// `progress` is called with the number of rows each finished shard wrote.
pub fn build_dataset(
    dir: &Path,
    inputs: Vec<InputSource>,
    episodes: &[Episode],
    config: &BuildConfig,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Manifest> {
    ensure!(!episodes.is_empty(), "no episodes to build a dataset from");
    ensure!(config.shard_rows > 0, "shard rows must be positive");
    ensure!(!config.contexts.is_empty(), "no context lengths given");
    ensure!(
        (0.0..1.0).contains(&config.valid_fraction),
        "valid fraction {} is not in [0, 1)",
        config.valid_fraction
    );
    let obs_dim: usize = config.obs_keys.iter().map(|(_, d)| d).sum();
    let action_dim = episodes[0].action_dim;
    for e in episodes {
        if e.obs_dim != obs_dim || e.action_dim != action_dim {
            bail!(
                "episode {}/{} has obs/action dims {}/{}, expected {obs_dim}/{action_dim}",
                e.source,
                e.name,
                e.obs_dim,
                e.action_dim
            );
        }
    }
    let mut shaped: Vec<Shaped> = episodes
        .par_iter()
        .map(|e| Shaped {
            episode: e,
            shaped: config.reward.shape(&e.env_rewards, &e.dones),
            valid: false,
        })
        .collect();
    let split = decide_split(&mut shaped, config);

    let sources: Vec<&str> = inputs.iter().map(|i| i.tag.as_str()).collect();
    let jobs = plan_jobs(&shaped, &sources, config);
    let window_rows = shuffled_window_rows(&shaped, config.seed);
    let jobs: Vec<Job> = jobs
        .into_iter()
        .chain(config.contexts.iter().flat_map(|&k| {
            window_rows
                .chunks(config.shard_rows)
                .enumerate()
                .map(move |(part, rows)| Job::Windows { k, part, rows })
        }))
        .collect();

    let (shards, stats) = rayon::join(
        || {
            jobs.par_iter()
                .map(|job| {
                    let shard =
                        run_job(dir, job, &shaped, obs_dim, action_dim, config.prev_action)?;
                    progress(shard.rows);
                    Ok((job_key(job), shard))
                })
                .collect::<Result<Vec<_>>>()
        },
        || training_stats(&shaped, obs_dim, action_dim),
    );
    let mut shards = shards?;
    shards.sort_by(|a, b| a.0.cmp(&b.0));

    let steps_shards: Vec<Shard> = shards
        .iter()
        .filter(|(k, _)| k.0 == 0)
        .map(|(_, s)| s.clone())
        .collect();
    let windows = config
        .contexts
        .iter()
        .map(|&k| {
            let shards: Vec<Shard> = shards
                .iter()
                .filter(|(key, _)| key.0 == k)
                .map(|(_, s)| s.clone())
                .collect();
            WindowsTable {
                k,
                rows: shards.iter().map(|s| s.rows).sum(),
                shards,
            }
        })
        .collect();

    let mut offset = 0;
    let obs_keys = config
        .obs_keys
        .iter()
        .map(|(name, dim)| {
            offset += dim;
            ObsKey {
                name: name.clone(),
                dim: *dim,
                offset: offset - dim,
            }
        })
        .collect();
    let (counts, counts_per_source) = counts(&shaped);
    let manifest = Manifest {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        dtpipe_version: env!("CARGO_PKG_VERSION").into(),
        inputs,
        obs_keys,
        obs_dim,
        action_dim,
        token_dim: obs_dim + action_dim + 1,
        token_layout: dtpipe_core::token::TOKEN_LAYOUT
            .iter()
            .map(|s| s.to_string())
            .collect(),
        prev_action: config.prev_action,
        reward: config.reward,
        split,
        counts,
        counts_per_source,
        stats,
        returns: returns(&shaped),
        seed: config.seed,
        shard_rows: config.shard_rows,
        steps: StepsTable {
            partitioning: vec!["source".into()],
            rows: steps_shards.iter().map(|s| s.rows).sum(),
            shards: steps_shards,
        },
        windows,
    };
    let json = serde_json::to_string_pretty(&manifest)?;
    std::fs::write(dir.join(MANIFEST_FILE), json + "\n").context("cannot write the manifest")?;
    Ok(manifest)
}

/// Marks the held-out episodes, source by source: a source whose demos carry the `valid` mask
/// holds out those; a source without it, a seeded `valid_fraction` of its episodes (at least one
/// of two or more when the fraction is positive). robomimic's files carry the mask; files of
/// other origins may not, and a combined dataset can hold both.
fn decide_split(shaped: &mut [Shaped], config: &BuildConfig) -> Split {
    let f = config.valid_fraction;
    let mut by_source: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, s) in shaped.iter().enumerate() {
        by_source.entry(&s.episode.source).or_default().push(i);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ SPLIT_SEED_SALT);
    let (mut masked, mut drawn) = (Vec::new(), Vec::new());
    let mut chosen = Vec::new();
    for (source, mut members) in by_source {
        if members
            .iter()
            .any(|&i| shaped[i].episode.has_filter_key(VALID_MASK))
        {
            masked.push(source.to_owned());
            chosen.extend(
                members
                    .iter()
                    .copied()
                    .filter(|&i| shaped[i].episode.has_filter_key(VALID_MASK)),
            );
            continue;
        }
        drawn.push(source.to_owned());
        // Name order, then a seeded draw: the split is a function of (inputs, seed).
        members.sort_by(|&a, &b| shaped[a].episode.name.cmp(&shaped[b].episode.name));
        members.shuffle(&mut rng);
        let n = members.len();
        let take = if f > 0.0 && n >= 2 {
            ((n as f64 * f).round() as usize).clamp(1, n - 1)
        } else {
            0
        };
        chosen.extend_from_slice(&members[..take]);
    }
    for i in chosen {
        shaped[i].valid = true;
    }
    let rule = match (masked.is_empty(), drawn.is_empty()) {
        (false, true) => SplitRule::Mask,
        (true, _) => SplitRule::Fraction,
        (false, false) => SplitRule::MaskAndFraction,
    };
    let mut parts = Vec::new();
    if !masked.is_empty() {
        parts.push(format!(
            "{}: the episodes in the `{VALID_MASK}` mask",
            masked.join(", ")
        ));
    }
    if !drawn.is_empty() {
        parts.push(format!(
            "{}: {:.0}% of each source's episodes drawn with the dataset seed (no `{VALID_MASK}` \
             mask)",
            drawn.join(", "),
            f * 100.0
        ));
    }
    let mut held_out: Vec<EpisodeRef> = shaped
        .iter()
        .filter(|s| s.valid)
        .map(|s| EpisodeRef {
            source: s.episode.source.clone(),
            episode: s.episode.name.clone(),
        })
        .collect();
    held_out.sort();
    Split {
        rule,
        description: format!("held out: {}", parts.join("; ")),
        valid_fraction: (!drawn.is_empty()).then_some(f),
        train_episodes: shaped.len() - held_out.len(),
        valid_episodes: held_out.len(),
        held_out,
    }
}

/// Keeps the split's draw independent of the window shuffle that uses the same seed.
const SPLIT_SEED_SALT: u64 = 0x5b1d_7a11_d00d_5eed;

/// Steps shards: each source's episodes in order, whole episodes up to about `shard_rows` rows.
fn plan_jobs<'a>(shaped: &[Shaped], sources: &[&'a str], config: &BuildConfig) -> Vec<Job<'a>> {
    let mut jobs = Vec::new();
    for &source in sources {
        let mut part = 0;
        let mut current = Vec::new();
        let mut rows = 0;
        for (i, s) in shaped
            .iter()
            .enumerate()
            .filter(|(_, s)| s.episode.source == source)
        {
            current.push(i);
            rows += s.episode.len();
            if rows >= config.shard_rows {
                jobs.push(Job::Steps {
                    source,
                    part,
                    episodes: std::mem::take(&mut current),
                });
                part += 1;
                rows = 0;
            }
        }
        if !current.is_empty() {
            jobs.push(Job::Steps {
                source,
                part,
                episodes: current,
            });
        }
    }
    jobs
}

/// Every (episode, start step), shuffled by `seed`. All K share the order, so row i of every
/// `windows/k=K` dataset is the same sample.
fn shuffled_window_rows(shaped: &[Shaped], seed: u64) -> Vec<(u32, u32)> {
    let mut rows: Vec<(u32, u32)> = shaped
        .iter()
        .enumerate()
        .flat_map(|(e, s)| (0..s.episode.len() as u32).map(move |t| (e as u32, t)))
        .collect();
    rows.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    rows
}

/// Sort key: (0 for steps or K, source or "", part).
fn job_key(job: &Job) -> (usize, String, usize) {
    match job {
        Job::Steps { source, part, .. } => (0, source.to_string(), *part),
        Job::Windows { k, part, .. } => (*k, String::new(), *part),
    }
}

fn run_job(
    dir: &Path,
    job: &Job,
    shaped: &[Shaped],
    obs_dim: usize,
    action_dim: usize,
    prev_action: PrevActionRule,
) -> Result<Shard> {
    match job {
        Job::Steps {
            source,
            part,
            episodes,
        } => {
            let relative = format!("steps/source={source}/part-{part:05}.parquet");
            let schema = tables::steps_schema(obs_dim, action_dim);
            let batch = steps_batch(
                schema.clone(),
                episodes.iter().map(|&i| &shaped[i]),
                obs_dim,
                action_dim,
            );
            tables::write_shard(
                dir,
                relative,
                schema,
                tables::steps_properties(),
                std::iter::once(batch),
            )
        }
        Job::Windows { k, part, rows } => {
            let relative = format!("windows/k={k}/part-{part:05}.parquet");
            let window = ContextWindow::new(*k, obs_dim, action_dim, prev_action);
            let schema = tables::windows_schema(*k, window.token_dim(), action_dim);
            let batches = rows
                .chunks(ROW_GROUP_ROWS)
                .map(|chunk| windows_batch(schema.clone(), &window, chunk, shaped));
            tables::write_shard(
                dir,
                relative,
                schema.clone(),
                tables::windows_properties(),
                batches,
            )
        }
    }
}

fn steps_batch<'a>(
    schema: arrow::datatypes::SchemaRef,
    episodes: impl Iterator<Item = &'a Shaped<'a>> + Clone,
    obs_dim: usize,
    action_dim: usize,
) -> Result<RecordBatch> {
    let rows: usize = episodes.clone().map(|s| s.episode.len()).sum();
    let per_step = |f: &dyn Fn(&Shaped, usize) -> f32| -> Vec<f32> {
        episodes
            .clone()
            .flat_map(|s| (0..s.episode.len()).map(move |t| f(s, t)))
            .collect()
    };
    let mut names = Vec::with_capacity(rows);
    let mut keys = Vec::with_capacity(rows);
    let mut t = Vec::with_capacity(rows);
    let mut obs = Vec::with_capacity(rows * obs_dim);
    let mut action = Vec::with_capacity(rows * action_dim);
    let mut success = Vec::with_capacity(rows);
    let mut done = Vec::with_capacity(rows);
    for s in episodes.clone() {
        let e = s.episode;
        for step in 0..e.len() {
            names.push(e.name.as_str());
            keys.push(e.filter_keys.as_slice());
            t.push(step as i32);
        }
        obs.extend_from_slice(&e.obs);
        action.extend_from_slice(&e.actions);
        success.extend_from_slice(&s.shaped.success);
        done.extend_from_slice(&e.dones);
    }
    let columns = vec![
        tables::string_array(names.into_iter()),
        tables::filter_keys_array(keys.into_iter()),
        tables::int32_array(t),
        tables::float_list_array(obs, obs_dim),
        tables::float_list_array(action, action_dim),
        tables::f32_array(per_step(&|s, t| s.episode.env_rewards[t])),
        tables::f32_array(per_step(&|s, t| s.shaped.reward[t])),
        tables::f32_array(per_step(&|s, t| s.shaped.rtg[t])),
        tables::bool_array(success),
        tables::bool_array(done),
    ];
    Ok(RecordBatch::try_new(schema, columns)?)
}

fn windows_batch(
    schema: arrow::datatypes::SchemaRef,
    window: &ContextWindow,
    rows: &[(u32, u32)],
    shaped: &[Shaped],
) -> Result<RecordBatch> {
    let (k, d, a) = (window.k, window.token_dim(), window.action_dim);
    let n = rows.len();
    let mut tokens = vec![0.0f32; n * k * d];
    let mut targets = vec![0.0f32; n * k * a];
    let mut pad = vec![false; n * k];
    for (i, &(e, t)) in rows.iter().enumerate() {
        let s = &shaped[e as usize];
        window.fill(
            s.episode,
            &s.shaped.rtg,
            t as usize,
            &mut tokens[i * k * d..(i + 1) * k * d],
            &mut targets[i * k * a..(i + 1) * k * a],
            &mut pad[i * k..(i + 1) * k],
        );
    }
    let episode = |&(e, _): &(u32, u32)| shaped[e as usize].episode;
    let columns = vec![
        tables::string_array(rows.iter().map(|r| episode(r).name.as_str())),
        tables::string_array(rows.iter().map(|r| episode(r).source.as_str())),
        tables::filter_keys_array(rows.iter().map(|r| episode(r).filter_keys.as_slice())),
        tables::int32_array(rows.iter().map(|&(_, t)| t as i32).collect()),
        tables::float_list_array(tokens, k * d),
        tables::float_list_array(targets, k * a),
        tables::bool_list_array(pad, k),
    ];
    Ok(RecordBatch::try_new(Arc::clone(&schema), columns)?)
}

/// Per-feature statistics over the training split's steps.
fn training_stats(shaped: &[Shaped], obs_dim: usize, action_dim: usize) -> Stats {
    let train: Vec<&Shaped> = shaped.iter().filter(|s| !s.valid).collect();
    // A dataset whose every episode is held out still gets statistics (of everything).
    let train = if train.is_empty() {
        shaped.iter().collect()
    } else {
        train
    };
    let obs: Vec<f32> = train
        .iter()
        .flat_map(|s| s.episode.obs.iter().copied())
        .collect();
    let action: Vec<f32> = train
        .iter()
        .flat_map(|s| s.episode.actions.iter().copied())
        .collect();
    let rtg: Vec<f32> = train
        .iter()
        .flat_map(|s| s.shaped.rtg.iter().copied())
        .collect();
    let ((obs, action), rtg) = rayon::join(
        || {
            rayon::join(
                || FeatureStats::from_rows(&obs, obs_dim),
                || FeatureStats::from_rows(&action, action_dim),
            )
        },
        || FeatureStats::from_rows(&rtg, 1),
    );
    Stats { obs, action, rtg }
}

fn distribution(returns: &[f32]) -> ReturnDistribution {
    ReturnDistribution {
        episodes: returns.len(),
        percentiles: percentiles_0_to_100(returns),
    }
}

fn returns(shaped: &[Shaped]) -> Returns {
    let train: Vec<&Shaped> = shaped.iter().filter(|s| !s.valid).collect();
    let overall: Vec<f32> = train.iter().map(|s| s.shaped.episode_return()).collect();
    let mut per_source: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    for s in &train {
        per_source
            .entry(s.episode.source.clone())
            .or_default()
            .push(s.shaped.episode_return());
    }
    Returns {
        overall: distribution(&overall),
        per_source: per_source
            .into_iter()
            .map(|(k, v)| (k, distribution(&v)))
            .collect(),
    }
}

fn counts(shaped: &[Shaped]) -> (Counts, BTreeMap<String, Counts>) {
    let mut total = Counts::default();
    let mut per_source: BTreeMap<String, Counts> = BTreeMap::new();
    for s in shaped {
        for c in [
            &mut total,
            per_source.entry(s.episode.source.clone()).or_default(),
        ] {
            c.episodes += 1;
            c.steps += s.episode.len();
            c.successful_episodes += usize::from(s.shaped.success_step.is_some());
        }
    }
    (total, per_source)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(source: &str, i: usize, valid: bool) -> Episode {
        Episode {
            source: source.into(),
            name: format!("demo_{i}"),
            filter_keys: if valid {
                vec![VALID_MASK.into()]
            } else {
                vec![]
            },
            obs_dim: 1,
            action_dim: 1,
            obs: vec![0.0; 3],
            actions: vec![0.0; 3],
            env_rewards: vec![0.0; 3],
            dones: vec![false; 3],
        }
    }

    #[test]
    fn each_source_uses_its_mask_or_else_the_seeded_fraction() {
        let episodes: Vec<Episode> = (0..4)
            .map(|i| episode("ph", i, i == 2))
            .chain((0..10).map(|i| episode("mg", i, false)))
            .chain([episode("one", 0, false)])
            .collect();
        let config = BuildConfig {
            contexts: vec![1],
            obs_keys: vec![("x".into(), 1)],
            reward: RewardSpec::default(),
            shard_rows: 8,
            seed: 5,
            prev_action: PrevActionRule::Episode,
            valid_fraction: 0.2,
        };
        let split_of = |config: &BuildConfig| {
            let mut shaped: Vec<Shaped> = episodes
                .iter()
                .map(|e| Shaped {
                    episode: e,
                    shaped: config.reward.shape(&e.env_rewards, &e.dones),
                    valid: false,
                })
                .collect();
            decide_split(&mut shaped, config)
        };
        let split = split_of(&config);
        assert_eq!(split.rule, SplitRule::MaskAndFraction);
        assert_eq!(split.valid_fraction, Some(0.2));
        let of = |source: &str| -> Vec<&str> {
            split
                .held_out
                .iter()
                .filter(|e| e.source == source)
                .map(|e| e.episode.as_str())
                .collect()
        };
        assert_eq!(of("ph"), ["demo_2"], "the mask, not a draw");
        assert_eq!(of("mg").len(), 2, "20% of 10");
        assert!(of("one").is_empty(), "a single episode stays in training");
        assert_eq!(split.train_episodes, 15 - 3);
        assert!(
            split
                .description
                .contains("ph: the episodes in the `valid` mask")
        );
        assert!(split.description.contains("mg, one: 20%"));
        // The draw is a function of the seed.
        assert_eq!(split_of(&config).held_out, split.held_out);
    }
}
