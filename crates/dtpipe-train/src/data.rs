//! Training data: which windows train and which are held out ([`DataPlan`]), and a background
//! thread that streams shuffled batches of them ([`Loader`]).
//!
//! The unit of reading is one Parquet row group of a `windows/k=K` shard (8192 rows). An epoch
//! visits the row groups in a seeded order; consecutive row groups form a shuffle buffer whose
//! rows are permuted with a seed of their own. The whole stream of training rows is therefore a
//! pure function of (seed, position), so a resumed run picks it up at `step × batch` without
//! saving the buffer. Batches run on across epoch boundaries, so even a dataset smaller than one
//! batch trains.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use dtpipe_dataset::Manifest;
use dtpipe_dataset::read::{
    WindowRows, read_episode_returns, read_window_keys, read_windows_row_group, row_group_rows,
};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// An episode: (source tag, demo name).
pub type EpisodeId = (String, String);

/// Which training episodes are used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EpisodeFilter {
    All,
    /// The best `fraction` of training episodes by return (filtered BC).
    TopFraction(f64),
}

/// One row group of a windows shard and which of its rows train or validate.
#[derive(Debug, Clone)]
pub struct RowGroup {
    pub path: PathBuf,
    pub index: usize,
    pub rows: usize,
    pub train: Vec<u32>,
    pub valid: Vec<u32>,
}

/// What a run trains on, decided once before training.
#[derive(Debug, Clone)]
pub struct DataPlan {
    pub k: usize,
    pub token_dim: usize,
    pub action_dim: usize,
    pub groups: Vec<RowGroup>,
    pub train_rows: u64,
    pub valid_rows: u64,
    pub train_episodes: usize,
    pub valid_episodes: usize,
    /// How the held-out episodes were chosen.
    pub split_rule: String,
    /// Returns of the training episodes used, in (source, episode) order.
    pub train_returns: Vec<f32>,
    /// filtered-bc: the lowest return kept.
    pub filter_threshold: Option<f32>,
    /// Training windows per epoch of each source, repeats (`oversample`) counted.
    pub source_windows: BTreeMap<String, u64>,
}

/// splitmix64 over the parts: independent seeds for each (purpose, epoch, chunk).
pub fn derive_seed(parts: &[u64]) -> u64 {
    let mut z: u64 = 0x853c_49e6_748f_ea9b;
    for &p in parts {
        z = z.wrapping_add(p).wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
    }
    z
}

const SEED_EPOCH_ORDER: u64 = 2;
const SEED_CHUNK_ORDER: u64 = 3;

fn source_of_steps_shard(path: &str) -> Option<&str> {
    path.split('/')
        .find_map(|part| part.strip_prefix("source="))
}

/// Each episode's return from the steps table.
fn episode_returns(dir: &Path, manifest: &Manifest) -> Result<BTreeMap<EpisodeId, f32>> {
    let mut out = BTreeMap::new();
    for shard in &manifest.steps.shards {
        let source = source_of_steps_shard(&shard.path).with_context(|| {
            format!(
                "{}: steps shard `{}` is not under source=<tag>/",
                dir.display(),
                shard.path
            )
        })?;
        for (episode, ret) in read_episode_returns(&dir.join(&shard.path))? {
            out.insert((source.to_owned(), episode), ret);
        }
    }
    Ok(out)
}

