//! What can end a worker: each error says what failed, and the kinds a
//! caller acts on are their own variants.

use navthinker_collective::CollectiveError;
use navthinker_runfiles::RunsError;
use navthinker_train::TrainError;

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The job ended for this worker without finishing: the coordinator
    /// refused it (the protocol version, the token, a job that is over), or
    /// was lost for longer than `train.cluster.reconnect_s`.
    #[error("{0}")]
    Ended(String),
    /// The job cannot run here: its episodes cannot be drawn or read, a
    /// shard holds none, an assignment names no peers.
    #[error("{0}")]
    Job(String),
    /// A resource of this process: the ring listener, the async runtime.
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("connecting to the coordinator at {addr}: {source}")]
    Connect {
        addr: String,
        #[source]
        source: tonic::transport::Error,
    },
    /// The configuration, the simulator, the learner.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// A checkpoint's networks.
    #[error(transparent)]
    Learner(#[from] navthinker_learner::LearnerError),
    /// A checkpoint of the run.
    #[error(transparent)]
    Runs(#[from] RunsError),
    /// The ring: a peer died, timed out or refused.
    #[error(transparent)]
    Ring(#[from] CollectiveError),
}

impl WorkerError {
    pub(crate) fn io(what: impl Into<String>, source: std::io::Error) -> WorkerError {
        WorkerError::Io { what: what.into(), source }
    }

    /// The rank of the ring that kept it from forming, if this is such an error.
    pub(crate) fn ring_suspect(&self) -> Option<u32> {
        match self {
            WorkerError::Ring(c) => c.peer().map(|r| r as u32),
            _ => None,
        }
    }
}

pub type Result<T, E = WorkerError> = std::result::Result<T, E>;
