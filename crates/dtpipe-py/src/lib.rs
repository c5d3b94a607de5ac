//! `dtpipe_runtime` for Python: the Rust runtime (`dtpipe-runtime`, tract) behind a small numpy
//! API, so a robot stack in Python runs an exported policy without PyTorch or onnxruntime and
//! without re-writing the context buffer and return-to-go bookkeeping.
//!
//! What it is for: `Policy.load`, `policy.episode(...)`, `episode.act(obs)`,
//! `episode.observe_reward(r)`, `policy.act_batch(episodes, obs)`. Every number comes from the
//! same code the Rust evaluation runs; the GIL is released while tract runs.
//!
//! What it is not: a simulator binding or a trainer. It holds no env and no libtorch.

use std::sync::Arc;

use dtpipe_runtime::{
    ActionSelection, EpisodeContext, EpisodeOptions, Policy as RustPolicy, PolicyOptions,
    RuntimeError, TargetReturn,
};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;

pyo3::create_exception!(
    _dtpipe_runtime,
    NotAPolicyError,
    PyValueError,
    "The file is not a policy `dtpipe export-onnx` wrote (or one of a format this runtime does not read)."
);

/// The runtime's error as the Python exception a caller would catch, with its message.
fn to_py(e: RuntimeError) -> PyErr {
    let message = e.to_string();
    match e {
        RuntimeError::Read { .. } => PyOSError::new_err(message),
        RuntimeError::NotAPolicy(_) | RuntimeError::Graph(_) => NotAPolicyError::new_err(message),
        RuntimeError::Observation(_) | RuntimeError::Usage(_) => PyValueError::new_err(message),
        RuntimeError::Run(_) => PyRuntimeError::new_err(message),
        RuntimeError::InEpisode { source, .. } => match *source {
            RuntimeError::Observation(_) | RuntimeError::Usage(_) => PyValueError::new_err(message),
            _ => PyRuntimeError::new_err(message),
        },
    }
}

/// `"p95"` → the 95th percentile of the training returns; a number → that return.
fn parse_target(target: &Bound<'_, PyAny>) -> PyResult<TargetReturn> {
    if let Ok(text) = target.extract::<String>() {
        let p = text
            .strip_prefix('p')
            .and_then(|p| p.parse::<u8>().ok())
            .filter(|p| *p <= 100)
            .ok_or_else(|| {
                PyValueError::new_err(format!(
                    "target {text:?}: expected \"p<0..100>\" (a percentile of the training \
                     returns) or a number"
                ))
            })?;
        return Ok(TargetReturn::Percentile(p));
    }
    if target.is_instance_of::<pyo3::types::PyBool>() {
        return Err(PyTypeError::new_err(
            "target: expected \"p<NN>\" or a number, got a bool",
        ));
    }
    let value: f64 = target.extract().map_err(|_| {
        PyTypeError::new_err(format!(
            "target: expected \"p<NN>\" or a number, got {}",
            type_name(target)
        ))
    })?;
    Ok(TargetReturn::Fixed(value as f32))
}

fn type_name(value: &Bound<'_, PyAny>) -> String {
    value
        .get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "?".into())
}

/// What an array is, for an error message: `float16 array of shape (3,)`.
fn describe(value: &Bound<'_, PyAny>) -> String {
    match (value.getattr("dtype"), value.getattr("shape")) {
        (Ok(dtype), Ok(shape)) => format!(
            "a {} array of shape {}",
            dtype.str().map(|s| s.to_string()).unwrap_or_default(),
            shape.str().map(|s| s.to_string()).unwrap_or_default()
        ),
        _ => format!("a {}", type_name(value)),
    }
}

