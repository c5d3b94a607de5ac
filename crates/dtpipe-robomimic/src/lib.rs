//! Reading and writing robomimic's HDF5 demonstration layout, to the letter.
//!
//! ```text
//! data                       attrs: total, env_args (JSON string)
//! data/demo_N                attrs: num_samples, model_file (MuJoCo XML)
//! data/demo_N/actions        [T, A] float64, in [-1, 1]
//! data/demo_N/rewards        [T]    float64 (sparse task reward)
//! data/demo_N/dones          [T]    int64
//! data/demo_N/states         [T, S] float64 (flattened MuJoCo state)
//! data/demo_N/obs/<key>      [T, d] float64
//! data/demo_N/next_obs/<key> [T, d] float64
//! mask/<filter_key>          [n]    demo names (strings)
//! ```
//!
//! The reader validates what it reads (ranks, lengths, finite values, action range) and every
//! error names the file, the demo and the key. The writer writes to a temporary file and renames
//! it when complete. This crate is the only one that links HDF5; it knows nothing of Parquet,
//! rewards shaping or models. [`read_episodes`] turns a file's demos into the `Episode`s every later
//! stage uses. [`synthetic`] makes small files of this layout without a simulator.

mod episodes;
mod error;
mod reader;
pub mod synthetic;
mod writer;

pub use episodes::{InputShape, read_episodes};
pub use error::DataError;
pub use reader::{DemoArrays, RobomimicFile, sort_demo_names};
pub use writer::{DemoRecord, RobomimicWriter};
