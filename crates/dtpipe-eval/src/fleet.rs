//! N env workers, each driven from its own thread, so that one step of every live episode runs
//! concurrently.
//!
//! A slot is one thread and the worker process it owns. Requests go to a slot's thread; every
//! reply comes back on one shared channel, tagged with its slot, so the evaluation loop can
//! wait for a lockstep round of steps while resets (ten times slower than a step) arrive when
//! they are done. A request that fails in any way kills the slot's worker; the failure goes
//! back to the loop, which decides whether to re-run the episode, and the slot starts a fresh
//! worker at once (or, if that fails, with its next request).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use dtpipe_envs::{EnvSetup, Info, MakeReply, Obs, ObservedStep, Worker, WorkerConfig};

/// A fault to inject, for tests of the recovery path: before step `step` (0-based) of job
/// `job`'s first run, the worker is told to crash or hang.
#[cfg(feature = "fault-injection")]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InjectedFault {
    pub job: usize,
    pub step: usize,
    pub kind: FaultKind,
}

#[cfg(feature = "fault-injection")]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// The worker exits without answering.
    Crash,
    /// The worker never answers (caught by the worker timeout).
    Hang,
}

/// The faults an evaluation injects: none, unless built with the `fault-injection` feature
/// (tests of the recovery path) and made with [`FaultPlan::new`].
#[derive(Debug, Clone, Default)]
pub struct FaultPlan {
    #[cfg(feature = "fault-injection")]
    faults: Vec<InjectedFault>,
}

#[cfg(feature = "fault-injection")]
impl FaultPlan {
    pub fn new(faults: Vec<InjectedFault>) -> Self {
        Self { faults }
    }
}

#[derive(Debug, Clone)]
pub struct FleetConfig {
    pub workers: usize,
    pub worker: WorkerConfig,
    pub setup: EnvSetup,
    pub faults: FaultPlan,
}

enum Request {
    Reset {
        job: usize,
        seed: u64,
    },
    Step {
        job: usize,
        step: usize,
        action: Vec<f64>,
    },
}

/// What a slot's request produced.
pub enum Event {
    /// A fresh episode's first observation, and the task facts a scripted controller needs.
    Reset { obs: Obs, info: Box<Info> },
    /// A step's reply, without the state and gripper ramp an evaluation does not use.
    Step(ObservedStep),
}

pub struct Reply {
    pub slot: usize,
    pub job: usize,
    pub outcome: Result<Event>,
}

struct Slot {
    requests: Option<Sender<Request>>,
    thread: Option<JoinHandle<()>>,
}

/// The running workers.
pub struct Fleet {
    slots: Vec<Slot>,
    replies: Receiver<Reply>,
    make: MakeReply,
    restarts: Arc<AtomicUsize>,
}

impl Fleet {
    /// Starts every worker (in parallel) and builds its env; fails if any cannot start.
    pub fn start(config: FleetConfig) -> Result<Self> {
        anyhow::ensure!(
            config.workers >= 1,
            "an evaluation needs at least one worker"
        );
        let config = Arc::new(config);
        let faults = Arc::new(Mutex::new(config.faults.clone()));
        let restarts = Arc::new(AtomicUsize::new(0));
        let (reply_tx, replies) = channel();
        let (ready_tx, ready_rx) = channel();
        let mut slots = Vec::with_capacity(config.workers);
        for index in 0..config.workers {
            let (tx, rx) = channel();
            let ctx = SlotThread {
                index,
                config: Arc::clone(&config),
                faults: Arc::clone(&faults),
                restarts: Arc::clone(&restarts),
                replies: reply_tx.clone(),
            };
            let ready_tx = ready_tx.clone();
            let thread = std::thread::Builder::new()
                .name(format!("env-slot-{index}"))
                .spawn(move || ctx.run(rx, ready_tx))
                .context("spawning an env slot thread")?;
            slots.push(Slot {
                requests: Some(tx),
                thread: Some(thread),
            });
        }
        drop(ready_tx);
        let mut started: Vec<(usize, Result<MakeReply>)> = ready_rx.iter().collect();
        started.sort_by_key(|(i, _)| *i);
        let mut make = None;
        let mut fleet_error = None;
        for (index, result) in started {
            match result {
                Ok(reply) => {
                    make.get_or_insert(reply);
                }
                Err(e) => {
                    fleet_error.get_or_insert(e.context(format!("starting env worker {index}")));
                }
            }
        }
        let fleet = Self {
            slots,
            replies,
            make: make.unwrap_or_else(|| MakeReply {
                env_args: serde_json::Value::Null,
                action_dim: 0,
                obs_keys: Default::default(),
                state_dim: 0,
            }),
            restarts,
        };
        match fleet_error {
            Some(e) => Err(e),
            None => Ok(fleet),
        }
    }

    /// `make`'s answer from the first worker: the env's `env_args`, obs keys and action dim.
    pub fn env(&self) -> &MakeReply {
        &self.make
    }

    pub fn workers(&self) -> usize {
        self.slots.len()
    }

    /// Workers started to replace a failed one.
    pub fn restarts(&self) -> usize {
        self.restarts.load(Ordering::Relaxed)
    }

    fn send(&self, slot: usize, request: Request) -> Result<()> {
        self.slots[slot]
            .requests
            .as_ref()
            .and_then(|tx| tx.send(request).ok())
            .ok_or_else(|| anyhow!("env slot {slot} has stopped"))
    }

