//! Loading a policy into optimized tract plans (symbolic, and fixed-shape per batch size) and
//! running its raw forward pass.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;

use tract_onnx::pb;
use tract_onnx::prelude::multithread::{self, Executor};
use tract_onnx::prelude::*;

use crate::error::{Result, RuntimeError, fail, require};
use crate::meta::PolicyMeta;

/// The graph's inputs for a batch of windows, row-major: `obs` `[batch, seq, S]`, `prev_action`
/// `[batch, seq, A]`, `rtg` `[batch, seq]`, `pad_mask` `[batch, seq]` (true = padded; padding
/// on the right).
#[derive(Debug, Clone, PartialEq)]
pub struct ForwardInput {
    pub batch: usize,
    pub seq: usize,
    pub obs: Vec<f32>,
    pub prev_action: Vec<f32>,
    pub rtg: Vec<f32>,
    pub pad_mask: Vec<bool>,
}

impl ForwardInput {
    /// `batch` rows of `seq` padded positions (zeros, `pad_mask` true) to fill.
    pub fn padded(batch: usize, seq: usize, obs_dim: usize, action_dim: usize) -> Self {
        Self {
            batch,
            seq,
            obs: vec![0.0; batch * seq * obs_dim],
            prev_action: vec![0.0; batch * seq * action_dim],
            rtg: vec![0.0; batch * seq],
            pad_mask: vec![true; batch * seq],
        }
    }
}

/// One named output tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// The head's parameters at every position, in the graph's output order.
#[derive(Debug, Clone, PartialEq)]
pub struct Outputs(pub Vec<Output>);

impl Outputs {
    pub fn get(&self, name: &str) -> Result<&Output> {
        self.0
            .iter()
            .find(|o| o.name == name)
            .ok_or_else(|| RuntimeError::Usage(format!("the policy has no output `{name}`")))
    }
}

type Plan = Arc<TypedRunnableModel>;

/// The most batch sizes a policy keeps a fixed-shape plan for; other sizes run on the symbolic
/// plan.
pub const MAX_FIXED_PLANS: usize = 16;

/// How a policy runs its graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PolicyOptions {
    /// Threads a forward pass may use (1: the calling thread only). A batch of at least two
    /// windows is cut into `threads` parts of consecutive windows, each run on its own thread
    /// with its own plan; a single window runs on tract's multithreaded matrix products. The
    /// parts' outputs are the rows the whole batch would give (every window is computed
    /// independently of the others).
    pub threads: usize,
    /// Keep one plan with batch and seq fixed (seq = K) per batch size it is run with, built the
    /// first time that size comes, and pad every `act` window to K tokens. Without it, every call
    /// runs the plan with symbolic batch and seq, on windows as long as the longest one.
    pub fixed_plans: bool,
    /// Choose actions from the graph's act outputs (the head at each window's last valid
    /// position only; format 3 on), which skip the last block's work at every other position.
    /// Off, or for a format 2 file, actions are read from the per-position outputs at that
    /// position. The two agree to float rounding.
    pub last_outputs: bool,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        Self {
            threads: 1,
            fixed_plans: true,
            last_outputs: true,
        }
    }
}

/// One set of the graph's outputs: their names, the decluttered graph that computes only them
/// (symbolic batch and seq), its optimized plan, and the fixed-shape plans made so far.
struct Plans {
    names: Vec<&'static str>,
    /// The decluttered graph with symbolic dims, from which fixed-shape plans are made.
    model: TypedModel,
    symbolic: Plan,
    /// Plans for seq = K, by batch size.
    fixed: Mutex<HashMap<usize, Plan>>,
}

impl Plans {
    fn new(graph: &InferenceModel, names: Vec<&'static str>) -> Result<Self> {
        let mut graph = graph.clone();
        let model = graph
            .select_outputs_by_name(&names)
            .and_then(|()| graph.into_typed())
            .and_then(|m| m.into_decluttered())
            .map_err(|e| RuntimeError::Graph(format!("tract cannot load the graph: {e:?}")))?;
        let symbolic = optimize(model.clone())?;
        Ok(Self {
            names,
            model,
            symbolic,
            fixed: Mutex::new(HashMap::new()),
        })
    }

