//! What only the analysis commands need, kept out of the training path (a
//! worker does not compile it): Foxglove replays of episodes (`eval --mcap`,
//! and the 3D topics of `serve`'s session logs), the world model judged on
//! its policy's rollouts (Table V, `wm-eval`) and fitted offline on them
//! (`wm-fit`), and a checkpoint's evaluation with replays.

pub mod foxglove;
pub mod wm_eval;
pub mod wm_fit;

pub use wm_eval::{WmEvaluation, wm_eval};

use std::path::Path;

use navthinker_env::{Dataset, EpisodeRecord};
use navthinker_train::evaluate::run_episodes_watched;
use navthinker_train::{CheckpointEval, TrainError};

use foxglove::PolicyReplays;

/// [`CheckpointEval::run`], writing the Foxglove replays of the first
/// `replayed` episodes into `dir` under the agent name `agent` (the same records).
pub fn run_replayed(
    ev: &CheckpointEval,
    data: &Dataset,
    dir: &Path,
    agent: &str,
    replayed: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<EpisodeRecord>, TrainError> {
    let (nets, cfg, assets) = ev.load()?;
    let threshold = cfg.train.traj_reward.presence_threshold;
    let ids = data.episodes.iter().take(replayed).map(|e| e.episode_id.clone()).collect();
    let mut watch = PolicyReplays::new(dir, agent, ids, threshold);
    let all: Vec<usize> = (0..data.episodes.len()).collect();
    let recs = run_episodes_watched(
        &nets,
        &assets,
        data,
        &all,
        cfg.train.num_envs.max(8),
        ev.choice(),
        cfg.train.seed,
        progress,
        &mut watch,
        threshold,
    )?;
    Ok(recs.into_iter().map(|(_, r)| r).collect())
}
