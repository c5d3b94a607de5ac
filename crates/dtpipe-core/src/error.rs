//! Errors of the shared contracts: a file that is not what it should be says which file, which
//! key and which stage to rerun.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not a {what}: {source}")]
    Parse {
        path: PathBuf,
        what: &'static str,
        source: serde_json::Error,
    },
    /// A file of another format, or of a format version this dtpipe does not read.
    #[error("{path}: format {found} is not {expected}; {remedy}")]
    Format {
        path: PathBuf,
        found: String,
        expected: String,
        remedy: String,
    },
    /// A policy's `dtpipe.*` metadata property is missing or unreadable.
    #[error("metadata `dtpipe.{key}` {problem}")]
    Metadata { key: String, problem: String },
    #[error("{0}")]
    Invalid(String),
}

impl ContractError {
    /// The same error with `file: ` in front of an [`ContractError::Invalid`] message.
    pub fn in_file(self, path: &std::path::Path) -> Self {
        match self {
            ContractError::Invalid(m) => ContractError::Invalid(format!("{}: {m}", path.display())),
            other => other,
        }
    }
}

/// `return Err(ContractError::Invalid(format!(...)))`.
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::error::ContractError::Invalid(format!($($arg)*)))
    };
}
pub(crate) use bail;

/// [`bail!`] unless `cond` holds.
macro_rules! ensure {
    ($cond:expr, $($arg:tt)*) => {
        if !$cond {
            $crate::error::bail!($($arg)*);
        }
    };
}
pub(crate) use ensure;