impl DataPlan {
    /// Scans the `windows/k=K` shards' keys (not their tokens) and applies the manifest's split:
    /// its held-out episodes validate, the rest train (all of them, or the best few for
    /// filtered BC), each window of a source in `oversample` that many times per epoch.
    pub fn new(
        dir: &Path,
        manifest: &Manifest,
        k: usize,
        filter: EpisodeFilter,
        oversample: &BTreeMap<String, u32>,
    ) -> Result<Self> {
        let Some(table) = manifest.windows(k) else {
            let have: Vec<String> = manifest.windows.iter().map(|w| w.k.to_string()).collect();
            bail!(
                "{}: no windows for context {k} (the dataset has K = {}); rerun `dtpipe preprocess` \
                 with --context including {k}",
                dir.display(),
                have.join(", ")
            );
        };
        let mut groups = Vec::new();
        let mut keys = Vec::new();
        for shard in &table.shards {
            let path = dtpipe_dataset::verify::check_listed(dir, shard)?;
            let rows = row_group_rows(&path)?;
            let total: usize = rows.iter().sum();
            if total as u64 != shard.rows {
                bail!(
                    "{}: {total} rows, the manifest says {} (the dataset changed after \
                     preprocess?)",
                    path.display(),
                    shard.rows
                );
            }
            for (index, &n) in rows.iter().enumerate() {
                let k = read_window_keys(&path, index)?;
                if k.episode.len() != n {
                    bail!("{}: row group {index} is not {n} rows", path.display());
                }
                groups.push(RowGroup {
                    path: path.clone(),
                    index,
                    rows: n,
                    train: Vec::new(),
                    valid: Vec::new(),
                });
                keys.push(k);
            }
        }

        // The split is the manifest's, decided at preprocess; it is never recomputed here.
        let held_out = manifest.held_out();
        let mut episodes: BTreeSet<EpisodeId> = BTreeSet::new();
        for k in &keys {
            for i in 0..k.episode.len() {
                episodes.insert((k.source[i].clone(), k.episode[i].clone()));
            }
        }
        let valid: BTreeSet<EpisodeId> = held_out
            .iter()
            .map(|e| (e.source.clone(), e.episode.clone()))
            .collect();
        if let Some(missing) = valid.iter().find(|id| !episodes.contains(*id)) {
            bail!(
                "{}: the manifest holds out episode {}/{}, which has no windows for context {k} \
                 (dataset inconsistent; rerun `dtpipe preprocess`)",
                dir.display(),
                missing.0,
                missing.1
            );
        }
        let split_rule = manifest.split.description.clone();
        let sources: BTreeSet<&str> = episodes.iter().map(|(s, _)| s.as_str()).collect();
        if let Some(tag) = oversample.keys().find(|t| !sources.contains(t.as_str())) {
            bail!(
                "{}: --oversample names source `{tag}`, which the dataset does not have (its \
                 sources: {})",
                dir.display(),
                sources.into_iter().collect::<Vec<_>>().join(", ")
            );
        }

        let returns = episode_returns(dir, manifest)?;
        let mut train_ids: Vec<&EpisodeId> =
            episodes.iter().filter(|e| !valid.contains(*e)).collect();
        if train_ids.is_empty() {
            bail!(
                "{}: no training episodes for context {k} (all {} are held out)",
                dir.display(),
                episodes.len()
            );
        }
        let return_of = |id: &EpisodeId| -> Result<f32> {
            returns.get(id).copied().with_context(|| {
                format!(
                    "{}: episode {}/{} has windows but no steps (dataset inconsistent)",
                    dir.display(),
                    id.0,
                    id.1
                )
            })
        };
        let mut filter_threshold = None;
        if let EpisodeFilter::TopFraction(q) = filter {
            let mut ranked: Vec<(f32, &EpisodeId)> = train_ids
                .iter()
                .map(|id| Ok((return_of(id)?, *id)))
                .collect::<Result<_>>()?;
            // Best first; ties keep (source, episode) order, so the choice is reproducible.
            ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
            let keep = ((ranked.len() as f64 * q).ceil() as usize).clamp(1, ranked.len());
            filter_threshold = Some(ranked[keep - 1].0);
            ranked.truncate(keep);
            let mut kept: Vec<&EpisodeId> = ranked.into_iter().map(|(_, id)| id).collect();
            kept.sort();
            train_ids = kept;
        }
        let train_set: BTreeSet<&EpisodeId> = train_ids.iter().copied().collect();
        let train_returns = train_ids
            .iter()
            .map(|id| return_of(id))
            .collect::<Result<Vec<f32>>>()?;

        let (mut train_rows, mut valid_rows) = (0u64, 0u64);
        let mut source_windows: BTreeMap<String, u64> = BTreeMap::new();
        for (group, k) in groups.iter_mut().zip(&keys) {
            for i in 0..group.rows {
                let id = (k.source[i].clone(), k.episode[i].clone());
                if valid.contains(&id) {
                    group.valid.push(i as u32);
                } else if train_set.contains(&id) {
                    // Repeats sit side by side here; the chunk's shuffle spreads them over
                    // that chunk (not over the whole epoch).
                    let repeats = oversample.get(&id.0).copied().unwrap_or(1);
                    group
                        .train
                        .extend(std::iter::repeat_n(i as u32, repeats as usize));
                    *source_windows.entry(id.0).or_default() += u64::from(repeats);
                }
            }
            train_rows += group.train.len() as u64;
            valid_rows += group.valid.len() as u64;
        }
        Ok(Self {
            k,
            token_dim: manifest.token_dim,
            action_dim: manifest.action_dim,
            groups,
            train_rows,
            valid_rows,
            train_episodes: train_ids.len(),
            valid_episodes: valid.len(),
            split_rule,
            train_returns,
            filter_threshold,
            source_windows,
        })
    }

