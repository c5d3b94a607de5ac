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

/// The env worker protocol this client speaks (`schemas/env-protocol.md`), declared in its
/// first `ping`.
pub const PROTOCOL_VERSION: u64 = 2;

/// What an evaluation's `step` asks for: no state, no gripper ramp (collection's fields).
const OBSERVED_STEP_FIELDS: [&str; 4] = ["obs", "reward", "success", "done"];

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

#[derive(Debug, Clone)]
pub struct ResetReply {
    pub obs: Obs,
    pub state: Vec<f64>,
    pub model_xml: String,
}

/// A full `step` reply: what collection records.
#[derive(Debug, Clone)]
pub struct StepReply {
    pub obs: Obs,
    pub reward: f64,
    pub success: bool,
    pub done: bool,
    pub state: Vec<f64>,
    pub gripper_action: Vec<f64>,
}

/// A `step` reply without the state and the gripper ramp: what a policy needs
/// ([`Worker::step_observed`]). Its fields equal a full reply's for the same step.
#[derive(Debug, Clone)]
pub struct ObservedStep {
    pub obs: Obs,
    pub reward: f64,
    pub success: bool,
    pub done: bool,
}

/// A successful response: its JSON fields, and the float arrays its binary section carried
/// (named as the JSON's `f64` list names them: `state`, `obs/<key>`, ...).
#[derive(Debug)]
pub struct Response {
    pub fields: Value,
    pub arrays: Vec<(String, Vec<f64>)>,
}

impl Response {
    /// Splits a payload into its JSON and its binary section, and decodes the arrays.
    fn decode(bytes: &[u8]) -> Result<Self, String> {
        // JSON text never holds a NUL byte: the first one ends it.
        let (text, binary) = match bytes.iter().position(|&b| b == 0) {
            Some(end) => (&bytes[..end], Some(&bytes[end + 1..])),
            None => (bytes, None),
        };
        let mut fields: Value = serde_json::from_slice(text).map_err(|e| {
            let shown = String::from_utf8_lossy(&text[..text.len().min(80)]).into_owned();
            format!("not a JSON frame ({e}): {shown:?}")
        })?;
        let layout = fields.as_object_mut().and_then(|o| o.remove("f64"));
        let arrays = match (layout, binary) {
            (None, None) => Vec::new(),
            (None, Some(_)) => return Err("a binary section without an 'f64' layout".into()),
            (Some(_), None) => return Err("an 'f64' layout without a binary section".into()),
            (Some(layout), Some(binary)) => decode_arrays(&layout, binary)?,
        };
        Ok(Self { fields, arrays })
    }

    /// Removes and returns the array named `name`.
    pub fn take_array(&mut self, name: &str) -> Option<Vec<f64>> {
        let at = self.arrays.iter().position(|(n, _)| n == name)?;
        Some(self.arrays.swap_remove(at).1)
    }

    /// Removes and returns every `obs/<key>` array as the obs map (None when there is none).
    pub fn take_obs(&mut self) -> Option<Obs> {
        let mut obs = Obs::new();
        self.arrays
            .retain_mut(|(name, values)| match name.strip_prefix("obs/") {
                Some(key) => {
                    obs.insert(key.to_owned(), std::mem::take(values));
                    false
                }
                None => true,
            });
        (!obs.is_empty()).then_some(obs)
    }
}

