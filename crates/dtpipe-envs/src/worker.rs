//! One env worker process and a typed client for its ops.

use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::{Value, json};

use crate::frame::{Frame, read_frame, write_frame};
use crate::python::SETUP_HINT;

/// Observations: robomimic key → flat values.
pub type Obs = BTreeMap<String, Vec<f64>>;

/// Lines of a worker's stderr kept for error reports.
const STDERR_TAIL_LINES: usize = 40;
/// Bytes kept per stderr line.
const STDERR_LINE_BYTES: usize = 400;

/// How to start workers.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    pub python: PathBuf,
    /// Longest wait for one response (step, reset, ...).
    pub timeout: Duration,
    /// Longest wait for the first `ping` and for `make` (imports robosuite, builds the env).
    pub startup_timeout: Duration,
}

impl WorkerConfig {
    pub fn new(python: PathBuf) -> Self {
        Self {
            python,
            timeout: Duration::from_secs(60),
            startup_timeout: Duration::from_secs(180),
        }
    }
}

/// What a worker should build with `make`.
#[derive(Debug, Clone)]
pub enum EnvSetup {
    /// `lift` or `can`: robomimic's low-dim setup.
    Task(String),
    /// An `env_args` object as stored in a robomimic file.
    EnvArgs(Value),
}

/// Why a request failed. Every variant but [`WorkerError::Remote`] means the worker process is
/// unusable and must be replaced.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("worker {pid} exited ({status}) during '{op}'{}", tail_text(.stderr_tail))]
    Exited {
        pid: u32,
        op: String,
        status: String,
        stderr_tail: String,
    },
    #[error("worker {pid} gave no answer to '{op}' within {secs:.1} s{}", tail_text(.stderr_tail))]
    Timeout {
        pid: u32,
        op: String,
        secs: f64,
        stderr_tail: String,
    },
    #[error("worker {pid} wrote garbage answering '{op}': {detail}{}", tail_text(.stderr_tail))]
    Garbage {
        pid: u32,
        op: String,
        detail: String,
        stderr_tail: String,
    },
    #[error("worker {pid} cannot be used: {detail}")]
    Broken { pid: u32, detail: String },
    #[error("'{op}' failed in the worker: {message}")]
    Remote { op: String, message: String },
}

fn tail_text(tail: &str) -> String {
    if tail.trim().is_empty() {
        "; its stderr was empty".into()
    } else {
        format!("; the end of its stderr:\n{}", tail.trim_end())
    }
}

impl WorkerError {
    /// The worker's last stderr lines, for the faults that have them.
    pub fn stderr_tail(&self) -> Option<&str> {
        match self {
            WorkerError::Exited { stderr_tail, .. }
            | WorkerError::Timeout { stderr_tail, .. }
            | WorkerError::Garbage { stderr_tail, .. } => Some(stderr_tail),
            _ => None,
        }
    }
}

