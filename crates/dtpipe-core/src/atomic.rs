//! Writing a file so that its destination is never half-written: every stage writes under a
//! temporary sibling name and renames it into place once complete.

use std::io;
use std::path::{Path, PathBuf};

/// `path`'s temporary sibling: hidden, tagged with the process id, keeping the extension (an
/// image encoder picks the format from it): `loss.png` → `.loss.partial-<pid>.png`, a directory
/// `out` → `.out.partial-<pid>`.
pub fn partial_path(path: &Path) -> PathBuf {
    let pid = std::process::id();
    let name = match (path.file_stem(), path.extension()) {
        (Some(stem), Some(ext)) => format!(
            ".{}.partial-{pid}.{}",
            stem.to_string_lossy(),
            ext.to_string_lossy()
        ),
        _ => format!(
            ".{}.partial-{pid}",
            path.file_name().unwrap_or_default().to_string_lossy()
        ),
    };
    path.with_file_name(name)
}

/// The process id in a temporary name [`partial_path`] made for `path` (`None` for any other
/// name).
fn partial_pid(path: &Path, candidate: &str) -> Option<u32> {
    let (stem, ext) = match (path.file_stem(), path.extension()) {
        (Some(stem), Some(ext)) => (stem.to_string_lossy(), Some(ext.to_string_lossy())),
        _ => (path.file_name()?.to_string_lossy(), None),
    };
    let rest = candidate.strip_prefix(&format!(".{stem}.partial-"))?;
    let digits = match &ext {
        Some(ext) => rest.strip_suffix(&format!(".{ext}"))?,
        None => rest,
    };
    digits.parse().ok()
}

/// Whether process `pid` is running (Linux: `/proc/<pid>` exists). Where that cannot be told,
/// every process counts as running, so nothing is removed.
fn is_running(pid: u32) -> bool {
    let proc = Path::new("/proc");
    !proc.join("self").exists() || proc.join(pid.to_string()).exists()
}

/// Removes the temporary outputs for `path` that processes no longer running left behind (a
/// killed stage's `.<name>.partial-<pid>`), and returns what it removed; those of running
/// processes, this one's included, are left alone.
pub fn remove_stale_partials(path: &Path) -> Vec<PathBuf> {
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let Ok(entries) = std::fs::read_dir(parent) else {
        return Vec::new();
    };
    let mut removed = Vec::new();
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = partial_pid(path, &name) else {
            continue;
        };
        if pid == std::process::id() || is_running(pid) {
            continue;
        }
        let stale = entry.path();
        let gone = if stale.is_dir() {
            std::fs::remove_dir_all(&stale)
        } else {
            std::fs::remove_file(&stale)
        };
        if gone.is_ok() {
            removed.push(stale);
        }
    }
    removed.sort();
    removed
}

/// `dir`'s set-aside name while a replacement is made: `out` → `.out.replaced-<pid>`.
fn set_aside_path(dir: &Path, pid: u32) -> PathBuf {
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    dir.with_file_name(format!(".{name}.replaced-{pid}"))
}

/// A directory moved aside while its replacement is built at its path, so that the old one is
/// gone only once the new one is complete ([`SetAside::commit`]) and comes back if building
/// fails ([`SetAside::restore`]) or the process dies ([`restore_stale_set_asides`]).
#[derive(Debug)]
pub struct SetAside {
    original: PathBuf,
    aside: PathBuf,
}

impl SetAside {
    /// Renames `dir` to `.<name>.replaced-<pid>` beside it, leaving its path free.
    pub fn new(dir: &Path) -> io::Result<Self> {
        let aside = set_aside_path(dir, std::process::id());
        std::fs::rename(dir, &aside).map_err(|e| with_path(e, "set aside", dir))?;
        Ok(Self {
            original: dir.to_path_buf(),
            aside,
        })
    }

    /// The replacement is complete: the old directory is deleted.
    pub fn commit(self) -> io::Result<()> {
        std::fs::remove_dir_all(&self.aside).map_err(|e| with_path(e, "remove", &self.aside))
    }

    /// The replacement failed: whatever was built at the path is deleted and the old directory
    /// put back.
    pub fn restore(self) -> io::Result<()> {
        put_back(&self.original, &self.aside)
    }
}

fn put_back(original: &Path, aside: &Path) -> io::Result<()> {
    if original.exists() {
        std::fs::remove_dir_all(original).map_err(|e| with_path(e, "remove", original))?;
    }
    std::fs::rename(aside, original).map_err(|e| with_path(e, "restore", original))
}

