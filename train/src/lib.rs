//! Where the simulator meets the learner. This crate owns:
//!
//! * the one configuration tree of a run ([`AppConfig`]), validated once;
//! * datasets (one loader for `default:` sets and episode files);
//! * the [`Collector`] (this rank's environments and recurrent state) and
//!   the warm-up behaviour;
//! * evaluation of a policy on an episode set;
//! * the [`Schedule`] of periodic work;
//! * [`update`], the one training step — collect → counters → GAE + PPO →
//!   world model → stats — that the single-process driver ([`train`]) and
//!   the cluster's workers both call, through a [`Rank`].
//!
//! It depends on the simulator (`env`), the algorithms (`learner`), the
//! collective trait (`collective`) and the run files (`runfiles`); never on
//! gRPC: a cluster worker hands it a ring as its collective.

mod error;

pub mod bench;
pub mod checkpoint_eval;
pub mod collector;
pub mod config;
pub mod dataset;
pub mod driver;
pub mod evaluate;
pub mod imagine;
pub mod layers;
pub mod messages;
pub mod rank;
pub mod schedule;
pub mod straggler;
pub mod update;
pub mod warmup;

pub use bench::{TrainBench, bench_train};
pub use checkpoint_eval::CheckpointEval;
pub use collector::{Collector, Control, RolloutReport};
pub use config::{AppConfig, ClusterConfig, TrainConfig};
pub use dataset::{
    episode_counts, load_dataset, load_splits, load_train_where, load_val, scene_filter,
};
pub use driver::{Progress, RunOutcome, RunSpec, train};
pub use error::TrainError;
pub use evaluate::{
    ObservedStep, PolicyWatch, run_episodes, run_episodes_at, run_episodes_observed,
    run_episodes_watched,
};
pub use layers::ConfigLayers;
pub use rank::Rank;
pub use schedule::Schedule;
pub use straggler::StragglerPolicy;
pub use update::{StepReport, UpdateError, update};

// The environment writes the human state-goal rows the learner's conditioned
// trajectory head reads: one width for both.
const _: () = assert!(navthinker_env::HUMAN_STATE_DIM == navthinker_learner::HUMAN_STATE_DIM);

/// The networks of a checkpoint and the configuration they were trained
/// with (its stored `config`), ready to act.
pub fn load_checkpoint_agent(
    path: &std::path::Path,
    layers: &ConfigLayers,
) -> Result<(navthinker_learner::ActingNets, AppConfig), TrainError> {
    let ck = navthinker_runfiles::read_checkpoint(path)?;
    let text = ck.resume.get("config").ok_or_else(|| {
        navthinker_runfiles::RunsError::file(path, "the `resume` record has no config")
    })?;
    let cfg = layers.stored(text, &format!("{} (stored config)", path.display()))?;
    let (nets, _) =
        navthinker_learner::load_acting(&ck, path, &cfg.train.learner(), cfg.obs_shape())?;
    Ok((nets, cfg))
}