/// One observation as f32: a 1-D float32 array (read as is) or float64 array (converted).
fn obs_vector(obs: &Bound<'_, PyAny>) -> PyResult<Vec<f32>> {
    if let Ok(a) = obs.extract::<PyReadonlyArray1<'_, f32>>() {
        return Ok(match a.as_slice() {
            Ok(s) => s.to_vec(),
            Err(_) => a.as_array().iter().copied().collect(),
        });
    }
    if let Ok(a) = obs.extract::<PyReadonlyArray1<'_, f64>>() {
        return Ok(a.as_array().iter().map(|&v| v as f32).collect());
    }
    Err(PyTypeError::new_err(format!(
        "obs must be a 1-D float32 or float64 numpy array, got {}",
        describe(obs)
    )))
}

/// A batch of observations as rows of f32: a 2-D float32 or float64 array.
fn obs_rows(obs: &Bound<'_, PyAny>) -> PyResult<Vec<Vec<f32>>> {
    if let Ok(a) = obs.extract::<PyReadonlyArray2<'_, f32>>() {
        return Ok(a
            .as_array()
            .rows()
            .into_iter()
            .map(|r| r.to_vec())
            .collect());
    }
    if let Ok(a) = obs.extract::<PyReadonlyArray2<'_, f64>>() {
        return Ok(a
            .as_array()
            .rows()
            .into_iter()
            .map(|r| r.iter().map(|&v| v as f32).collect())
            .collect());
    }
    Err(PyTypeError::new_err(format!(
        "obs must be a 2-D float32 or float64 numpy array (one row per episode), got {}",
        describe(obs)
    )))
}

/// An exported dtpipe policy, loaded with tract.
#[pyclass(module = "dtpipe_runtime", frozen)]
struct Policy {
    inner: Arc<RustPolicy>,
    path: String,
}

#[pymethods]
impl Policy {
    /// Loads the ONNX policy at `path`; a forward pass uses up to `threads` threads.
    #[staticmethod]
    #[pyo3(signature = (path, threads = 1))]
    fn load(py: Python<'_>, path: std::path::PathBuf, threads: usize) -> PyResult<Self> {
        if threads == 0 {
            return Err(PyValueError::new_err("threads must be at least 1"));
        }
        let opts = PolicyOptions {
            threads,
            ..PolicyOptions::default()
        };
        let loaded = py.detach(|| RustPolicy::load_with(&path, opts));
        Ok(Self {
            inner: Arc::new(loaded.map_err(to_py)?),
            path: path.display().to_string(),
        })
    }

