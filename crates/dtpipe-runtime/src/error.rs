//! The runtime's errors: typed, so that a deployment (or a language binding) can tell a bad file
//! from a bad observation from a failed forward pass, each with a message that says what is wrong.

use std::path::PathBuf;

use dtpipe_core::ContractError;

#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The policy file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Not an ONNX model, or not one `dtpipe export-onnx` wrote (or a version this runtime does
    /// not read), or metadata that disagrees with itself.
    #[error("{0}")]
    NotAPolicy(String),
    /// The graph's inputs or outputs disagree with its metadata, or tract cannot plan it.
    #[error("{0}")]
    Graph(String),
    /// An observation of the wrong length or with a non-finite value, or a non-finite reward.
    #[error("{0}")]
    Observation(String),
    /// A call the policy cannot serve: a window longer than K, mismatched batch parts, a
    /// context of another policy, an unknown target.
    #[error("{0}")]
    Usage(String),
    /// tract failed while running the plan, or the policy produced a non-finite action.
    #[error("{0}")]
    Run(String),
    /// One episode of a batch step failed.
    #[error("episode {index}: {source}")]
    InEpisode {
        index: usize,
        source: Box<RuntimeError>,
    },
}

impl RuntimeError {
    /// The same error, its message led by the file it came from.
    pub fn in_file(self, path: &std::path::Path) -> Self {
        let lead = |m: String| format!("{}: {m}", path.display());
        match self {
            RuntimeError::NotAPolicy(m) => RuntimeError::NotAPolicy(lead(m)),
            RuntimeError::Graph(m) => RuntimeError::Graph(lead(m)),
            RuntimeError::Usage(m) => RuntimeError::Usage(lead(m)),
            RuntimeError::Run(m) => RuntimeError::Run(lead(m)),
            other => other,
        }
    }
}

impl From<ContractError> for RuntimeError {
    fn from(e: ContractError) -> Self {
        RuntimeError::NotAPolicy(e.to_string())
    }
}

pub type Result<T, E = RuntimeError> = std::result::Result<T, E>;

/// `return Err(RuntimeError::$kind(format!(...)))`.
macro_rules! fail {
    ($kind:ident, $($arg:tt)*) => {
        return Err($crate::error::RuntimeError::$kind(format!($($arg)*)))
    };
}
pub(crate) use fail;

/// [`fail!`] unless `cond` holds.
macro_rules! require {
    ($cond:expr, $kind:ident, $($arg:tt)*) => {
        if !$cond {
            $crate::error::fail!($kind, $($arg)*);
        }
    };
}
pub(crate) use require;
