/// Errors of a collective operation. Any of them means this rank's group is
/// broken for the rest of its generation (the peers may disagree about how
/// far the failed operation got).
#[derive(Debug, thiserror::Error)]
pub enum CollectiveError {
    /// A socket operation with a peer failed or timed out (a dead or stuck peer).
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// A peer sent what the schedule does not allow (another layout, another version).
    #[error("{0}")]
    Protocol(String),
    /// The group could not be formed (refused handshake, nobody connected in time).
    #[error("{0}")]
    Form(String),
    /// The group could not be formed because of this peer: it did not
    /// connect in time, could not be reached, or refused the handshake.
    #[error("{message}")]
    Peer { rank: usize, message: String },
    /// The operation was aborted from outside (a new generation, a stop).
    #[error("aborted (a new generation or a stop)")]
    Aborted,
}

impl CollectiveError {
    /// The rank a failure to form the group names, if it names one.
    pub fn peer(&self) -> Option<usize> {
        match self {
            CollectiveError::Peer { rank, .. } => Some(*rank),
            _ => None,
        }
    }

    /// A failure to form the group, put on `rank`.
    pub(crate) fn blame(self, rank: usize) -> CollectiveError {
        match self {
            CollectiveError::Form(message) => CollectiveError::Peer { rank, message },
            e => e,
        }
    }

    pub(crate) fn io(what: &str, source: std::io::Error) -> CollectiveError {
        CollectiveError::Io { what: what.to_string(), source }
    }
}
