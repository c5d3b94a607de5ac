use std::path::PathBuf;

use crate::TierArg;
use anyhow::Result;
use dtpipe_robomimic::synthetic::{self, SyntheticConfig, Tier};

#[derive(clap::Args)]
pub struct Args {
    /// Quality tier: ph (one proficient operator), mh (six operators of three skill levels, with
    /// robomimic's operator masks), mg (fixed-length machine rollouts, mostly failures).
    #[arg(long, value_enum)]
    tier: TierArg,
    /// Number of demos to write.
    #[arg(long, default_value_t = 20)]
    demos: usize,
    /// Output HDF5 file (written under a temporary name beside it, renamed when complete).
    #[arg(long)]
    output: PathBuf,
    /// Random seed; the same seed gives the same file contents.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Replace an existing output file.
    #[arg(long)]
    overwrite: bool,
}

pub fn run(args: Args) -> Result<()> {
    let tier = Tier::from(args.tier);
    let config = SyntheticConfig {
        tier,
        demos: args.demos,
        seed: args.seed,
    };
    let (path, discarded) = synthetic::write(&args.output, config, args.overwrite)?;
    tracing::info!(
        "wrote {} ({} {} demos, {discarded} failed attempts discarded)",
        path.display(),
        args.demos,
        tier.name()
    );
    Ok(())
}
