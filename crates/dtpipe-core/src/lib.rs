//! The shared vocabulary of dtpipe: episodes, reward shaping, returns-to-go and statistics.
//!
//! Every stage (reading demonstrations, building datasets, training, evaluation) agrees on these
//! definitions, so the reward an evaluation decrements is exactly the one the dataset was built
//! with. This crate has no I/O and no heavy dependencies; it is not where files are read or
//! written (see `dtpipe-robomimic` and `dtpipe-dataset`).

pub mod episode;
pub mod reward;
pub mod stats;
pub mod tier;

pub use episode::Episode;
pub use reward::{
    BonusMode, RewardKind, RewardSpec, RewardTracker, ShapedEpisode, SuccessSignal, return_to_go,
};
pub use stats::{FeatureStats, percentile, percentiles_0_to_100};
pub use tier::Tier;