/// Puts back what processes no longer running had set aside for `dir` and never replaced (their
/// unfinished replacement at `dir` is deleted); returns the restored paths' set-aside names.
pub fn restore_stale_set_asides(dir: &Path) -> Vec<PathBuf> {
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    let prefix = format!(".{name}.replaced-");
    let Ok(entries) = std::fs::read_dir(parent) else {
        return Vec::new();
    };
    let mut restored = Vec::new();
    for entry in entries.flatten() {
        let file = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = file
            .strip_prefix(&prefix)
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid == std::process::id() || is_running(pid) {
            continue;
        }
        // One set-aside per dead process; if several died, the first restored wins and the
        // others are what it replaced.
        if restored.is_empty() {
            if put_back(dir, &entry.path()).is_ok() {
                restored.push(entry.path());
            }
        } else if std::fs::remove_dir_all(entry.path()).is_ok() {
            restored.push(entry.path());
        }
    }
    restored
}

fn with_path(e: io::Error, what: &str, path: &Path) -> io::Error {
    io::Error::new(e.kind(), format!("cannot {what} {}: {e}", path.display()))
}

/// Calls `write` on `path`'s temporary sibling and renames it to `path` when `write` succeeded;
/// on an error the temporary file is removed and `path` is left as it was.
pub fn replace_atomically<T, E: From<io::Error>>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<T, E>,
) -> Result<T, E> {
    let tmp = partial_path(path);
    match write(&tmp) {
        Ok(value) => match std::fs::rename(&tmp, path) {
            Ok(()) => Ok(value),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                Err(with_path(e, "rename a finished file to", path).into())
            }
        },
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Writes `bytes` to `path` atomically (see [`replace_atomically`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    replace_atomically(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|e| with_path(e, "write", tmp))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_names_are_hidden_and_keep_the_extension() {
        let pid = std::process::id();
        assert_eq!(
            partial_path(Path::new("run/loss.png")),
            PathBuf::from(format!("run/.loss.partial-{pid}.png"))
        );
        assert_eq!(
            partial_path(Path::new("data/lift-all")),
            PathBuf::from(format!("data/.lift-all.partial-{pid}"))
        );
    }

    #[test]
    fn stale_partials_of_dead_processes_are_removed_and_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("policy.onnx");
        // pid 4194305 is above Linux's pid_max limit, so no process has it.
        let dead = dir.path().join(".policy.partial-4194305.onnx");
        let mine = partial_path(&path);
        let dead_dir = dir.path().join(".policy.onnx.partial-4194305");
        let other = dir.path().join(".other.partial-4194305.onnx");
        for f in [&dead, &mine, &other] {
            std::fs::write(f, b"x").unwrap();
        }
        std::fs::create_dir(&dead_dir).unwrap();
        assert_eq!(remove_stale_partials(&path), vec![dead.clone()]);
        assert!(mine.exists() && other.exists() && !dead.exists());
        // A directory output's partial, with what it held.
        let out = dir.path().join("data");
        let a = dir.path().join(".data.partial-4194305");
        std::fs::create_dir(&a).unwrap();
        std::fs::write(a.join("manifest.json"), b"{}").unwrap();
        assert_eq!(remove_stale_partials(&out), vec![a]);
        assert!(dead_dir.exists(), "not a name made for `policy.onnx`");
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("config.json");
        write_atomic(&path, b"old").unwrap();
        let err: io::Result<()> = replace_atomically(&path, |tmp| {
            std::fs::write(tmp, b"half")?;
            Err(io::Error::other("check failed"))
        });
        assert!(err.is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
    }

    #[test]
    fn a_set_aside_directory_comes_back_unless_its_replacement_completes() {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path().join("run");
        std::fs::create_dir(&run).unwrap();
        std::fs::write(run.join("old"), b"old").unwrap();
        // Failed: the new one is deleted, the old one back.
        let aside = SetAside::new(&run).unwrap();
        assert!(!run.exists());
        std::fs::create_dir(&run).unwrap();
        std::fs::write(run.join("new"), b"new").unwrap();
        aside.restore().unwrap();
        assert!(run.join("old").exists() && !run.join("new").exists());
        // Completed: the old one is gone.
        let aside = SetAside::new(&run).unwrap();
        std::fs::create_dir(&run).unwrap();
        std::fs::write(run.join("new"), b"new").unwrap();
        aside.commit().unwrap();
        assert!(run.join("new").exists() && !run.join("old").exists());
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);
        // A dead process's set-aside is put back over its unfinished replacement; a live
        // one's is left alone.
        let dead = tmp.path().join(".run.replaced-4194305");
        std::fs::create_dir(&dead).unwrap();
        std::fs::write(dead.join("old"), b"old").unwrap();
        let live = set_aside_path(&run, std::process::id());
        std::fs::create_dir(&live).unwrap();
        assert_eq!(restore_stale_set_asides(&run), vec![dead.clone()]);
        assert!(run.join("old").exists() && !run.join("new").exists());
        assert!(live.exists() && !dead.exists());
    }
}