/// The binary section: `layout` is `[[name, count], ...]`, the values little-endian f64 in
/// that order, and nothing after them.
fn decode_arrays(layout: &Value, binary: &[u8]) -> Result<Vec<(String, Vec<f64>)>, String> {
    let entries = layout
        .as_array()
        .ok_or("'f64' is not a list of [name, count] pairs")?;
    let mut values = binary.chunks_exact(8);
    if !values.remainder().is_empty() {
        return Err(format!(
            "a binary section of {} bytes, not whole float64 values",
            binary.len()
        ));
    }
    let available = values.len();
    let mut arrays = Vec::with_capacity(entries.len());
    for entry in entries {
        let (name, count) = match entry.as_array().map(Vec::as_slice) {
            Some([name, count]) => (name.as_str(), count.as_u64()),
            _ => (None, None),
        };
        let (Some(name), Some(count)) = (name, count) else {
            return Err(format!("'f64' entry {entry} is not a [name, count] pair"));
        };
        let taken: Vec<f64> = values
            .by_ref()
            .take(count as usize)
            .map(|b| f64::from_le_bytes(b.try_into().expect("chunks of 8")))
            .collect();
        if taken.len() as u64 != count {
            return Err(format!(
                "'f64' lists more values than the binary section's {available}"
            ));
        }
        arrays.push((name.to_owned(), taken));
    }
    if values.len() != 0 {
        return Err(format!(
            "the binary section holds {available} values, 'f64' lists {}",
            available - values.len()
        ));
    }
    Ok(arrays)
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
        let ping = json!({"op": "ping", "protocol": PROTOCOL_VERSION});
        let reply = worker
            .call_with("ping", ping, worker.startup_timeout)
            .map_err(|e| {
                anyhow::anyhow!(
                    "the env worker ({} -m dtpipe_sim.worker) did not start: {e}\n\
                     If the venv is missing or broken, {SETUP_HINT}",
                    config.python.display()
                )
            })?;
        let spoken = reply.fields.get("protocol").and_then(Value::as_u64);
        if spoken != Some(PROTOCOL_VERSION) {
            // A protocol-1 worker ignores the declaration and answers with its own version.
            anyhow::bail!(
                "the env worker ({} -m dtpipe_sim.worker) speaks env protocol {}; this dtpipe \
                 speaks {PROTOCOL_VERSION}: the venv's dtpipe_sim comes from another dtpipe \
                 version. {SETUP_HINT}",
                config.python.display(),
                spoken.map_or_else(|| "(none given)".to_owned(), |v| v.to_string()),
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

    /// Sends one request and returns the response (`ok: true`), or the error.
    pub fn call(&mut self, op: &str, request: Value) -> Result<Response, WorkerError> {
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
    ) -> Result<Response, WorkerError> {
        let bytes = self.call_raw(op, &request, timeout)?;
        self.parse_response(op, &bytes)
    }

    fn parse_response(&mut self, op: &str, bytes: &[u8]) -> Result<Response, WorkerError> {
        let response = match Response::decode(bytes) {
            Ok(r) => r,
            Err(detail) => return Err(self.garbage(op, detail)),
        };
        match response.fields.get("ok").and_then(Value::as_bool) {
            Some(true) => Ok(response),
            Some(false) => Err(WorkerError::Remote {
                op: op.into(),
                message: response
                    .fields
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

    /// A JSON field of a response, typed.
    fn field<T: DeserializeOwned>(
        &mut self,
        op: &str,
        response: &mut Response,
        name: &str,
    ) -> Result<T, WorkerError> {
        match response.fields.get_mut(name).map(Value::take) {
            Some(value) => serde_json::from_value(value)
                .map_err(|e| self.garbage(op, format!("malformed response: '{name}': {e}"))),
            None => Err(self.garbage(op, format!("malformed response: no '{name}'"))),
        }
    }

    /// A float array of a response's binary section.
    fn array(
        &mut self,
        op: &str,
        response: &mut Response,
        name: &str,
    ) -> Result<Vec<f64>, WorkerError> {
        response
            .take_array(name)
            .ok_or_else(|| self.garbage(op, format!("malformed response: no array '{name}'")))
    }

    fn obs(&mut self, op: &str, response: &mut Response) -> Result<Obs, WorkerError> {
        response
            .take_obs()
            .ok_or_else(|| self.garbage(op, "malformed response: no 'obs/' arrays".into()))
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
        let r = self.call("ping", json!({"op": "ping", "protocol": PROTOCOL_VERSION}))?;
        Ok(r.fields
            .get("protocol")
            .and_then(Value::as_u64)
            .unwrap_or(0))
    }

    /// Builds the env (`make`), with the startup timeout.
    pub fn make(&mut self, setup: &EnvSetup) -> Result<MakeReply, WorkerError> {
        let request = match setup {
            EnvSetup::Task(task) => json!({"op": "make", "task": task}),
            EnvSetup::EnvArgs(args) => json!({"op": "make", "env_args": args}),
        };
        let mut r = self.call_with("make", request, self.startup_timeout)?;
        Ok(MakeReply {
            env_args: self.field("make", &mut r, "env_args")?,
            action_dim: self.field("make", &mut r, "action_dim")?,
            obs_keys: self.field("make", &mut r, "obs_keys")?,
            state_dim: self.field("make", &mut r, "state_dim")?,
        })
    }

    pub fn reset(&mut self, seed: u64) -> Result<ResetReply, WorkerError> {
        let r = self.call("reset", json!({"op": "reset", "seed": seed}))?;
        self.reset_reply(r)
    }

    /// [`reset`](Self::reset), then go on in a sim compiled from the reply's `model_xml`, as a
    /// replay of it builds (the protocol's `rebuild`): what follows replays exactly.
    pub fn reset_rebuilt(&mut self, seed: u64) -> Result<ResetReply, WorkerError> {
        let r = self.call(
            "reset",
            json!({"op": "reset", "seed": seed, "rebuild": true}),
        )?;
        self.reset_reply(r)
    }

    /// [`reset`](Self::reset) whose reply carries only the obs (no state, no ~45 KB model XML):
    /// what an evaluation needs.
    pub fn reset_observed(&mut self, seed: u64) -> Result<Obs, WorkerError> {
        let mut r = self.call(
            "reset",
            json!({"op": "reset", "seed": seed, "reply": ["obs"]}),
        )?;
        self.obs("reset", &mut r)
    }

    fn reset_reply(&mut self, mut r: Response) -> Result<ResetReply, WorkerError> {
        Ok(ResetReply {
            obs: self.obs("reset", &mut r)?,
            state: self.array("reset", &mut r, "state")?,
            model_xml: self.field("reset", &mut r, "model_xml")?,
        })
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
        let mut r = self.call("reset_to", r)?;
        self.obs("reset_to", &mut r)
    }

    /// One step, with the full reply collection records (state, gripper ramp).
    pub fn step(&mut self, action: &[f64]) -> Result<StepReply, WorkerError> {
        let mut r = self.call("step", json!({"op": "step", "action": action}))?;
        let ObservedStep {
            obs,
            reward,
            success,
            done,
        } = self.observed_step(&mut r)?;
        Ok(StepReply {
            obs,
            reward,
            success,
            done,
            state: self.array("step", &mut r, "state")?,
            gripper_action: self.array("step", &mut r, "gripper_action")?,
        })
    }

    /// One step whose reply carries only what a policy needs: obs, reward, success, done.
    pub fn step_observed(&mut self, action: &[f64]) -> Result<ObservedStep, WorkerError> {
        let request = json!({"op": "step", "action": action, "reply": OBSERVED_STEP_FIELDS});
        let mut r = self.call("step", request)?;
        self.observed_step(&mut r)
    }

    /// The fields every `step` reply has, full or lean.
    fn observed_step(&mut self, r: &mut Response) -> Result<ObservedStep, WorkerError> {
        Ok(ObservedStep {
            obs: self.obs("step", r)?,
            reward: self.field("step", r, "reward")?,
            success: self.field("step", r, "success")?,
            done: self.field("step", r, "done")?,
        })
    }

    pub fn get_state(&mut self) -> Result<Vec<f64>, WorkerError> {
        let mut r = self.call("get_state", json!({"op": "get_state"}))?;
        self.array("get_state", &mut r, "state")
    }

    pub fn model_xml(&mut self) -> Result<String, WorkerError> {
        let mut r = self.call("model_xml", json!({"op": "model_xml"}))?;
        self.field("model_xml", &mut r, "model_xml")
    }

    /// The env's `env_args`, exactly as the worker sent them.
    pub fn env_args(&mut self) -> Result<serde_json::Value, WorkerError> {
        let mut r = self.call("env_args", json!({"op": "env_args"}))?;
        self.field("env_args", &mut r, "env_args")
    }

    pub fn info(&mut self) -> Result<Info, WorkerError> {
        let r = self.call("info", json!({"op": "info"}))?;
        self.typed("info", r.fields)
    }

    /// Test-only fault injection: the worker exits at once (code 3) without answering.
    #[cfg(feature = "fault-injection")]
    pub fn crash(&mut self) -> Result<Response, WorkerError> {
        self.call("crash", json!({"op": "crash"}))
    }

    /// Test-only fault injection: the worker never answers.
    #[cfg(feature = "fault-injection")]
    pub fn hang(&mut self) -> Result<Response, WorkerError> {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn payload(json: &str, values: &[f64]) -> Vec<u8> {
        let mut bytes = json.as_bytes().to_vec();
        bytes.push(0);
        for v in values {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes
    }

    #[test]
    fn a_binary_section_decodes_into_named_arrays_bit_for_bit() {
        let values = [0.1, -0.0, f64::MIN_POSITIVE, 1e300, 2.5, 3.0];
        let bytes = payload(
            r#"{"ok":true,"reward":1.0,"f64":[["obs/object",2],["state",3],["obs/robot0_eef_pos",1]]}"#,
            &values,
        );
        let mut r = Response::decode(&bytes).unwrap();
        assert_eq!(r.fields, json!({"ok": true, "reward": 1.0}));
        let state = r.take_array("state").unwrap();
        assert_eq!(
            state.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            values[2..5].iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        let obs = r.take_obs().unwrap();
        assert_eq!(obs["object"][1].to_bits(), (-0.0f64).to_bits());
        assert_eq!(obs["object"][0], 0.1);
        assert_eq!(obs["robot0_eef_pos"], vec![3.0]);
        assert!(r.arrays.is_empty() && r.take_obs().is_none() && r.take_array("state").is_none());
        // A plain JSON response has no arrays.
        let r = Response::decode(br#"{"ok":true,"protocol":2}"#).unwrap();
        assert!(r.arrays.is_empty());
    }

    #[test]
    fn a_binary_section_that_does_not_match_its_layout_is_garbage() {
        let cases: [(Vec<u8>, &str); 6] = [
            (
                payload(r#"{"ok":true,"f64":[["state",3]]}"#, &[1.0, 2.0]),
                "more values",
            ),
            (
                payload(r#"{"ok":true,"f64":[["state",1]]}"#, &[1.0, 2.0]),
                "holds 2 values",
            ),
            (payload(r#"{"ok":true}"#, &[1.0]), "without an 'f64' layout"),
            (
                br#"{"ok":true,"f64":[["state",0]]}"#.to_vec(),
                "without a binary section",
            ),
            (
                payload(r#"{"ok":true,"f64":[["state"]]}"#, &[1.0]),
                "not a [name, count] pair",
            ),
            (
                {
                    let mut b = payload(r#"{"ok":true,"f64":[["state",1]]}"#, &[1.0]);
                    b.push(7);
                    b
                },
                "not whole float64 values",
            ),
        ];
        for (bytes, message) in cases {
            let err = Response::decode(&bytes).unwrap_err();
            assert!(err.contains(message), "{err:?} lacks {message:?}");
        }
        assert!(
            Response::decode(b"not json")
                .unwrap_err()
                .contains("not a JSON frame")
        );
    }
}
