//! N workers running episodes concurrently, with fault recovery.
//!
//! Each pool thread owns one worker. A job (one episode) that fails in any way — the worker
//! crashed, hung past the timeout, wrote garbage, or answered an error — is reported with the
//! worker's stderr tail, the worker is killed and replaced, and the job is re-run from scratch
//! on the fresh worker. A job that fails `max_retries + 1` times stops the whole run with its
//! last error, so a run always ends.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::channel;

use anyhow::{Context, Result, anyhow};

use crate::worker::{EnvSetup, MakeReply, Worker, WorkerConfig, WorkerError};

#[derive(Debug, Clone)]
pub struct PoolConfig {
    pub workers: usize,
    pub worker: WorkerConfig,
    pub setup: EnvSetup,
    /// Re-runs allowed per job after a failure.
    pub max_retries: usize,
}

/// Which run of which job an episode function is asked to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attempt {
    pub job: usize,
    /// 0 for the first run, 1.. for re-runs after a failure.
    pub retry: usize,
}

/// Fault counts of a pool's life.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Jobs re-run after a failure.
    pub retries: usize,
    /// Workers started to replace a failed one.
    pub restarts: usize,
}

struct Slot {
    worker: Option<Worker>,
    index: usize,
}

pub struct WorkerPool {
    config: PoolConfig,
    slots: Vec<Mutex<Slot>>,
    make: MakeReply,
    retries: AtomicUsize,
    restarts: AtomicUsize,
}

