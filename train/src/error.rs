/// Errors of a training run's inputs and steps. Each names what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The configuration could not be read, or a value is out of range.
    #[error("invalid configuration ({origin}): {message}")]
    Config { origin: String, message: String },
    /// One field of the configuration is out of its range.
    #[error("config field `{field}`: {message}")]
    Field { field: String, message: String },
    /// The simulator refused something (a scene, an episode file, an action vector).
    #[error(transparent)]
    Env(#[from] navthinker_env::EnvError),
    /// The learner refused something (a record, a value) or a gradient step failed.
    #[error(transparent)]
    Learner(#[from] navthinker_learner::LearnerError),
    /// A run-directory file could not be read or written.
    #[error(transparent)]
    Runs(#[from] navthinker_runfiles::RunsError),
    /// A collective operation across ranks failed.
    #[error("collective operation: {0}")]
    Collective(#[from] navthinker_collective::CollectiveError),
}

impl TrainError {
    pub fn field(field: impl Into<String>, message: impl Into<String>) -> TrainError {
        TrainError::Field { field: field.into(), message: message.into() }
    }
}
