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
}
