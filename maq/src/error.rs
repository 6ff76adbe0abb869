//! The error type of the `maq` crate.

use std::path::PathBuf;

/// Everything that can go wrong in `maq`; each variant names the thing at fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    /// A configuration value is out of range or inconsistent.
    #[error("invalid config: {0}")]
    Config(String),

    /// Training stopped because its loss became NaN or infinite.
    #[error("training diverged: {0}")]
    Diverged(String),

    /// A tensor handed to a module has the wrong shape.
    #[error("shape mismatch for {what}: expected {expected}, got {got:?}")]
    Shape { what: String, expected: String, got: Vec<usize> },

    /// The query context lacks what a provider or router needs.
    #[error("query context: {0}")]
    Context(String),

    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    /// A policy was handed a batch it cannot read (a missing key, a wrong shape, non-finite values).
    #[error("policy input: {0}")]
    Input(String),

    /// A backbone adapter's own error, kept whole: its message names the file, key or shape at fault.
    #[error(transparent)]
    Backbone(Box<dyn std::error::Error + Send + Sync>),

    /// A data-parallel group could not form or lost a rank ([`crate::parallel`]).
    #[error("data-parallel group: {0}")]
    Group(String),

    /// A file was read but its content is not what was expected.
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub(crate) fn shape(what: impl Into<String>, expected: impl Into<String>, got: &[usize]) -> Self {
        Error::Shape { what: what.into(), expected: expected.into(), got: got.to_vec() }
    }

    pub fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::File { path: path.into(), message: message.into() }
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}