impl WorkerPool {
    /// Starts `config.workers` workers in parallel and builds the env in each.
    pub fn start(config: PoolConfig) -> Result<Self> {
        anyhow::ensure!(config.workers >= 1, "a pool needs at least one worker");
        let started: Vec<Result<(Worker, MakeReply)>> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..config.workers)
                .map(|_| s.spawn(|| start_worker(&config)))
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(anyhow!("a worker start panicked")))
                })
                .collect()
        });
        let mut slots = Vec::new();
        let mut make = None;
        for (index, result) in started.into_iter().enumerate() {
            let (worker, reply) = result.with_context(|| format!("starting env worker {index}"))?;
            make.get_or_insert(reply);
            slots.push(Mutex::new(Slot {
                worker: Some(worker),
                index,
            }));
        }
        Ok(Self {
            config,
            slots,
            make: make.expect("at least one worker"),
            retries: AtomicUsize::new(0),
            restarts: AtomicUsize::new(0),
        })
    }

    /// What `make` answered (env_args, dims) in the first worker.
    pub fn env(&self) -> &MakeReply {
        &self.make
    }

    pub fn workers(&self) -> usize {
        self.slots.len()
    }

    pub fn stats(&self) -> PoolStats {
        PoolStats {
            retries: self.retries.load(Ordering::Relaxed),
            restarts: self.restarts.load(Ordering::Relaxed),
        }
    }

    /// Process ids of the current workers (for tests that kill one from outside).
    pub fn pids(&self) -> Vec<u32> {
        self.slots
            .iter()
            .filter_map(|s| s.lock().ok()?.worker.as_ref().map(Worker::pid))
            .collect()
    }

    /// Runs jobs `0..jobs`, each through `episode` on some worker, and hands every result to
    /// `sink` on the calling thread in job order. Stops at the first error of `sink` or at the
    /// first job out of retries.
    pub fn run<T, F, S>(&self, jobs: usize, episode: F, mut sink: S) -> Result<()>
    where
        T: Send,
        F: Fn(&mut Worker, Attempt) -> Result<T> + Sync,
        S: FnMut(usize, T) -> Result<()>,
    {
        let next = AtomicUsize::new(0);
        let abort = AtomicBool::new(false);
        let failure: Mutex<Option<anyhow::Error>> = Mutex::new(None);
        let (tx, rx) = channel::<(usize, T)>();
        // The first error stops the run: every worker thread and the sink loop check `abort`.
        let fail = |e: anyhow::Error| {
            abort.store(true, Ordering::Relaxed);
            failure
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .get_or_insert(e);
        };
        std::thread::scope(|s| {
            for slot in &self.slots {
                let tx = tx.clone();
                let (next, abort, fail, episode) = (&next, &abort, &fail, &episode);
                s.spawn(move || {
                    let mut slot = slot.lock().unwrap_or_else(|e| e.into_inner());
                    while !abort.load(Ordering::Relaxed) {
                        let job = next.fetch_add(1, Ordering::Relaxed);
                        if job >= jobs {
                            break;
                        }
                        match self.run_job(&mut slot, job, episode, abort) {
                            Ok(Some(value)) => {
                                if tx.send((job, value)).is_err() {
                                    break;
                                }
                            }
                            Ok(None) => break,
                            Err(e) => {
                                fail(e);
                                break;
                            }
                        }
                    }
                });
            }
            drop(tx);
            // Results arrive in any order; hand them on in job order.
            let mut pending = BTreeMap::new();
            let mut want = 0;
            for (job, value) in rx {
                if abort.load(Ordering::Relaxed) {
                    continue;
                }
                pending.insert(job, value);
                while let Some(value) = pending.remove(&want) {
                    if let Err(e) = sink(want, value) {
                        fail(e);
                        break;
                    }
                    want += 1;
                }
            }
        });
        match failure.into_inner().unwrap_or_else(|e| e.into_inner()) {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// One job on one slot, with retries. `Ok(None)`: stopped because the run is aborting.
    fn run_job<T, F>(
        &self,
        slot: &mut Slot,
        job: usize,
        episode: &F,
        abort: &AtomicBool,
    ) -> Result<Option<T>>
    where
        F: Fn(&mut Worker, Attempt) -> Result<T>,
    {
        let mut retry = 0;
        loop {
            if abort.load(Ordering::Relaxed) {
                return Ok(None);
            }
            let outcome = match slot.worker.as_mut() {
                Some(worker) => episode(worker, Attempt { job, retry }),
                None => Err(anyhow!("no worker (the last restart failed)")),
            };
            let error = match outcome {
                Ok(value) => return Ok(Some(value)),
                Err(e) => e,
            };
            let tail = error
                .chain()
                .find_map(|c| c.downcast_ref::<WorkerError>())
                .and_then(WorkerError::stderr_tail)
                .map(str::to_owned)
                .or_else(|| slot.worker.as_ref().map(Worker::stderr_tail))
                .unwrap_or_default();
            tracing::warn!(
                "env worker {} failed on episode {job} (run {}): {error:#}{}",
                slot.index,
                retry + 1,
                if error.to_string().contains("stderr") || tail.trim().is_empty() {
                    String::new()
                } else {
                    format!("\nthe end of its stderr:\n{}", tail.trim_end())
                }
            );
            if let Some(mut worker) = slot.worker.take() {
                worker.kill();
            }
            if retry >= self.config.max_retries {
                return Err(error.context(format!(
                    "episode {job} failed {} times; giving up",
                    retry + 1
                )));
            }
            retry += 1;
            self.retries.fetch_add(1, Ordering::Relaxed);
            match start_worker(&self.config) {
                Ok((worker, _)) => {
                    self.restarts.fetch_add(1, Ordering::Relaxed);
                    tracing::info!(
                        "env worker {} restarted (pid {}); re-running episode {job}",
                        slot.index,
                        worker.pid()
                    );
                    slot.worker = Some(worker);
                }
                Err(e) => tracing::warn!("restarting env worker {} failed: {e:#}", slot.index),
            }
        }
    }

    /// Closes every worker.
    pub fn close(self) {
        for slot in self.slots {
            let slot = slot.into_inner().unwrap_or_else(|e| e.into_inner());
            if let Some(worker) = slot.worker {
                worker.close();
            }
        }
    }
}

fn start_worker(config: &PoolConfig) -> Result<(Worker, MakeReply)> {
    let mut worker = Worker::spawn(&config.worker)?;
    let reply = worker.make(&config.setup).with_context(|| {
        format!(
            "building the env ({:?}) in worker {}",
            config.setup,
            worker.pid()
        )
    })?;
    Ok((worker, reply))
}
