use std::path::PathBuf;

/// Errors of a run directory's files. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum RunsError {
    /// A metrics or checkpoint file that cannot be used (bad MCAP, a missing record, …).
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    /// An I/O error on a named file.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl RunsError {
    pub fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> RunsError {
        RunsError::File { path: path.into(), message: message.into() }
    }
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> RunsError {
        RunsError::Io { path: path.into(), source }
    }
}
