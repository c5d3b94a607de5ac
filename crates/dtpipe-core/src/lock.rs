//! One writer per run directory, across processes.
//!
//! Two processes training into the same run directory destroy each other's work: a second
//! `dtpipe train --overwrite` sets aside the directory the first is still writing, and two
//! `--resume`s interleave their metrics and checkpoints. Nothing in-process can see the other
//! process, so a trainer holds an advisory lock on a file beside the run for as long as it runs
//! (`RUN.lock`: beside, not inside, because an overwrite renames the directory). The lock is the
//! operating system's (`flock` on Unix), so it goes away with the process however that ends; the
//! holder removes the file when it lets go, and a file left by a killed process is unlocked and
//! taken over by the next trainer. [`RunLock::holder`] asks whether a run is held without taking
//! it over, so a runner can leave that run alone and go on with others.
//!
//! A trainer's hold covers one `dtpipe train`; an experiment runner trains a run in segments and
//! evaluates between them, so it holds a second lock ([`Role::Experiment`], `RUN.experiment.lock`)
//! for all of its work on the run, and another runner leaves a run held by either.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{self, Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// How long [`RunLock::acquire`] retries a held lock before refusing: long enough to outlast a
/// [`RunLock::holder`] probe (which holds it shared for an instant), far shorter than any
/// training.
const PROBE_GRACE: Duration = Duration::from_millis(200);

/// Who holds a run: the trainer writing it, or the experiment runner working on it (training,
/// evaluating, carrying).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Trainer,
    Experiment,
}

impl Role {
    fn suffix(self) -> &'static str {
        match self {
            Role::Trainer => ".lock",
            Role::Experiment => ".experiment.lock",
        }
    }

    /// What the holder is doing to the run, up to the holder, for messages ("being trained
    /// by" another process).
    pub fn doing(self) -> &'static str {
        match self {
            Role::Trainer => "being trained by",
            Role::Experiment => "being worked on by a `dtpipe experiment` in",
        }
    }
}

/// The trainer's lock file of the run directory `run`: `RUN.lock` beside it.
pub fn lock_path(run: &Path) -> PathBuf {
    lock_path_of(run, Role::Trainer)
}

/// The lock file of `run` for `role`: `RUN.lock` (trainer), `RUN.experiment.lock` (runner).
pub fn lock_path_of(run: &Path, role: Role) -> PathBuf {
    let mut name = run
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_else(|| ".".into());
    name.push(role.suffix());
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

/// Who holds a run's lock, as its holder wrote it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Holder {
    /// The holder's process id; `None` when it has not written it yet.
    pub pid: Option<u32>,
    /// The lock file.
    pub path: PathBuf,
    /// Which of the run's locks it holds.
    pub role: Role,
}

impl std::fmt::Display for Holder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.pid {
            Some(pid) => write!(f, "another process (pid {pid})"),
            None => write!(f, "another process"),
        }
    }
}

fn read_holder(path: &Path, role: Role, file: &mut File) -> Holder {
    let mut text = String::new();
    let _ = file.rewind();
    let _ = file.read_to_string(&mut text);
    Holder {
        pid: text.trim().parse().ok(),
        path: path.to_path_buf(),
        role,
    }
}