    /// The most rows one row group puts in the shuffle buffer (its training rows, repeats
    /// counted, can outnumber its rows under `oversample`).
    fn max_group_rows(&self) -> usize {
        self.groups
            .iter()
            .map(|g| g.rows.max(g.train.len()))
            .max()
            .unwrap_or(1)
            .max(1)
    }
}

/// One batch as flat row-major arrays: tokens `[B, K, D]`, actions `[B, K, A]`, pad `[B, K]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    pub rows: usize,
    pub tokens: Vec<f32>,
    pub actions: Vec<f32>,
    pub pad_mask: Vec<bool>,
}

impl Batch {
    fn with_capacity(rows: usize, k: usize, d: usize, a: usize) -> Self {
        Self {
            rows: 0,
            tokens: Vec::with_capacity(rows * k * d),
            actions: Vec::with_capacity(rows * k * a),
            pad_mask: Vec::with_capacity(rows * k),
        }
    }

    fn push(&mut self, from: &WindowRows, row: usize, k: usize, d: usize, a: usize) {
        self.tokens
            .extend_from_slice(&from.tokens[row * k * d..(row + 1) * k * d]);
        self.actions
            .extend_from_slice(&from.actions[row * k * a..(row + 1) * k * a]);
        self.pad_mask
            .extend_from_slice(&from.pad_mask[row * k..(row + 1) * k]);
        self.rows += 1;
    }
}

/// Reads one row group and checks its widths against the plan.
fn read_group(plan: &DataPlan, group: &RowGroup) -> Result<WindowRows> {
    let rows = read_windows_row_group(&group.path, group.index)?;
    let (k, d, a) = (plan.k, plan.token_dim, plan.action_dim);
    if rows.len() != group.rows
        || rows.tokens.len() != group.rows * k * d
        || rows.actions.len() != group.rows * k * a
        || rows.pad_mask.len() != group.rows * k
    {
        bail!(
            "{}: row group {} does not hold [{}, {k}, {d}] tokens and [{}, {k}, {a}] actions \
             as the manifest says",
            group.path.display(),
            group.index,
            group.rows,
            group.rows
        );
    }
    Ok(rows)
}

/// The held-out windows (at most `max` of them, in file order, which preprocess shuffled).
pub fn load_valid(plan: &DataPlan, max: usize) -> Result<Batch> {
    let (k, d, a) = (plan.k, plan.token_dim, plan.action_dim);
    let n = (plan.valid_rows as usize).min(max);
    let mut out = Batch::with_capacity(n, k, d, a);
    for group in plan.groups.iter().filter(|g| !g.valid.is_empty()) {
        if out.rows >= n {
            break;
        }
        let rows = read_group(plan, group)?;
        for &r in &group.valid {
            if out.rows >= n {
                break;
            }
            out.push(&rows, r as usize, k, d, a);
        }
    }
    Ok(out)
}

/// The row groups of one epoch in order, cut into shuffle-buffer chunks.
fn epoch_chunks(
    plan: &DataPlan,
    seed: u64,
    epoch: u64,
    groups_per_chunk: usize,
) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..plan.groups.len())
        .filter(|&g| !plan.groups[g].train.is_empty())
        .collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(derive_seed(&[
        seed,
        SEED_EPOCH_ORDER,
        epoch,
    ])));
    order
        .chunks(groups_per_chunk.max(1))
        .map(<[usize]>::to_vec)
        .collect()
}

struct Producer {
    plan: Arc<DataPlan>,
    batch: usize,
    groups_per_chunk: usize,
    seed: u64,
    start: u64,
    tx: SyncSender<Result<Batch>>,
    stop: Arc<AtomicBool>,
}

