//! Reading the tables back: what training streams and what tests compare against.

use std::fs::File;
use std::path::Path;

use anyhow::{Context, Result, bail};
use arrow::array::{Array, AsArray, FixedSizeListArray, RecordBatch};
use arrow::datatypes::{Float32Type, Int32Type};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

/// The rows of one windows shard, as flat row-major arrays.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WindowRows {
    pub episode: Vec<String>,
    pub source: Vec<String>,
    pub filter_keys: Vec<Vec<String>>,
    pub t: Vec<i32>,
    /// `[rows, K, D]`.
    pub tokens: Vec<f32>,
    /// `[rows, K, A]`.
    pub actions: Vec<f32>,
    /// `[rows, K]`, true = padded.
    pub pad_mask: Vec<bool>,
}

impl WindowRows {
    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

/// The rows of one steps shard; `source` comes from the `source=<tag>` directory.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepRows {
    pub episode: Vec<String>,
    pub filter_keys: Vec<Vec<String>>,
    pub t: Vec<i32>,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub env_reward: Vec<f32>,
    pub reward: Vec<f32>,
    pub rtg: Vec<f32>,
    pub success: Vec<bool>,
    pub done: Vec<bool>,
}

fn batches(path: &Path) -> Result<Vec<RecordBatch>> {
    select(path, None, None)
}

fn builder(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{} is not a Parquet file", path.display()))
}

/// The batches of some row groups (all when `None`) and some columns (all when `None`).
fn select(
    path: &Path,
    row_groups: Option<Vec<usize>>,
    columns: Option<&[&str]>,
) -> Result<Vec<RecordBatch>> {
    let mut builder = builder(path)?;
    if let Some(row_groups) = row_groups {
        builder = builder.with_row_groups(row_groups);
    }
    if let Some(columns) = columns {
        let fields = builder.schema().fields();
        let mut roots = Vec::with_capacity(columns.len());
        for name in columns {
            match fields.iter().position(|f| f.name() == name) {
                Some(i) => roots.push(i),
                None => bail!("{}: no column `{name}`", path.display()),
            }
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        builder = builder.with_projection(mask);
    }
    builder
        .build()
        .with_context(|| format!("reading {}", path.display()))?
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("reading {}", path.display()))
}

/// Rows per row group of a Parquet file: the unit that training streams.
pub fn row_group_rows(path: &Path) -> Result<Vec<usize>> {
    let builder = builder(path)?;
    Ok(builder
        .metadata()
        .row_groups()
        .iter()
        .map(|rg| rg.num_rows() as usize)
        .collect())
}

/// Who each row of a windows file belongs to, without the (large) token columns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WindowKeys {
    pub episode: Vec<String>,
    pub source: Vec<String>,
    pub filter_keys: Vec<Vec<String>>,
}

/// The `episode`, `source` and `filter_keys` columns of one row group of a windows file.
pub fn read_window_keys(path: &Path, row_group: usize) -> Result<WindowKeys> {
    let mut out = WindowKeys::default();
    let columns = ["episode", "source", "filter_keys"];
    for b in select(path, Some(vec![row_group]), Some(&columns))? {
        out.episode.extend(strings(column(&b, "episode", path)?));
        out.source.extend(strings(column(&b, "source", path)?));
        out.filter_keys
            .extend(string_lists(column(&b, "filter_keys", path)?));
    }
    Ok(out)
}

/// Each episode's return (its `rtg` at `t = 0`) from one steps file, as (episode, return).
pub fn read_episode_returns(path: &Path) -> Result<Vec<(String, f32)>> {
    let mut out = Vec::new();
    for b in select(path, None, Some(&["episode", "t", "rtg"]))? {
        let episode = column(&b, "episode", path)?.as_string::<i32>();
        let t = column(&b, "t", path)?.as_primitive::<Int32Type>().values();
        let rtg = scalars(column(&b, "rtg", path)?);
        for i in 0..t.len() {
            if t[i] == 0 {
                out.push((episode.value(i).to_owned(), rtg[i]));
            }
        }
    }
    Ok(out)
}

fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a dyn Array> {
    match batch.column_by_name(name) {
        Some(c) => Ok(c.as_ref()),
        None => bail!("{}: no column `{name}`", path.display()),
    }
}

fn strings(a: &dyn Array) -> impl Iterator<Item = String> + '_ {
    let a = a.as_string::<i32>();
    (0..a.len()).map(move |i| a.value(i).to_owned())
}

fn string_lists(a: &dyn Array) -> Vec<Vec<String>> {
    let list = a.as_list::<i32>();
    (0..list.len())
        .map(|i| strings(list.value(i).as_ref()).collect())
        .collect()
}

fn floats(a: &dyn Array) -> &[f32] {
    let list: &FixedSizeListArray = a.as_fixed_size_list();
    let values = list.values().as_primitive::<Float32Type>().values();
    let width = list.value_length() as usize;
    &values[list.offset() * width..(list.offset() + list.len()) * width]
}

fn scalars(a: &dyn Array) -> &[f32] {
    a.as_primitive::<Float32Type>().values()
}

fn bools(a: &dyn Array) -> impl Iterator<Item = bool> + '_ {
    let a = a.as_boolean();
    (0..a.len()).map(move |i| a.value(i))
}

pub fn read_windows(path: &Path) -> Result<WindowRows> {
    windows_from(path, batches(path)?)
}

/// One row group of a windows file.
pub fn read_windows_row_group(path: &Path, row_group: usize) -> Result<WindowRows> {
    windows_from(path, select(path, Some(vec![row_group]), None)?)
}

fn windows_from(path: &Path, batches: Vec<RecordBatch>) -> Result<WindowRows> {
    let mut out = WindowRows::default();
    for b in batches {
        out.episode.extend(strings(column(&b, "episode", path)?));
        out.source.extend(strings(column(&b, "source", path)?));
        out.filter_keys
            .extend(string_lists(column(&b, "filter_keys", path)?));
        out.t.extend(
            column(&b, "t", path)?
                .as_primitive::<Int32Type>()
                .values()
                .iter(),
        );
        out.tokens
            .extend_from_slice(floats(column(&b, "tokens", path)?));
        out.actions
            .extend_from_slice(floats(column(&b, "actions", path)?));
        let pad = column(&b, "pad_mask", path)?.as_fixed_size_list();
        out.pad_mask.extend(bools(pad.values().as_ref()));
    }
    Ok(out)
}

pub fn read_steps(path: &Path) -> Result<StepRows> {
    let mut out = StepRows::default();
    for b in batches(path)? {
        out.episode.extend(strings(column(&b, "episode", path)?));
        out.filter_keys
            .extend(string_lists(column(&b, "filter_keys", path)?));
        out.t.extend(
            column(&b, "t", path)?
                .as_primitive::<Int32Type>()
                .values()
                .iter(),
        );
        out.obs.extend_from_slice(floats(column(&b, "obs", path)?));
        out.action
            .extend_from_slice(floats(column(&b, "action", path)?));
        out.env_reward
            .extend_from_slice(scalars(column(&b, "env_reward", path)?));
        out.reward
            .extend_from_slice(scalars(column(&b, "reward", path)?));
        out.rtg.extend_from_slice(scalars(column(&b, "rtg", path)?));
        out.success.extend(bools(column(&b, "success", path)?));
        out.done.extend(bools(column(&b, "done", path)?));
    }
    Ok(out)
}