    /// The policy's metadata (`schemas/onnx-policy.md`) as a dict.
    #[getter]
    fn metadata<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(self.inner.meta())
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (text,))
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.meta().obs_dim
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.meta().action_dim
    }

    /// K: the most steps the policy looks back on.
    #[getter]
    fn context(&self) -> usize {
        self.inner.meta().context
    }

    /// The observation keys in the order the obs vector concatenates them, with their sizes.
    #[getter]
    fn obs_keys(&self) -> Vec<(String, usize)> {
        self.inner
            .meta()
            .obs_keys
            .iter()
            .map(|k| (k.name.clone(), k.dim))
            .collect()
    }

    /// A new episode: conditioned on `target` (`"p95"`, a percentile of the training returns,
    /// or a number), actions sampled with a generator seeded by `seed` (or, with
    /// `sample=False`, the mode of the most likely component). `select` names the rule
    /// instead, as `dtpipe eval --select` does: `"sample"`, `"mode"` or `"component-mean"`
    /// (a component drawn by its weight, then its mean: robomimic's GMM evaluation).
    #[pyo3(signature = (target = None, seed = 0, sample = true, select = None))]
    fn episode(
        &self,
        target: Option<&Bound<'_, PyAny>>,
        seed: u64,
        sample: bool,
        select: Option<&str>,
    ) -> PyResult<Episode> {
        let target = match target {
            Some(t) => parse_target(t)?,
            None => TargetReturn::default(),
        };
        let context = self
            .inner
            .episode(EpisodeOptions {
                target,
                selection: match select {
                    Some(rule) if !sample => {
                        return Err(PyValueError::new_err(format!(
                            "select={rule:?} and sample=False: give one of them"
                        )));
                    }
                    _ => ActionSelection::from_options(
                        select.map(str::parse).transpose().map_err(to_py)?,
                        sample,
                    ),
                },
                seed,
            })
            .map_err(to_py)?;
        Ok(Episode {
            policy: self.inner.clone(),
            context,
        })
    }

    /// One step of many episodes in one forward pass: row i of `obs` (n × obs_dim) is episode
    /// i's observation; returns their actions (n × action_dim, float32). A failed step changes
    /// no episode.
    fn act_batch<'py>(
        &self,
        py: Python<'py>,
        episodes: Vec<Bound<'py, Episode>>,
        obs: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let rows = obs_rows(obs)?;
        if rows.len() != episodes.len() {
            return Err(PyValueError::new_err(format!(
                "{} episodes but {} rows of obs",
                episodes.len(),
                rows.len()
            )));
        }
        for (i, a) in episodes.iter().enumerate() {
            if episodes[..i].iter().any(|b| b.is(a)) {
                return Err(PyValueError::new_err(format!(
                    "episode {i} is given twice in one batch"
                )));
            }
        }
        let mut borrowed: Vec<PyRefMut<'py, Episode>> =
            episodes.iter().map(|e| e.borrow_mut()).collect();
        for (i, e) in borrowed.iter().enumerate() {
            if !Arc::ptr_eq(&e.policy, &self.inner) {
                return Err(PyValueError::new_err(format!(
                    "episode {i} belongs to another Policy object"
                )));
            }
        }
        // The contexts are stepped as copies and written back only if the step succeeds.
        let mut contexts: Vec<EpisodeContext> =
            borrowed.iter().map(|e| e.context.clone()).collect();
        let policy = self.inner.clone();
        let actions = py
            .detach(|| {
                let obs: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
                policy.act_batch(&mut contexts, &obs)
            })
            .map_err(to_py)?;
        for (e, c) in borrowed.iter_mut().zip(contexts) {
            e.context = c;
        }
        let n = actions.len();
        let dim = self.inner.meta().action_dim;
        let flat: Vec<f32> = actions.into_iter().flatten().collect();
        flat.into_pyarray(py)
            .reshape([n, dim])
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    fn __repr__(&self) -> String {
        let m = self.inner.meta();
        format!(
            "Policy({:?}: {} K={} {} head, obs {} → action {})",
            self.path,
            m.method.name(),
            m.context,
            m.head.name(),
            m.obs_dim,
            m.action_dim
        )
    }
}

/// One episode's context: the last K steps, the return-to-go, the sampling stream.
#[pyclass(module = "dtpipe_runtime")]
struct Episode {
    policy: Arc<RustPolicy>,
    context: EpisodeContext,
}

#[pymethods]
impl Episode {
    /// Adds this step's observation (1-D, obs_dim; float32 or float64) and returns the action
    /// (float32, action_dim, in [-1, 1]).
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let obs = obs_vector(obs)?;
        let policy = self.policy.clone();
        let context = &mut self.context;
        let action = py.detach(|| policy.act(context, &obs)).map_err(to_py)?;
        Ok(action.into_pyarray(py))
    }

    /// Subtracts the reward the last action earned (the policy's reward spec: the semi-sparse
    /// bonus on success) from the return-to-go.
    fn observe_reward(&mut self, reward: f64) -> PyResult<()> {
        self.context.observe_reward(reward as f32).map_err(to_py)
    }

    /// The current return-to-go.
    #[getter]
    fn rtg(&self) -> f32 {
        self.context.rtg()
    }

    /// The return the episode was conditioned on.
    #[getter]
    fn target_return(&self) -> f32 {
        self.context.target_return()
    }

    /// Actions taken so far.
    #[getter]
    fn steps(&self) -> u64 {
        self.context.steps()
    }

    fn __repr__(&self) -> String {
        format!(
            "Episode(steps={}, rtg={}, target_return={})",
            self.context.steps(),
            self.context.rtg(),
            self.context.target_return()
        )
    }
}

#[pymodule]
fn _dtpipe_runtime(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Policy>()?;
    m.add_class::<Episode>()?;
    m.add("NotAPolicyError", m.py().get_type::<NotAPolicyError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
