//! One writer per run directory, across processes.
//!
//! Two processes training into the same run directory destroy each other's work: a second
//! `dtpipe train --overwrite` sets aside the directory the first is still writing, and two
//! `--resume`s interleave their metrics and checkpoints. Nothing in-process can see the other
//! process, so a trainer holds an advisory lock on a file beside the run for as long as it runs
//! (`RUN.lock`: beside, not inside, because an overwrite renames the directory). The lock is the
//! operating system's (`flock` on Unix), so it goes away with the process however that ends; the
//! holder removes the file when it lets go, and a file left by a killed process is unlocked and
//! taken over by the next trainer.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{self, Read, Seek, Write};
use std::path::{Path, PathBuf};

/// The lock file of the run directory `run`: `RUN.lock` beside it.
pub fn lock_path(run: &Path) -> PathBuf {
    let mut name = run
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_else(|| ".".into());
    name.push(".lock");
    run.with_file_name(name)
}

/// An exclusive hold on a run directory; released when dropped (or when the process ends).
#[derive(Debug)]
pub struct RunLock {
    file: File,
    path: PathBuf,
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Removed while still held, so no one takes a lock on it in between.
        let _ = std::fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}

fn busy(run: &Path, path: &Path, file: &mut File) -> io::Error {
    let mut holder = String::new();
    let _ = file.read_to_string(&mut holder);
    let holder = holder.trim();
    let who = if holder.is_empty() {
        "another process".to_string()
    } else {
        format!("another process (pid {holder})")
    };
    io::Error::new(
        io::ErrorKind::WouldBlock,
        format!(
            "{} is being trained by {who}, which holds {}; wait for it to finish or stop it \
             first",
            run.display(),
            path.display()
        ),
    )
}

#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_file: &File, path: &Path) -> bool {
    path.exists()
}

impl RunLock {
    /// Takes the lock of `run` without waiting, or fails naming the lock file and the process
    /// that holds it (its id is written into the file by the holder).
    pub fn acquire(run: &Path) -> io::Result<RunLock> {
        let path = lock_path(run);
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)?;
        }
        loop {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) => return Err(busy(run, &path, &mut file)),
                Err(TryLockError::Error(e)) => return Err(e),
            }
            // A holder that let go removed the file after this one opened it: the lock taken is
            // on a file no one else will open, so take the one now at the path instead.
            if !same_file(&file, &path) {
                continue;
            }
            file.set_len(0)?;
            file.rewind()?;
            write!(file, "{}", std::process::id())?;
            file.flush()?;
            return Ok(RunLock { file, path });
        }
    }

    /// The lock file held.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lock_file_sits_beside_the_run() {
        assert_eq!(
            lock_path(Path::new("w/runs/dt-3-s0")),
            Path::new("w/runs/dt-3-s0.lock")
        );
        assert_eq!(lock_path(Path::new("run")), Path::new("run.lock"));
    }

    #[test]
    fn a_second_holder_is_refused_until_the_first_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("runs").join("dt-3-s0");
        let first = RunLock::acquire(&run).unwrap();
        assert_eq!(
            std::fs::read_to_string(first.path()).unwrap(),
            std::process::id().to_string()
        );
        // A second open file description is a second holder, as another process would be.
        let err = RunLock::acquire(&run).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::WouldBlock);
        let message = err.to_string();
        assert!(message.contains("dt-3-s0 is being trained by another process (pid "));
        assert!(message.contains("dt-3-s0.lock"));
        drop(first);
        assert!(
            !lock_path(&run).exists(),
            "the holder removes its lock file"
        );
        let again = RunLock::acquire(&run).unwrap();
        assert_eq!(again.path(), lock_path(&run));
        drop(again);

        // A file left by a process that was killed holds no lock: the next trainer takes it.
        std::fs::write(lock_path(&run), "12345").unwrap();
        let after_a_kill = RunLock::acquire(&run).unwrap();
        assert_eq!(
            std::fs::read_to_string(after_a_kill.path()).unwrap(),
            std::process::id().to_string()
        );
    }
}
