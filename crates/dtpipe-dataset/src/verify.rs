//! Checking a dataset's files against its manifest: every listed shard exists, has the size and
//! the sha256 the manifest recorded. A mismatch names the file and says to rerun preprocess.

use std::path::Path;

use anyhow::{Context, Result, bail};
use dtpipe_core::digest::short_hash;
use rayon::prelude::*;

use crate::hashing::sha256_file;
use crate::manifest::{Manifest, Shard};

/// What a check read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Verified {
    pub shards: usize,
    pub bytes: u64,
}

/// The shard's path, after checking that it exists and has the size the manifest recorded (the
/// cheap part of [`verify_shards`], which the trainer always does).
pub fn check_listed(dir: &Path, shard: &Shard) -> Result<std::path::PathBuf> {
    let path = dir.join(&shard.path);
    let bytes = std::fs::metadata(&path)
        .with_context(|| {
            format!(
                "{}: listed in the manifest but missing; rerun `dtpipe preprocess`",
                path.display()
            )
        })?
        .len();
    if bytes != shard.bytes {
        bail!(
            "{}: {bytes} bytes, the manifest says {}: the file changed after `dtpipe \
             preprocess`; rerun it to rebuild the dataset",
            path.display(),
            shard.bytes
        );
    }
    Ok(path)
}

/// Checks `shards` of the dataset in `dir` (hashed in parallel).
pub fn verify_shards(dir: &Path, shards: &[&Shard]) -> Result<Verified> {
    shards.par_iter().try_for_each(|shard| {
        let path = check_listed(dir, shard)?;
        let sha = sha256_file(&path).with_context(|| format!("cannot read {}", path.display()))?;
        if sha != shard.sha256 {
            bail!(
                "{}: sha256 {} is not the manifest's {}: the file changed after `dtpipe \
                 preprocess`; rerun it to rebuild the dataset",
                path.display(),
                short_hash(&sha),
                short_hash(&shard.sha256)
            );
        }
        Ok(())
    })?;
    Ok(Verified {
        shards: shards.len(),
        bytes: shards.iter().map(|s| s.bytes).sum(),
    })
}

impl Manifest {
    /// The shards training with context `k` reads: the steps table and `windows/k=K`.
    pub fn shards_for(&self, k: usize) -> Vec<&Shard> {
        self.steps
            .shards
            .iter()
            .chain(self.windows(k).into_iter().flat_map(|w| &w.shards))
            .collect()
    }

    /// Every shard the manifest lists.
    pub fn all_shards(&self) -> Vec<&Shard> {
        self.steps
            .shards
            .iter()
            .chain(self.windows.iter().flat_map(|w| &w.shards))
            .collect()
    }
}
