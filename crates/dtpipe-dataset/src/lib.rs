//! dtpipe's self-describing dataset: Parquet tables of steps and context windows, and a manifest.
//!
//! ```text
//! <dataset>/manifest.json                      what is here: inputs, keys, reward spec, stats, shards
//! <dataset>/steps/source=<tag>/part-NNNNN.parquet   one row per timestep (Hive-partitioned)
//! <dataset>/windows/k=<K>/part-NNNNN.parquet       one row per training sample of K tokens
//! ```
//!
//! The tables are plain Parquet (zstd, byte-stream-split floats) that pyarrow, polars, DuckDB or
//! Spark read without dtpipe; `schemas/` documents them. Everything is raw values: normalization
//! belongs to the model. This crate builds datasets from in-memory [`Episode`]s and reads their
//! manifests; it does not read HDF5 (see `dtpipe-robomimic`) and knows nothing of models.
//!
//! [`Episode`]: dtpipe_core::Episode

mod build;
mod hashing;
pub mod manifest;
mod output_dir;
pub mod read;
mod tables;
pub mod verify;
pub mod windows;

pub use build::{BuildConfig, DEFAULT_VALID_FRACTION, InputSource, VALID_MASK, build_dataset};
pub use hashing::sha256_file;
pub use manifest::{EpisodeRef, MANIFEST_FILE, Manifest, Split, SplitRule};
pub use output_dir::OutputDir;
pub use verify::{Verified, verify_shards};
pub use windows::ContextWindow;
