use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// An output directory built under a temporary name beside its destination and renamed into place
/// by [`commit`](Self::commit). Dropped uncommitted (an error, a panic), it removes itself, so the
/// destination is never half-written; an existing destination is only replaced once the new one
/// is complete.
pub struct OutputDir {
    dest: PathBuf,
    temp: PathBuf,
    committed: bool,
    stale_removed: Vec<PathBuf>,
}

impl OutputDir {
    pub fn create(dest: &Path, overwrite: bool) -> Result<Self> {
        if dest.exists() && !overwrite {
            bail!(
                "output {} already exists (pass --overwrite to replace it)",
                dest.display()
            );
        }
        dest.file_name()
            .with_context(|| format!("output {} has no file name", dest.display()))?;
        let parent = match dest.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
        // What a killed earlier run left (its process is gone); a running one's is kept.
        let stale_removed = dtpipe_core::remove_stale_partials(dest);
        let temp = dtpipe_core::partial_path(&parent.join(dest.file_name().expect("checked")));
        if temp.exists() {
            std::fs::remove_dir_all(&temp)
                .with_context(|| format!("cannot clear {}", temp.display()))?;
        }
        std::fs::create_dir(&temp).with_context(|| format!("cannot create {}", temp.display()))?;
        Ok(Self {
            dest: dest.to_path_buf(),
            temp,
            committed: false,
            stale_removed,
        })
    }

    /// The temporary outputs of dead processes that [`Self::create`] removed.
    pub fn stale_removed(&self) -> &[PathBuf] {
        &self.stale_removed
    }

    /// Where to write while building.
    pub fn path(&self) -> &Path {
        &self.temp
    }

    pub fn commit(mut self) -> Result<PathBuf> {
        let old = self.temp.with_extension("old");
        let replacing = self.dest.exists();
        if replacing {
            std::fs::rename(&self.dest, &old)
                .with_context(|| format!("cannot move the old {} aside", self.dest.display()))?;
        }
        if let Err(e) = std::fs::rename(&self.temp, &self.dest) {
            if replacing {
                let _ = std::fs::rename(&old, &self.dest);
            }
            return Err(e).with_context(|| {
                format!("cannot move the finished output to {}", self.dest.display())
            });
        }
        self.committed = true;
        if replacing {
            std::fs::remove_dir_all(&old)
                .with_context(|| format!("cannot remove {}", old.display()))?;
        }
        Ok(self.dest.clone())
    }
}

impl Drop for OutputDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.temp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uncommitted_output_leaves_nothing_and_commit_replaces() {
        let tmp = tempfile::tempdir().unwrap();
        let dest = tmp.path().join("out");
        {
            let out = OutputDir::create(&dest, false).unwrap();
            std::fs::write(out.path().join("x"), "1").unwrap();
        }
        assert!(!dest.exists());
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);

        let out = OutputDir::create(&dest, false).unwrap();
        std::fs::write(out.path().join("x"), "1").unwrap();
        out.commit().unwrap();
        assert!(
            OutputDir::create(&dest, false).is_err(),
            "existing output must be refused"
        );

        let out = OutputDir::create(&dest, true).unwrap();
        assert_eq!(
            std::fs::read_to_string(dest.join("x")).unwrap(),
            "1",
            "old output kept until commit"
        );
        std::fs::write(out.path().join("x"), "2").unwrap();
        out.commit().unwrap();
        assert_eq!(std::fs::read_to_string(dest.join("x")).unwrap(), "2");
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);
    }
}