impl Producer {
    /// Sends `batch` unless stopped; false when the receiver is gone or a stop was asked.
    fn send(&self, mut batch: Batch) -> bool {
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return false;
            }
            match self.tx.try_send(Ok(batch)) {
                Ok(()) => return true,
                Err(TrySendError::Full(Ok(b))) => {
                    batch = b;
                    std::thread::sleep(Duration::from_micros(200));
                }
                Err(_) => return false,
            }
        }
    }

    fn run(&self) -> Result<()> {
        let plan = &*self.plan;
        let (k, d, a) = (plan.k, plan.token_dim, plan.action_dim);
        let n = plan.train_rows;
        let mut epoch = self.start / n;
        let mut skip = self.start % n;
        let mut batch = Batch::with_capacity(self.batch, k, d, a);
        loop {
            for (ci, chunk) in epoch_chunks(plan, self.seed, epoch, self.groups_per_chunk)
                .iter()
                .enumerate()
            {
                let count: u64 = chunk
                    .iter()
                    .map(|&g| plan.groups[g].train.len() as u64)
                    .sum();
                if skip >= count {
                    skip -= count;
                    continue;
                }
                // The chunk's training rows, gathered, then visited in a seeded order.
                let mut buffer = WindowRows::default();
                for &g in chunk {
                    let group = &plan.groups[g];
                    let rows = read_group(plan, group)?;
                    for &r in &group.train {
                        let r = r as usize;
                        buffer
                            .tokens
                            .extend_from_slice(&rows.tokens[r * k * d..(r + 1) * k * d]);
                        buffer
                            .actions
                            .extend_from_slice(&rows.actions[r * k * a..(r + 1) * k * a]);
                        buffer
                            .pad_mask
                            .extend_from_slice(&rows.pad_mask[r * k..(r + 1) * k]);
                    }
                }
                let mut order: Vec<u32> = (0..count as u32).collect();
                order.shuffle(&mut ChaCha8Rng::seed_from_u64(derive_seed(&[
                    self.seed,
                    SEED_CHUNK_ORDER,
                    epoch,
                    ci as u64,
                ])));
                for &r in &order[skip as usize..] {
                    batch.push(&buffer, r as usize, k, d, a);
                    if batch.rows == self.batch {
                        let full = std::mem::replace(
                            &mut batch,
                            Batch::with_capacity(self.batch, k, d, a),
                        );
                        if !self.send(full) {
                            return Ok(());
                        }
                    }
                }
                skip = 0;
            }
            epoch += 1;
        }
    }
}

/// Streams training batches from a background thread, `prefetch` batches ahead.
pub struct Loader {
    rx: Receiver<Result<Batch>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Loader {
    /// Starts at training-row position `start` of the seeded stream (`step × batch` on resume).
    pub fn start(
        plan: Arc<DataPlan>,
        batch: usize,
        shuffle_buffer: usize,
        prefetch: usize,
        seed: u64,
        start: u64,
    ) -> Result<Self> {
        if plan.train_rows == 0 {
            bail!("no training windows");
        }
        let groups_per_chunk = shuffle_buffer.div_ceil(plan.max_group_rows()).max(1);
        let (tx, rx) = sync_channel(prefetch.max(1));
        let stop = Arc::new(AtomicBool::new(false));
        let producer = Producer {
            plan,
            batch,
            groups_per_chunk,
            seed,
            start,
            tx,
            stop: stop.clone(),
        };
        let handle = std::thread::Builder::new()
            .name("dtpipe-loader".into())
            .spawn(move || {
                if let Err(e) = producer.run() {
                    let _ = producer.tx.send(Err(e));
                }
            })
            .context("cannot start the data loader thread")?;
        Ok(Self {
            rx,
            stop,
            handle: Some(handle),
        })
    }

    /// The next batch; blocks until the loader has one.
    pub fn next_batch(&self) -> Result<Batch> {
        match self.rx.recv() {
            Ok(batch) => batch,
            Err(_) => bail!("the data loader stopped unexpectedly"),
        }
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derived_seeds_differ_per_part() {
        let a = derive_seed(&[0, 2, 0]);
        assert_ne!(a, derive_seed(&[0, 2, 1]));
        assert_ne!(a, derive_seed(&[1, 2, 0]));
        assert_eq!(a, derive_seed(&[0, 2, 0]));
    }

    #[test]
    fn steps_shard_source() {
        assert_eq!(
            source_of_steps_shard("steps/source=ph/part-00000.parquet"),
            Some("ph")
        );
        assert_eq!(source_of_steps_shard("steps/part-00000.parquet"), None);
    }
}