    /// The plan for `batch` windows of `seq` tokens: the fixed-shape one when `seq` is K (made
    /// now if this batch size is new and there is room), else the symbolic one.
    fn plan_for(&self, batch: usize, seq: usize, k: usize, fixed_plans: bool) -> Result<Plan> {
        if !fixed_plans || seq != k {
            return Ok(self.symbolic.clone());
        }
        let mut fixed = self.fixed.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(plan) = fixed.get(&batch) {
            return Ok(plan.clone());
        }
        if fixed.len() >= MAX_FIXED_PLANS {
            return Ok(self.symbolic.clone());
        }
        let values = HashMap::from([
            (self.model.sym("batch"), TDim::Val(batch as i64)),
            (self.model.sym("seq"), TDim::Val(seq as i64)),
        ]);
        let model = self.model.set_symbols(&values).map_err(|e| {
            RuntimeError::Graph(format!("tract cannot fix batch {batch} × seq {seq}: {e:?}"))
        })?;
        let plan = optimize(model)?;
        fixed.insert(batch, plan.clone());
        Ok(plan)
    }
}

/// A loaded policy: its metadata, and plans for the graph's per-position outputs and (format 3
/// on) its act outputs.
pub struct Policy {
    meta: PolicyMeta,
    opts: PolicyOptions,
    positions: Plans,
    last: Option<Plans>,
    executor: Executor,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("meta", &self.meta)
            .field("opts", &self.opts)
            .finish()
    }
}

