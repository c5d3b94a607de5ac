//! Arrow schemas and Parquet writing for the two tables (documented in `schemas/`).

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int32Array, ListBuilder, RecordBatch,
    StringArray, StringBuilder,
};
use arrow::datatypes::{DataType, Field, FieldRef, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use crate::hashing::HashingWriter;
use crate::manifest::Shard;

/// Rows per Parquet row group: small enough to stream, large enough to compress well.
pub const ROW_GROUP_ROWS: usize = 8192;
const ZSTD_LEVEL: i32 = 1;

fn item(data_type: DataType) -> FieldRef {
    Arc::new(Field::new("item", data_type, false))
}

fn fixed_list(name: &str, data_type: DataType, width: usize) -> Field {
    Field::new(
        name,
        DataType::FixedSizeList(item(data_type), width as i32),
        false,
    )
}

fn filter_keys_field() -> Field {
    Field::new("filter_keys", DataType::List(item(DataType::Utf8)), false)
}

pub fn steps_schema(obs_dim: usize, action_dim: usize) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("episode", DataType::Utf8, false),
        filter_keys_field(),
        Field::new("t", DataType::Int32, false),
        fixed_list("obs", DataType::Float32, obs_dim),
        fixed_list("action", DataType::Float32, action_dim),
        Field::new("env_reward", DataType::Float32, false),
        Field::new("reward", DataType::Float32, false),
        Field::new("rtg", DataType::Float32, false),
        Field::new("success", DataType::Boolean, false),
        Field::new("done", DataType::Boolean, false),
    ]))
}

pub fn windows_schema(k: usize, token_dim: usize, action_dim: usize) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("episode", DataType::Utf8, false),
        Field::new("source", DataType::Utf8, false),
        filter_keys_field(),
        Field::new("t", DataType::Int32, false),
        fixed_list("tokens", DataType::Float32, k * token_dim),
        fixed_list("actions", DataType::Float32, k * action_dim),
        fixed_list("pad_mask", DataType::Boolean, k),
    ]))
}

/// zstd everywhere; float vectors and scalars without dictionaries and with BYTE_STREAM_SPLIT,
/// which roughly halves them. Per-column settings take the leaf path (`tokens.list.item`).
fn writer_properties(float_lists: &[&str], float_scalars: &[&str]) -> WriterProperties {
    let mut props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(ZSTD_LEVEL).expect("valid zstd level"),
        ))
        .set_max_row_group_row_count(Some(ROW_GROUP_ROWS))
        .set_created_by(concat!("dtpipe ", env!("CARGO_PKG_VERSION")).to_owned());
    let list_paths: Vec<ColumnPath> = float_lists
        .iter()
        .map(|c| ColumnPath::new(vec![c.to_string(), "list".into(), "item".into()]))
        .collect();
    // Min/max of a flattened token vector means nothing to a reader and costs a pass over it.
    for path in &list_paths {
        props = props.set_column_statistics_enabled(path.clone(), EnabledStatistics::None);
    }
    let scalar_paths = float_scalars
        .iter()
        .map(|c| ColumnPath::new(vec![c.to_string()]));
    for path in list_paths.into_iter().chain(scalar_paths) {
        props = props
            .set_column_dictionary_enabled(path.clone(), false)
            .set_column_encoding(path, Encoding::BYTE_STREAM_SPLIT);
    }
    props.build()
}

pub fn steps_properties() -> WriterProperties {
    writer_properties(&["obs", "action"], &["env_reward", "reward", "rtg"])
}

pub fn windows_properties() -> WriterProperties {
    writer_properties(&["tokens", "actions"], &[])
}

pub fn float_list_array(values: Vec<f32>, width: usize) -> ArrayRef {
    Arc::new(FixedSizeListArray::new(
        item(DataType::Float32),
        width as i32,
        Arc::new(Float32Array::from(values)),
        None,
    ))
}

pub fn bool_list_array(values: Vec<bool>, width: usize) -> ArrayRef {
    Arc::new(FixedSizeListArray::new(
        item(DataType::Boolean),
        width as i32,
        Arc::new(BooleanArray::from(values)),
        None,
    ))
}

pub fn string_array<'a>(values: impl Iterator<Item = &'a str>) -> ArrayRef {
    Arc::new(values.map(Some).collect::<StringArray>())
}

pub fn filter_keys_array<'a>(rows: impl Iterator<Item = &'a [String]>) -> ArrayRef {
    let mut builder = ListBuilder::new(StringBuilder::new()).with_field(item(DataType::Utf8));
    for keys in rows {
        for key in keys {
            builder.values().append_value(key);
        }
        builder.append(true);
    }
    Arc::new(builder.finish())
}

pub fn int32_array(values: Vec<i32>) -> ArrayRef {
    Arc::new(Int32Array::from(values))
}

pub fn f32_array(values: Vec<f32>) -> ArrayRef {
    Arc::new(Float32Array::from(values))
}

pub fn bool_array(values: Vec<bool>) -> ArrayRef {
    Arc::new(BooleanArray::from(values))
}

/// Writes batches to `<dir>/<relative>` and describes the shard for the manifest.
pub fn write_shard(
    dir: &Path,
    relative: String,
    schema: SchemaRef,
    props: WriterProperties,
    batches: impl Iterator<Item = Result<RecordBatch>>,
) -> Result<Shard> {
    let path = dir.join(&relative);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    let file = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
    let sink = HashingWriter::new(BufWriter::with_capacity(1 << 20, file));
    let mut writer = ArrowWriter::try_new(sink, schema, Some(props))?;
    let mut rows = 0u64;
    for batch in batches {
        let batch = batch?;
        rows += batch.num_rows() as u64;
        writer
            .write(&batch)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let sink = writer
        .into_inner()
        .with_context(|| format!("finishing {}", path.display()))?;
    let (bytes, sha256) = sink
        .finish()
        .with_context(|| format!("flushing {}", path.display()))?;
    Ok(Shard {
        path: relative,
        rows,
        bytes,
        sha256,
    })
}