/// `make`'s answer.
#[derive(Debug, Clone)]
pub struct MakeReply {
    /// Exactly as the worker sent them, key order included.
    pub env_args: serde_json::Value,
    pub action_dim: usize,
    pub obs_keys: BTreeMap<String, usize>,
    pub state_dim: usize,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ResetReply {
    pub obs: Obs,
    pub state: Vec<f64>,
    pub model_xml: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct StepReply {
    pub obs: Obs,
    pub reward: f64,
    pub success: bool,
    pub done: bool,
    pub state: Vec<f64>,
    pub gripper_action: Vec<f64>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ObjectEntry {
    pub name: String,
    pub offset: usize,
    pub dim: usize,
}

/// `info`'s answer: the task facts a scripted controller may use.
#[derive(Debug, Clone, Deserialize)]
pub struct Info {
    pub env_name: String,
    pub task: Option<String>,
    pub timestep: u64,
    pub control_freq: f64,
    pub gripper_speed: f64,
    pub gripper_action: Vec<f64>,
    pub object_layout: Vec<ObjectEntry>,
    /// Sizes of qpos and qvel in the flattened state `[time, qpos, qvel]`.
    pub nq: usize,
    pub nv: usize,
    /// `[start, end)` ranges in qvel of each free joint (a loose object's 6 velocities).
    pub free_joint_qvel: Vec<[usize; 2]>,
    #[serde(default)]
    pub table_height: Option<f64>,
    #[serde(default)]
    pub target_bin_pos: Option<Vec<f64>>,
}

impl Info {
    /// Where observable `name` sits inside `obs["object"]`.
    pub fn object_slice(&self, name: &str) -> Option<std::ops::Range<usize>> {
        self.object_layout
            .iter()
            .find(|e| e.name == name)
            .map(|e| e.offset..e.offset + e.dim)
    }
}

/// `reset_to`'s request.
#[derive(Debug, Clone, Default)]
pub struct ResetTo<'a> {
    pub state: &'a [f64],
    pub model_xml: Option<&'a str>,
    pub initial_state: Option<&'a [f64]>,
    pub gripper_action: Option<&'a [f64]>,
}

/// What the stderr thread has taken in so far.
#[derive(Default)]
struct StderrTail {
    /// The last [`STDERR_TAIL_LINES`] lines.
    lines: VecDeque<String>,
    /// Lines read in all.
    total: usize,
    /// The worker closed its stderr.
    eof: bool,
}

/// A running worker process.
pub struct Worker {
    child: Child,
    stdin: Option<ChildStdin>,
    responses: Receiver<Frame>,
    stderr: Arc<Mutex<StderrTail>>,
    timeout: Duration,
    startup_timeout: Duration,
    broken: Option<String>,
}

impl Worker {
    /// Starts `python -m dtpipe_sim.worker` and checks it answers `ping`.
    pub fn spawn(config: &WorkerConfig) -> anyhow::Result<Self> {
        let mut command = Command::new(&config.python);
        command
            .args(["-m", "dtpipe_sim.worker"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if std::env::var_os("MUJOCO_GL").is_none() {
            command.env("MUJOCO_GL", "disable");
        }
        // Its own process group: a Ctrl-C at the terminal reaches dtpipe, which winds down and
        // closes its workers, rather than killing every worker mid-request.
        #[cfg(unix)]
        std::os::unix::process::CommandExt::process_group(&mut command, 0);
        let mut child = command.spawn().map_err(|e| {
            anyhow::anyhow!(
                "cannot start the env worker with {}: {e}; {SETUP_HINT}",
                config.python.display()
            )
        })?;
        let stdin = child.stdin.take();
        let mut stdout = child.stdout.take().expect("stdout is piped");
        let stderr_pipe = child.stderr.take().expect("stderr is piped");
        let (tx, responses) = channel();
        std::thread::Builder::new()
            .name(format!("worker-{}-stdout", child.id()))
            .spawn(move || {
                loop {
                    let frame = read_frame(&mut stdout);
                    let last = !matches!(frame, Frame::Payload(_));
                    if tx.send(frame).is_err() || last {
                        return;
                    }
                }
            })
            .expect("spawning a thread");
        let stderr = Arc::new(Mutex::new(StderrTail::default()));
        let tail = Arc::clone(&stderr);
        let pid = child.id();
        std::thread::Builder::new()
            .name(format!("worker-{pid}-stderr"))
            .spawn(move || {
                let mut reader = BufReader::new(stderr_pipe);
                let mut line = Vec::new();
                while reader.read_until(b'\n', &mut line).unwrap_or(0) > 0 {
                    let mut text = String::from_utf8_lossy(&line).trim_end().to_owned();
                    if text.len() > STDERR_LINE_BYTES {
                        let mut cut = STDERR_LINE_BYTES;
                        while !text.is_char_boundary(cut) {
                            cut -= 1;
                        }
                        text.truncate(cut);
                        text.push('…');
                    }
                    tracing::trace!("worker {pid}: {text}");
                    let mut tail = tail.lock().unwrap_or_else(|e| e.into_inner());
                    if tail.lines.len() == STDERR_TAIL_LINES {
                        tail.lines.pop_front();
                    }
                    tail.lines.push_back(text);
                    tail.total += 1;
                    line.clear();
                }
                tail.lock().unwrap_or_else(|e| e.into_inner()).eof = true;
            })
            .expect("spawning a thread");
        let mut worker = Self {
            child,
            stdin,
            responses,
            stderr,
            timeout: config.timeout,
            startup_timeout: config.startup_timeout,
            broken: None,
        };
        let protocol = worker
            .call_with("ping", json!({"op": "ping"}), worker.startup_timeout)
            .map_err(|e| {
                anyhow::anyhow!(
                    "the env worker ({} -m dtpipe_sim.worker) did not start: {e}\n\
                     If the venv is missing or broken, {SETUP_HINT}",
                    config.python.display()
                )
            })?;
        if protocol.get("protocol").and_then(Value::as_u64) != Some(1) {
            anyhow::bail!(
                "the env worker speaks protocol {:?}; this dtpipe speaks 1",
                protocol.get("protocol")
            );
        }
        Ok(worker)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The last lines the worker wrote to stderr.
    pub fn stderr_tail(&self) -> String {
        let tail = self.stderr.lock().unwrap_or_else(|e| e.into_inner());
        tail.lines.iter().map(|l| format!("  {l}\n")).collect()
    }

    /// Waits briefly for the stderr thread to take in what a failing worker wrote: the fault is
    /// often seen on stdout before the lines printed just before it have been read. Returns at
    /// stderr's end, once it has been quiet for a moment after some output, or after 300 ms.
    fn settle_stderr(&self) {
        let deadline = Instant::now() + Duration::from_millis(300);
        let mut seen = usize::MAX;
        let mut quiet_since = Instant::now();
        while Instant::now() < deadline {
            let (total, eof) = {
                let tail = self.stderr.lock().unwrap_or_else(|e| e.into_inner());
                (tail.total, tail.eof)
            };
            if eof {
                return;
            }
            if total != seen {
                seen = total;
                quiet_since = Instant::now();
            } else if total > 0 && quiet_since.elapsed() >= Duration::from_millis(30) {
                return;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Whether a fault made this worker unusable.
    pub fn is_broken(&self) -> bool {
        self.broken.is_some()
    }

    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// Sends one request and returns the response's fields (`ok: true`), or the error.
    pub fn call(&mut self, op: &str, request: Value) -> Result<Value, WorkerError> {
        self.call_with(op, request, self.timeout)
    }

    fn call_raw(
        &mut self,
        op: &str,
        request: &Value,
        timeout: Duration,
    ) -> Result<Vec<u8>, WorkerError> {
        let pid = self.pid();
        if let Some(detail) = &self.broken {
            return Err(WorkerError::Broken {
                pid,
                detail: detail.clone(),
            });
        }
        let payload = serde_json::to_vec(request).expect("serialising a request cannot fail");
        let written = match self.stdin.as_mut() {
            Some(stdin) => write_frame(stdin, &payload),
            None => Err(std::io::Error::other("stdin already closed")),
        };
        if written.is_err() {
            // The pipe is gone: the process died. Its reader thread reports how.
            return Err(self.fault_after_eof(op));
        }
        match self.responses.recv_timeout(timeout) {
            Ok(Frame::Payload(bytes)) => Ok(bytes),
            Ok(Frame::Eof) | Err(RecvTimeoutError::Disconnected) => Err(self.fault_after_eof(op)),
            Ok(Frame::Garbage(detail)) => Err(self.garbage(op, detail)),
            Err(RecvTimeoutError::Timeout) => {
                let err = WorkerError::Timeout {
                    pid,
                    op: op.into(),
                    secs: timeout.as_secs_f64(),
                    stderr_tail: self.stderr_tail(),
                };
                self.broken = Some(err.to_string());
                Err(err)
            }
        }
    }

    fn call_with(
        &mut self,
        op: &str,
        request: Value,
        timeout: Duration,
    ) -> Result<Value, WorkerError> {
        let bytes = self.call_raw(op, &request, timeout)?;
        self.parse_response(op, &bytes)
    }

    fn parse_response(&mut self, op: &str, bytes: &[u8]) -> Result<Value, WorkerError> {
        let value: Value = match serde_json::from_slice(bytes) {
            Ok(v) => v,
            Err(e) => {
                let shown = String::from_utf8_lossy(&bytes[..bytes.len().min(80)]).into_owned();
                return Err(self.garbage(op, format!("not a JSON frame ({e}): {shown:?}")));
            }
        };
        match value.get("ok").and_then(Value::as_bool) {
            Some(true) => Ok(value),
            Some(false) => Err(WorkerError::Remote {
                op: op.into(),
                message: value
                    .get("error")
                    .and_then(Value::as_str)
                    .unwrap_or("(no message)")
                    .to_owned(),
            }),
            None => Err(self.garbage(op, "a response without a boolean 'ok'".into())),
        }
    }

    fn typed<T: DeserializeOwned>(&mut self, op: &str, value: Value) -> Result<T, WorkerError> {
        serde_json::from_value(value)
            .map_err(|e| self.garbage(op, format!("malformed response: {e}")))
    }

    fn garbage(&mut self, op: &str, detail: String) -> WorkerError {
        self.settle_stderr();
        let err = WorkerError::Garbage {
            pid: self.pid(),
            op: op.into(),
            detail,
            stderr_tail: self.stderr_tail(),
        };
        self.broken = Some(err.to_string());
        err
    }

    fn fault_after_eof(&mut self, op: &str) -> WorkerError {
        let status = self.wait_exit(Duration::from_secs(3));
        self.settle_stderr();
        let err = WorkerError::Exited {
            pid: self.pid(),
            op: op.into(),
            status: match status {
                Some(s) => describe_status(s),
                None => "closed its stdout but is still running".into(),
            },
            stderr_tail: self.stderr_tail(),
        };
        self.broken = Some(err.to_string());
        err
    }

    fn wait_exit(&mut self, within: Duration) -> Option<ExitStatus> {
        let start = Instant::now();
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            if start.elapsed() > within {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    // ----- typed ops -----------------------------------------------------------------------

    pub fn ping(&mut self) -> Result<u64, WorkerError> {
        let v = self.call("ping", json!({"op": "ping"}))?;
        Ok(v.get("protocol").and_then(Value::as_u64).unwrap_or(0))
    }

    /// Builds the env (`make`), with the startup timeout.
    pub fn make(&mut self, setup: &EnvSetup) -> Result<MakeReply, WorkerError> {
        let request = match setup {
            EnvSetup::Task(task) => json!({"op": "make", "task": task}),
            EnvSetup::EnvArgs(args) => json!({"op": "make", "env_args": args}),
        };
        let bytes = self.call_raw("make", &request, self.startup_timeout)?;
        self.parse_response("make", &bytes)?;
        #[derive(Deserialize)]
        struct Reply {
            env_args: serde_json::Value,
            action_dim: usize,
            obs_keys: BTreeMap<String, usize>,
            state_dim: usize,
        }
        let r: Reply = serde_json::from_slice(&bytes)
            .map_err(|e| self.garbage("make", format!("malformed response: {e}")))?;
        Ok(MakeReply {
            env_args: r.env_args,
            action_dim: r.action_dim,
            obs_keys: r.obs_keys,
            state_dim: r.state_dim,
        })
    }

    pub fn reset(&mut self, seed: u64) -> Result<ResetReply, WorkerError> {
        let v = self.call("reset", json!({"op": "reset", "seed": seed}))?;
        self.typed("reset", v)
    }

    /// [`reset`](Self::reset), then go on in a sim compiled from the reply's `model_xml`, as a
    /// replay of it builds (the protocol's `rebuild`): what follows replays exactly.
    pub fn reset_rebuilt(&mut self, seed: u64) -> Result<ResetReply, WorkerError> {
        let v = self.call(
            "reset",
            json!({"op": "reset", "seed": seed, "rebuild": true}),
        )?;
        self.typed("reset", v)
    }

    /// Restores a state (see the protocol's `reset_to`); returns the obs there.
    pub fn reset_to(&mut self, request: &ResetTo) -> Result<Obs, WorkerError> {
        let mut r = json!({"op": "reset_to", "state": request.state});
        if let Some(xml) = request.model_xml {
            r["model_xml"] = json!(xml);
        }
        if let Some(s) = request.initial_state {
            r["initial_state"] = json!(s);
        }
        if let Some(g) = request.gripper_action {
            r["gripper_action"] = json!(g);
        }
        let v = self.call("reset_to", r)?;
        #[derive(Deserialize)]
        struct Reply {
            obs: Obs,
        }
        Ok(self.typed::<Reply>("reset_to", v)?.obs)
    }

    pub fn step(&mut self, action: &[f64]) -> Result<StepReply, WorkerError> {
        let v = self.call("step", json!({"op": "step", "action": action}))?;
        self.typed("step", v)
    }

    pub fn get_state(&mut self) -> Result<Vec<f64>, WorkerError> {
        let v = self.call("get_state", json!({"op": "get_state"}))?;
        #[derive(Deserialize)]
        struct Reply {
            state: Vec<f64>,
        }
        Ok(self.typed::<Reply>("get_state", v)?.state)
    }

    pub fn model_xml(&mut self) -> Result<String, WorkerError> {
        let v = self.call("model_xml", json!({"op": "model_xml"}))?;
        #[derive(Deserialize)]
        struct Reply {
            model_xml: String,
        }
        Ok(self.typed::<Reply>("model_xml", v)?.model_xml)
    }

    /// The env's `env_args`, exactly as the worker sent them.
    pub fn env_args(&mut self) -> Result<serde_json::Value, WorkerError> {
        let bytes = self.call_raw("env_args", &json!({"op": "env_args"}), self.timeout)?;
        self.parse_response("env_args", &bytes)?;
        #[derive(Deserialize)]
        struct Reply {
            env_args: serde_json::Value,
        }
        serde_json::from_slice::<Reply>(&bytes)
            .map(|r| r.env_args)
            .map_err(|e| self.garbage("env_args", format!("malformed response: {e}")))
    }

    pub fn info(&mut self) -> Result<Info, WorkerError> {
        let v = self.call("info", json!({"op": "info"}))?;
        self.typed("info", v)
    }

    /// Test-only fault injection: the worker exits at once (code 3) without answering.
    #[cfg(feature = "fault-injection")]
    pub fn crash(&mut self) -> Result<Value, WorkerError> {
        self.call("crash", json!({"op": "crash"}))
    }

    /// Test-only fault injection: the worker never answers.
    #[cfg(feature = "fault-injection")]
    pub fn hang(&mut self) -> Result<Value, WorkerError> {
        self.call("hang", json!({"op": "hang"}))
    }

    /// Asks the worker to exit and waits for it (killing it if it does not go within 10 s).
    pub fn close(mut self) -> Option<ExitStatus> {
        if self.broken.is_none() {
            let _ = self.call_with("close", json!({"op": "close"}), Duration::from_secs(10));
        }
        self.stdin.take();
        match self.wait_exit(Duration::from_secs(10)) {
            Some(status) => Some(status),
            None => {
                self.kill();
                self.child.try_wait().ok().flatten()
            }
        }
    }

    /// Kills the process (if still running) and reaps it.
    pub fn kill(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
        self.broken.get_or_insert_with(|| "killed".into());
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stdin.take();
        if self.wait_exit(Duration::from_millis(0)).is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn describe_status(status: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(signal) = status.signal() {
            return format!("killed by signal {signal}");
        }
    }
    match status.code() {
        Some(code) => format!("exit code {code}"),
        None => status.to_string(),
    }
}
