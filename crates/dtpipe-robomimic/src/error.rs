use std::fmt;
use std::path::PathBuf;

/// A problem with a demonstration file, naming where it is: file, demo and key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DataError {
    pub file: PathBuf,
    pub demo: Option<String>,
    pub key: Option<String>,
    pub problem: String,
}

impl DataError {
    pub fn file(file: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Self {
            file: file.into(),
            demo: None,
            key: None,
            problem: problem.into(),
        }
    }

    pub fn demo(mut self, demo: impl Into<String>) -> Self {
        self.demo = Some(demo.into());
        self
    }

    pub fn key(mut self, key: impl Into<String>) -> Self {
        self.key = Some(key.into());
        self
    }
}

impl fmt::Display for DataError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(demo) = &self.demo {
            write!(f, ": demo `{demo}`")?;
        }
        if let Some(key) = &self.key {
            write!(f, ": key `{key}`")?;
        }
        write!(f, ": {}", self.problem)
    }
}

impl std::error::Error for DataError {}