    /// Starts job `job`'s episode from env seed `seed` on `slot`.
    pub fn reset(&self, slot: usize, job: usize, seed: u64) -> Result<()> {
        self.send(slot, Request::Reset { job, seed })
    }

    /// Sends step `step` of job `job`'s episode to `slot`.
    pub fn step(&self, slot: usize, job: usize, step: usize, action: Vec<f64>) -> Result<()> {
        self.send(slot, Request::Step { job, step, action })
    }

    /// The next reply, waiting at most `timeout` (`None`: nothing arrived).
    pub fn recv(&self, timeout: Duration) -> Result<Option<Reply>> {
        match self.replies.recv_timeout(timeout) {
            Ok(reply) => Ok(Some(reply)),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Err(anyhow!("every env slot has stopped")),
        }
    }

    /// A reply that has already arrived, without waiting.
    pub fn try_recv(&self) -> Option<Reply> {
        self.replies.try_recv().ok()
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        // Closing the request channels ends each slot's loop; the slot then closes its worker.
        for slot in &mut self.slots {
            slot.requests.take();
        }
        for slot in &mut self.slots {
            if let Some(thread) = slot.thread.take() {
                let _ = thread.join();
            }
        }
    }
}

struct SlotThread {
    index: usize,
    config: Arc<FleetConfig>,
    #[cfg_attr(not(feature = "fault-injection"), allow(dead_code))]
    faults: Arc<Mutex<FaultPlan>>,
    restarts: Arc<AtomicUsize>,
    replies: Sender<Reply>,
}

impl SlotThread {
    fn start_worker(&self) -> Result<(Worker, MakeReply)> {
        let mut worker = Worker::spawn(&self.config.worker)?;
        let reply = worker
            .make(&self.config.setup)
            .with_context(|| format!("building the env in worker {}", worker.pid()))?;
        Ok((worker, reply))
    }

    /// Takes the fault planned for this step of this job, if any (each fires once), and makes
    /// the worker crash or hang with it.
    #[cfg(feature = "fault-injection")]
    fn inject(&self, w: &mut Worker, job: usize, step: usize) -> Option<anyhow::Error> {
        let mut plan = self.faults.lock().unwrap_or_else(|e| e.into_inner());
        let i = plan
            .faults
            .iter()
            .position(|f| f.job == job && f.step == step)?;
        let injected = match plan.faults.remove(i).kind {
            FaultKind::Crash => w.crash().err(),
            FaultKind::Hang => w.hang().err(),
        };
        injected.map(|e| anyhow::Error::from(e).context("injected fault"))
    }

    #[cfg(not(feature = "fault-injection"))]
    fn inject(&self, _: &mut Worker, _: usize, _: usize) -> Option<anyhow::Error> {
        None
    }

    fn run(self, requests: Receiver<Request>, ready: Sender<(usize, Result<MakeReply>)>) {
        let mut worker = match self.start_worker() {
            Ok((worker, make)) => {
                let _ = ready.send((self.index, Ok(make)));
                Some(worker)
            }
            Err(e) => {
                let _ = ready.send((self.index, Err(e)));
                return;
            }
        };
        drop(ready);
        for request in requests {
            let job = match &request {
                Request::Reset { job, .. } | Request::Step { job, .. } => *job,
            };
            if worker.is_none() {
                match self.start_worker() {
                    Ok((w, _)) => {
                        self.restarts.fetch_add(1, Ordering::Relaxed);
                        tracing::info!("env worker {} restarted (pid {})", self.index, w.pid());
                        worker = Some(w);
                    }
                    Err(e) => {
                        let outcome =
                            Err(e.context(format!("restarting env worker {}", self.index)));
                        if self
                            .replies
                            .send(Reply {
                                slot: self.index,
                                job,
                                outcome,
                            })
                            .is_err()
                        {
                            return;
                        }
                        continue;
                    }
                }
            }
            let w = worker.as_mut().expect("a worker was just started");
            let outcome = match request {
                Request::Reset { seed, .. } => reset(w, seed),
                Request::Step { step, action, .. } => match self.inject(w, job, step) {
                    Some(e) => Err(e),
                    None => w
                        .step_observed(&action)
                        .map(Event::Step)
                        .map_err(anyhow::Error::from),
                },
            };
            let outcome = match outcome {
                Ok(event) => Ok(event),
                Err(e) => {
                    // Whatever went wrong, the process is not trusted again: a fresh worker
                    // serves this slot's next request.
                    if let Some(mut w) = worker.take() {
                        w.kill();
                    }
                    Err(e.context(format!("env worker {} (job {job})", self.index)))
                }
            };
            let failed = outcome.is_err();
            if self
                .replies
                .send(Reply {
                    slot: self.index,
                    job,
                    outcome,
                })
                .is_err()
            {
                break;
            }
            // Start the replacement at once, while the loop re-plans (a later request retries
            // if this start fails).
            if failed {
                match self.start_worker() {
                    Ok((w, _)) => {
                        self.restarts.fetch_add(1, Ordering::Relaxed);
                        tracing::info!("env worker {} restarted (pid {})", self.index, w.pid());
                        worker = Some(w);
                    }
                    Err(e) => tracing::warn!("restarting env worker {} failed: {e:#}", self.index),
                }
            }
        }
        if let Some(w) = worker {
            w.close();
        }
    }
}

fn reset(worker: &mut Worker, seed: u64) -> Result<Event> {
    let obs = worker.reset_observed(seed)?;
    let info = worker.info()?;
    Ok(Event::Reset {
        obs,
        info: Box::new(info),
    })
}
