//! A training checkpoint evaluated on an episode set: its networks act, and
//! its own configuration decides the simulator's settings (a step budget
//! may be given instead of its own).

use std::path::Path;

use navthinker_env::{AssetCache, Dataset, EpisodeRecord};
use navthinker_learner::ActionChoice;

use crate::evaluate::run_episodes;
use crate::{ConfigLayers, TrainError, load_checkpoint_agent};

/// How a checkpoint is evaluated.
#[derive(Debug, Clone, Copy)]
pub struct CheckpointEval<'a> {
    pub path: &'a Path,
    /// This machine's paths over the checkpoint's configuration.
    pub layers: &'a ConfigLayers,
    /// Arg-max actions instead of sampled ones.
    pub greedy: bool,
    /// A step budget other than the checkpoint's own (`env.robot.max_steps`).
    pub max_steps: Option<u32>,
}

impl CheckpointEval<'_> {
    /// Every episode of `data` once; records in the set's order.
    pub fn run(
        &self,
        data: &Dataset,
        progress: &(dyn Fn() + Sync),
    ) -> Result<Vec<EpisodeRecord>, TrainError> {
        let (nets, cfg, assets) = self.load()?;
        run_episodes(
            &nets,
            &assets,
            data,
            cfg.train.num_envs.max(8),
            self.choice(),
            cfg.train.seed,
            progress,
        )
    }

    /// The action choice `greedy` asks for.
    pub fn choice(&self) -> ActionChoice {
        if self.greedy { ActionChoice::Greedy } else { ActionChoice::Sample }
    }

    /// The checkpoint's networks, its configuration (with the step budget
    /// applied) and the asset cache of its simulator settings.
    pub fn load(
        &self,
    ) -> Result<(navthinker_learner::ActingNets, crate::AppConfig, AssetCache), TrainError> {
        let (nets, mut cfg) = load_checkpoint_agent(self.path, self.layers)?;
        if let Some(m) = self.max_steps {
            cfg.env.robot.max_steps = m;
        }
        let assets = AssetCache::new(cfg.env.clone());
        Ok((nets, cfg, assets))
    }
}
