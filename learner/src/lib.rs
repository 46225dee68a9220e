//! The NavThinker algorithms, and nothing that hosts them: rollout storage
//! and GAE, PPO with Falcon's auxiliary losses, the world model trained from
//! replay and its held-out metrics, the patch encoder's pre-training, the
//! acting step with imagination and lookahead, the predicted-trajectory
//! social reward, and [`Learner`], one rank's state.
//!
//! Dependencies: the networks (`model`), the [`Collective`] trait
//! (`collective`) every gradient goes through, and the run files (`runfiles`)
//! for checkpoints. Never the simulator, never a socket: the `train` crate
//! feeds rollouts in, the drivers choose the collective.
//!
//! [`Collective`]: navthinker_collective::Collective

mod error;

pub mod acting;
pub mod actor_critic;
pub mod config;
pub mod encoder;
pub mod export;
pub mod learner;
pub mod ppo;
mod ran;
pub mod replay;
pub mod rollout;
pub mod social;
pub mod step;
pub mod targets;
pub mod tensors;
pub mod wm_score;
pub mod world_model;

pub use acting::{ActingNets, ActionChoice, Context, Observation};
pub use config::{LearnerConfig, Method};
pub use error::LearnerError;
pub use learner::{LearnReport, Learner, ObsShape, StepRows, load_acting, load_world_model};
pub use ran::Ran;
pub use rollout::RolloutStorage;
pub use step::reduce_clip_step;

/// Width of one human's state-goal row, the input of the conditioned
/// trajectory head; the environment's `HUMAN_STATE_DIM` (the train crate
/// checks at compile time that they agree): `[present, x, y, vx, vy, gx, gy,
/// heading, dist]`, robot frame.
pub const HUMAN_STATE_DIM: usize = 9;
