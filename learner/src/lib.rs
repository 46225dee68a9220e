//! The NavThinker learner: rollouts, GAE and PPO, the world model trained
//! from replay, the lookahead and the predicted-trajectory social reward,
//! runs with MCAP metrics and checkpoints, and checkpoint evaluation.
//!
//! Distribution is a seam, not a fork: every gradient goes through a
//! [`GradientReducer`] ([`LocalReducer`], the identity, in one process; the
//! peer-to-peer [`ring::Ring`] in the cluster), the preemption rule is its
//! own type ([`StragglerPolicy`]), and [`Learner`] holds one process's state
//! for whoever drives it (the single-process [`train`], or a cluster worker).

mod error;

pub mod config;
pub mod evaluate;
pub mod nets;
pub mod ppo;
pub mod reducer;
pub mod replay;
pub mod ring;
pub mod rollout;
pub mod runfiles;
pub mod straggler;
pub mod trainer;
pub mod world;

pub use config::{Method, TrainConfig};
pub use error::LearnerError;
pub use reducer::{GradientReducer, LocalReducer, reduce_clip_step};
pub use rollout::RolloutStorage;
pub use straggler::StragglerPolicy;
pub use trainer::{BufferedSink, Collected, Control, Learner, MetricsSink, Progress, RunOutcome, RunSpec, train};