impl Policy {
    /// Reads `path` (an ONNX file from `dtpipe export-onnx`), checks its metadata and contract
    /// and builds the plan, with the default options.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::load_with(path, PolicyOptions::default())
    }

    pub fn load_with(path: impl AsRef<Path>, opts: PolicyOptions) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| RuntimeError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes_with(&bytes, opts).map_err(|e| e.in_file(path))
    }

    /// The same from the file's bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        Self::from_bytes_with(bytes, PolicyOptions::default())
    }

    pub fn from_bytes_with(bytes: &[u8], opts: PolicyOptions) -> Result<Self> {
        require!(
            opts.threads >= 1,
            Usage,
            "a policy needs at least one thread"
        );
        let onnx = tract_onnx::onnx();
        let proto: pb::ModelProto = onnx
            .proto_model_for_read(&mut &bytes[..])
            .map_err(|e| RuntimeError::NotAPolicy(format!("not an ONNX model: {e}")))?;
        let meta = crate::meta::read_meta(&proto)?;
        let graph = onnx
            .model_for_proto_model(&proto)
            .map_err(|e| RuntimeError::Graph(format!("tract cannot load the graph: {e:?}")))?;
        let positions = Plans::new(&graph, meta.head.output_names())?;
        let last = match meta.has_last_outputs() {
            true => Some(Plans::new(&graph, meta.head.last_output_names())?),
            false => None,
        };
        Ok(Self {
            meta,
            opts,
            positions,
            last,
            executor: executor(opts.threads)?,
        })
    }

    pub fn options(&self) -> PolicyOptions {
        self.opts
    }

    /// Batch sizes with a fixed-shape plan so far, for either set of outputs.
    pub fn fixed_batch_sizes(&self) -> Vec<usize> {
        let mut sizes: Vec<usize> = std::iter::once(&self.positions)
            .chain(&self.last)
            .flat_map(|plans| {
                let fixed = plans.fixed.lock().unwrap_or_else(|e| e.into_inner());
                fixed.keys().copied().collect::<Vec<_>>()
            })
            .collect();
        sizes.sort_unstable();
        sizes.dedup();
        sizes
    }

    pub fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    /// Whether `act` runs the graph's act outputs (format 3 and [`PolicyOptions::last_outputs`]).
    pub fn uses_last_outputs(&self) -> bool {
        self.opts.last_outputs && self.last.is_some()
    }

    /// Runs the graph on a batch of windows: the head's parameters at every position,
    /// `[batch, seq, …]`, named as [`HeadKind::outputs`](dtpipe_core::HeadKind::outputs).
    pub fn forward(&self, input: &ForwardInput) -> Result<Outputs> {
        self.check_input(input)?;
        self.run_parts(&self.positions, input)
    }

    /// The head's parameters at each window's last valid position (right padding: position
    /// n − 1 of n valid tokens), `[batch, …]`, named as
    /// [`HeadKind::last_outputs`](dtpipe_core::HeadKind::last_outputs): what an action is chosen
    /// from. From the act outputs when [`Self::uses_last_outputs`], else read from
    /// [`Self::forward`]'s.
    pub fn forward_last(&self, input: &ForwardInput) -> Result<Outputs> {
        self.check_input(input)?;
        let seq = input.seq;
        let lens: Vec<usize> = input
            .pad_mask
            .chunks(seq)
            .map(|row| row.iter().filter(|&&p| !p).count())
            .collect();
        if let Some(b) = lens.iter().position(|&n| n == 0) {
            fail!(Usage, "window {b} has no valid token");
        }
        if self.uses_last_outputs() {
            let last = self.last.as_ref().expect("uses_last_outputs");
            return self.run_parts(last, input);
        }
        let positions = self.run_parts(&self.positions, input)?;
        let names = self.meta.head.last_output_names();
        let outputs = positions
            .0
            .into_iter()
            .zip(names)
            .map(|(o, name)| {
                let width: usize = o.shape[2..].iter().product();
                let data = lens
                    .iter()
                    .enumerate()
                    .flat_map(|(b, &n)| {
                        let p = b * seq + n - 1;
                        o.data[p * width..(p + 1) * width].iter().copied()
                    })
                    .collect();
                let mut shape = vec![o.shape[0]];
                shape.extend_from_slice(&o.shape[2..]);
                Output {
                    name: name.to_owned(),
                    shape,
                    data,
                }
            })
            .collect();
        Ok(Outputs(outputs))
    }

    /// `plans` on the batch, cut into one part per thread when it has two windows or more.
    fn run_parts(&self, plans: &Plans, input: &ForwardInput) -> Result<Outputs> {
        let parts = self.opts.threads.min(input.batch);
        if parts < 2 {
            return self.run(plans, input, &self.executor);
        }
        // Why parts, not tract's threads: a policy's matrix products are small (a `small` K = 20
        // batch of 8 has ~0.2 ms ones), too short to split well, while windows are independent.
        let chunks = split_batch(input, parts, self.meta.obs_dim, self.meta.action_dim);
        let single = Executor::SingleThread;
        let results: Vec<Result<Outputs>> = std::thread::scope(|scope| {
            let (first, rest) = chunks.split_first().expect("at least two parts");
            let handles: Vec<_> = rest
                .iter()
                .map(|chunk| scope.spawn(|| self.run(plans, chunk, &single)))
                .collect();
            let mut results = vec![self.run(plans, first, &single)];
            results.extend(handles.into_iter().map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(RuntimeError::Run("a policy thread panicked".into())))
            }));
            results
        });
        let parts = results.into_iter().collect::<Result<Vec<_>>>()?;
        Ok(concat_batches(parts))
    }

    fn check_input(&self, input: &ForwardInput) -> Result<()> {
        let (b, l) = (input.batch, input.seq);
        let (s, a) = (self.meta.obs_dim, self.meta.action_dim);
        require!(b > 0 && l > 0, Usage, "empty batch ({b} × {l})");
        require!(
            l <= self.meta.context,
            Usage,
            "{l} tokens per window, the policy's context is K = {}",
            self.meta.context
        );
        require!(
            input.obs.len() == b * l * s
                && input.prev_action.len() == b * l * a
                && input.rtg.len() == b * l
                && input.pad_mask.len() == b * l,
            Usage,
            "inputs do not match batch {b} × seq {l} (obs {}, prev_action {}, rtg {}, pad_mask {})",
            input.obs.len(),
            input.prev_action.len(),
            input.rtg.len(),
            input.pad_mask.len()
        );
        Ok(())
    }

    /// One plan run on the calling thread (tract's matrix products on `executor`). A batch of
    /// one window runs as two copies of it: tract answers a one-column product with
    /// matrix-vector kernels whose sums run in another order than the matrix kernels of any
    /// larger batch (seen on AVX-512 machines), and a window must get the same bits whichever
    /// batch, or thread's part of one, it is in.
    fn run(&self, plans: &Plans, input: &ForwardInput, executor: &Executor) -> Result<Outputs> {
        if input.batch != 1 {
            return self.run_plan(plans, input, executor);
        }
        let twice = ForwardInput {
            batch: 2,
            seq: input.seq,
            obs: input.obs.repeat(2),
            prev_action: input.prev_action.repeat(2),
            rtg: input.rtg.repeat(2),
            pad_mask: input.pad_mask.repeat(2),
        };
        let mut outputs = self.run_plan(plans, &twice, executor)?;
        for o in &mut outputs.0 {
            o.shape[0] = 1;
            o.data.truncate(o.data.len() / 2);
        }
        Ok(outputs)
    }

    /// One plan run as given, whatever its batch size.
    fn run_plan(
        &self,
        plans: &Plans,
        input: &ForwardInput,
        executor: &Executor,
    ) -> Result<Outputs> {
        let (b, l) = (input.batch, input.seq);
        let (s, a) = (self.meta.obs_dim, self.meta.action_dim);
        let tensor = |e: TractError| RuntimeError::Usage(format!("bad input shape: {e}"));
        let tensors: TVec<TValue> = tvec![
            Tensor::from_shape(&[b, l, s], &input.obs)
                .map_err(tensor)?
                .into(),
            Tensor::from_shape(&[b, l, a], &input.prev_action)
                .map_err(tensor)?
                .into(),
            Tensor::from_shape(&[b, l, 1], &input.rtg)
                .map_err(tensor)?
                .into(),
            Tensor::from_shape(&[b, l], &input.pad_mask)
                .map_err(tensor)?
                .into(),
        ];
        let plan = plans.plan_for(b, l, self.meta.context, self.opts.fixed_plans)?;
        let result =
            multithread::multithread_tract_scope(executor.clone(), || plan.run(tensors))
                .map_err(|e| RuntimeError::Run(format!("tract failed to run the policy: {e:?}")))?;
        let names = &plans.names;
        if result.len() != names.len() {
            fail!(
                Run,
                "the plan returned {} outputs, expected {}",
                result.len(),
                names.len()
            );
        }
        let outputs = names
            .iter()
            .zip(result.iter())
            .map(|(name, t)| {
                let data = t
                    .try_as_plain_ram()
                    .and_then(|v| v.as_slice::<f32>().map(<[f32]>::to_vec))
                    .map_err(|e| RuntimeError::Run(format!("output `{name}`: {e}")))?;
                Ok(Output {
                    name: (*name).to_owned(),
                    shape: t.shape().to_vec(),
                    data,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Outputs(outputs))
    }
}

/// `input` cut into `parts` batches of consecutive windows, sizes differing by at most one.
fn split_batch(input: &ForwardInput, parts: usize, s: usize, a: usize) -> Vec<ForwardInput> {
    let (b, l) = (input.batch, input.seq);
    let mut start = 0;
    (0..parts)
        .map(|p| {
            let n = b / parts + usize::from(p < b % parts);
            let rows = start..start + n;
            start += n;
            ForwardInput {
                batch: n,
                seq: l,
                obs: input.obs[rows.start * l * s..rows.end * l * s].to_vec(),
                prev_action: input.prev_action[rows.start * l * a..rows.end * l * a].to_vec(),
                rtg: input.rtg[rows.start * l..rows.end * l].to_vec(),
                pad_mask: input.pad_mask[rows.start * l..rows.end * l].to_vec(),
            }
        })
        .collect()
}

/// The parts' outputs joined along the batch axis (outputs are row-major with batch first).
fn concat_batches(parts: Vec<Outputs>) -> Outputs {
    let mut parts = parts.into_iter();
    let mut joined = parts.next().expect("at least one part");
    for part in parts {
        for (into, from) in joined.0.iter_mut().zip(part.0) {
            into.shape[0] += from.shape[0];
            into.data.extend_from_slice(&from.data);
        }
    }
    joined
}

fn optimize(model: TypedModel) -> Result<Plan> {
    model
        .into_optimized()
        .and_then(|m| m.into_runnable())
        .map_err(|e| RuntimeError::Graph(format!("tract cannot optimize the graph: {e:?}")))
}

#[cfg(feature = "multithread")]
fn executor(threads: usize) -> Result<Executor> {
    Ok(if threads == 1 {
        Executor::SingleThread
    } else {
        Executor::multithread_with_name(threads, "dtpipe-policy")
    })
}

#[cfg(not(feature = "multithread"))]
fn executor(threads: usize) -> Result<Executor> {
    require!(
        threads == 1,
        Usage,
        "{threads} threads asked, but dtpipe-runtime was built without its `multithread` feature"
    );
    Ok(Executor::SingleThread)
}
