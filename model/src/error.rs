//! What a network configuration or a weights file can get wrong.

use std::path::PathBuf;

/// A network configuration whose sizes do not agree (which ones, and how).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ShapeError(pub String);

impl ShapeError {
    /// The same error, said of the part `part` of a larger configuration.
    pub fn within(self, part: &str) -> ShapeError {
        ShapeError(format!("{part}: {}", self.0))
    }
}

/// Weights that cannot be loaded: the file, and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct WeightsError {
    pub path: PathBuf,
    pub message: String,
}
