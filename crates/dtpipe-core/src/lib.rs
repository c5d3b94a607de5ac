//! The shared vocabulary and contracts of dtpipe: what two stages must agree on, defined once.
//!
//! Episodes, reward shaping and returns-to-go, statistics, the token (`s_t ‖ a_{t−1} ‖ R̂_t` and
//! its previous-action rule), the run config and checkpoint naming, the policy's metadata, and
//! the machine a timing was measured on, the short form of the digests it records, and the lock
//! that keeps a run directory to one trainer.
//! The dataset builder and the runtime assemble tokens with the same function; the trainer
//! writes the run config and the export and runtime read the same types; the reward an
//! evaluation decrements is exactly the one the dataset was built with. `schemas/` documents
//! the same types.
//!
//! This crate has no heavy dependencies (serde, serde_json, thiserror) and reads or writes only
//! the small JSON files that describe artifacts; it is not where HDF5, Parquet, checkpoints or
//! graphs are handled (see `dtpipe-robomimic`, `dtpipe-dataset`, `dtpipe-train`,
//! `dtpipe-export`, `dtpipe-runtime`).

pub mod atomic;
pub mod config;
pub mod digest;
pub mod episode;
pub mod error;
pub mod lock;
pub mod machine;
pub mod policy;
pub mod reward;
pub mod run;
pub mod stats;
pub mod tier;
pub mod token;

pub use atomic::{
    SetAside, partial_path, remove_stale_partials, replace_atomically, restore_stale_set_asides,
    write_atomic,
};
pub use config::{
    HeadKind, Method, ModelConfig, Normalization, Preset, Schedule, TrainConfig, input_mask,
};
pub use episode::Episode;
pub use error::ContractError;
pub use lock::{Holder, Role, RunLock, lock_path, lock_path_of};
pub use policy::{
    INPUTS, POLICY_FORMAT, POLICY_FORMAT_OLDEST, POLICY_FORMAT_VERSION, PolicyMeta, PolicySchedule,
};
pub use reward::{
    BonusMode, RewardKind, RewardSpec, RewardTracker, ShapedEpisode, SuccessSignal, return_to_go,
};
pub use run::{
    DataInfo, MetricsRow, ObsKey, RunConfig, checkpoint_path, kept_checkpoint, read_metrics,
};
pub use stats::{FeatureStats, percentile, percentiles_0_to_100};
pub use tier::Tier;
pub use token::{PrevActionRule, write_concatenated_token, write_token};
