use std::path::PathBuf;

/// Errors of the learner's input paths (configs, checkpoints, run
/// directories) and of a run. Each names what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// A configuration value out of its range.
    #[error("config field `{field}`: {message}")]
    Config { field: String, message: String },
    /// A checkpoint or metrics file that cannot be used.
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    /// An I/O error on a named file.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, #[source] source: std::io::Error },
    /// The simulator refused something (an episode, an action vector).
    #[error(transparent)]
    Env(#[from] navthinker_env::EnvError),
    /// A gradient reduction across workers failed.
    #[error("gradient reduction: {0}")]
    Reduce(String),
}

impl LearnerError {
    pub fn config(field: impl Into<String>, message: impl Into<String>) -> LearnerError {
        LearnerError::Config { field: field.into(), message: message.into() }
    }
    pub fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> LearnerError {
        LearnerError::File { path: path.into(), message: message.into() }
    }
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> LearnerError {
        LearnerError::Io { path: path.into(), source }
    }
}