fn busy(run: &Path, holder: &Holder) -> io::Error {
    io::Error::new(
        io::ErrorKind::WouldBlock,
        format!(
            "{} is {} {holder}, which holds {}; wait for it to finish or stop it first",
            run.display(),
            holder.role.doing(),
            holder.path.display()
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
    /// Takes the trainer's lock of `run` without waiting, or fails naming the lock file and the
    /// process that holds it (its id is written into the file by the holder).
    pub fn acquire(run: &Path) -> io::Result<RunLock> {
        Self::acquire_as(run, Role::Trainer)
    }

    /// [`RunLock::acquire`] for `role`; a refusal is [`io::ErrorKind::WouldBlock`].
    pub fn acquire_as(run: &Path, role: Role) -> io::Result<RunLock> {
        let path = lock_path_of(run, role);
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)?;
        }
        let started = std::time::Instant::now();
        loop {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) if started.elapsed() < PROBE_GRACE => {
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                }
                Err(TryLockError::WouldBlock) => {
                    return Err(busy(run, &read_holder(&path, role, &mut file)));
                }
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

    /// Whether another holder has the `role` lock of `run` now, without taking it: `Some` names
    /// it while it is held. Creates nothing; a lock file left by a killed process counts as free.
    pub fn holder(run: &Path, role: Role) -> io::Result<Option<Holder>> {
        let path = lock_path_of(run, role);
        let mut file = match File::open(&path) {
            Ok(file) => file,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e),
        };
        match file.try_lock_shared() {
            Ok(()) => {
                file.unlock()?;
                Ok(None)
            }
            Err(TryLockError::WouldBlock) => Ok(Some(read_holder(&path, role, &mut file))),
            Err(TryLockError::Error(e)) => Err(e),
        }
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

    #[test]
    fn a_probe_names_the_holder_and_takes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("runs").join("dt-3-s0");
        assert_eq!(RunLock::holder(&run, Role::Trainer).unwrap(), None);
        assert!(!dir.path().join("runs").exists(), "a probe creates nothing");
        let held = RunLock::acquire(&run).unwrap();
        let holder = RunLock::holder(&run, Role::Trainer).unwrap().expect("held");
        assert_eq!(holder.pid, Some(std::process::id()));
        assert_eq!(holder.path, lock_path(&run));
        assert_eq!(
            holder.to_string(),
            format!("another process (pid {})", std::process::id())
        );
        // The probe left the holder its lock.
        assert_eq!(
            RunLock::acquire(&run).unwrap_err().kind(),
            io::ErrorKind::WouldBlock
        );
        drop(held);
        assert_eq!(RunLock::holder(&run, Role::Trainer).unwrap(), None);
        // A killed holder's file holds no lock.
        std::fs::write(lock_path(&run), "12345").unwrap();
        assert_eq!(RunLock::holder(&run, Role::Trainer).unwrap(), None);
    }

    #[test]
    fn a_trainer_starting_during_a_probe_is_not_refused() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("dt-3-s0");
        std::fs::write(lock_path(&run), "").unwrap();
        // What a probe does, held far longer than a probe holds it.
        let probe = File::open(lock_path(&run)).unwrap();
        probe.try_lock_shared().unwrap();
        let release = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            probe.unlock().unwrap();
        });
        let lock = RunLock::acquire(&run).unwrap();
        release.join().unwrap();
        assert_eq!(
            std::fs::read_to_string(lock.path()).unwrap(),
            std::process::id().to_string()
        );
    }

    #[test]
    fn a_runner_and_its_trainer_hold_the_two_locks_of_one_run() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("dt-3-s0");
        let runner = RunLock::acquire_as(&run, Role::Experiment).unwrap();
        assert_eq!(runner.path(), dir.path().join("dt-3-s0.experiment.lock"));
        // Its own trainer is not refused; another runner is.
        let trainer = RunLock::acquire(&run).unwrap();
        let err = RunLock::acquire_as(&run, Role::Experiment).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::WouldBlock);
        assert!(
            err.to_string()
                .contains("dt-3-s0 is being worked on by a `dtpipe experiment` in another process"),
            "{err}"
        );
        let holder = RunLock::holder(&run, Role::Experiment).unwrap().unwrap();
        assert_eq!(holder.role, Role::Experiment);
        drop(trainer);
        assert_eq!(RunLock::holder(&run, Role::Trainer).unwrap(), None);
        assert!(RunLock::holder(&run, Role::Experiment).unwrap().is_some());
        drop(runner);
        assert_eq!(RunLock::holder(&run, Role::Experiment).unwrap(), None);
    }
}
