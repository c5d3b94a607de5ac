//! Which Python runs the env workers.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};

/// What to tell a user whose simulator venv is missing or broken.
pub const SETUP_HINT: &str =
    "make the simulator venv by running `bash scripts/setup.sh` in the dtpipe checkout";

/// The venv Python inside a checkout.
const VENV_PYTHON: &str = ".venv/bin/python";

/// Picks the Python for env workers: `explicit` (`--python`), else `$DTPIPE_PYTHON`, else the
/// set-up's venv (`<repo>/.venv/bin/python`), looked for in the ancestors of the running
/// executable and then of the current directory. Only checks that the file exists; a Python
/// that cannot run the worker is reported when a worker starts.
pub fn find_python(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(path) = explicit {
        return check(path, "--python");
    }
    if let Some(value) = std::env::var_os("DTPIPE_PYTHON").filter(|v| !v.is_empty()) {
        return check(Path::new(&value), "DTPIPE_PYTHON");
    }
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    if let Ok(dir) = std::env::current_dir() {
        roots.extend(dir.ancestors().map(Path::to_path_buf));
    }
    let mut dangling = None;
    for root in &roots {
        let candidate = root.join(VENV_PYTHON);
        if candidate.is_file() {
            return Ok(candidate);
        }
        // A `.venv` link whose target is gone (a cleaned cache) is a broken venv, not a missing one.
        if dangling.is_none() && root.join(".venv").symlink_metadata().is_ok() {
            dangling = Some(root.join(".venv"));
        }
    }
    match dangling {
        Some(venv) => bail!(
            "the simulator venv {} is broken (no working bin/python); {SETUP_HINT}, \
             or pass --python / set DTPIPE_PYTHON",
            venv.display()
        ),
        None => bail!(
            "no simulator Python found (no {VENV_PYTHON} above the dtpipe executable or the \
             current directory); {SETUP_HINT}, or pass --python / set DTPIPE_PYTHON"
        ),
    }
}

fn check(path: &Path, source: &str) -> Result<PathBuf> {
    if path.is_file() {
        Ok(path.to_path_buf())
    } else {
        bail!(
            "{source} names {}, which is not a file; {SETUP_HINT}",
            path.display()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_python_must_exist() {
        let err = find_python(Some(Path::new("/nonexistent/bin/python")))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("--python") && err.contains("scripts/setup.sh"),
            "{err}"
        );
        let dir = tempfile::tempdir().unwrap();
        let py = dir.path().join("python");
        std::fs::write(&py, "").unwrap();
        assert_eq!(find_python(Some(&py)).unwrap(), py);
    }
}
