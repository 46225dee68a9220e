//! [`Rank`]: the components of one rank wired together in one place —
//! the learner (algorithm state), the collector (environments over this
//! rank's shard), the validation episodes and the schedule — with what the
//! drivers do with them. The single-process driver ([`crate::train`]) and a
//! cluster worker both hold one.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use navthinker_collective::Collective;
use navthinker_env::{AssetCache, Dataset, EpisodeRecord};
use navthinker_learner::{ActionChoice, Learner};
use navthinker_runfiles::{
    BuildInfo, Checkpoint, MetricsSink, ResumeRecord, extend_builds, write_checkpoint,
};

use crate::TrainError;
use crate::collector::{Collector, Control, RolloutReport};
use crate::config::AppConfig;
use crate::evaluate::run_episodes_at;
use crate::messages::{episode_messages, world_messages};
use crate::schedule::Schedule;
use crate::update::{StepReport, UpdateError, update};
use crate::warmup::warmup;

/// One rank of a run.
#[derive(Debug)]
pub struct Rank {
    pub learner: Learner,
    pub collector: Collector,
    pub schedule: Schedule,
    cfg: Arc<AppConfig>,
    config_toml: Arc<str>,
    run_dir: PathBuf,
    assets: Arc<AssetCache>,
    val: Arc<Dataset>,
    /// The build this process runs (recorded in checkpoints), when known.
    build: Option<BuildInfo>,
    /// The builds that trained the restored checkpoint, oldest first.
    builds_before: Vec<BuildInfo>,
}

impl Rank {
    /// The run's configuration.
    pub fn config(&self) -> &AppConfig {
        &self.cfg
    }

    /// Fresh networks from `train.seed` (the same on every rank), environments
    /// over `train_data` (this rank's shard); `rank` separates the episode
    /// streams and sampling streams of ranks.
    pub fn new(
        cfg: Arc<AppConfig>,
        config_toml: Arc<str>,
        run_dir: &Path,
        assets: Arc<AssetCache>,
        train_data: Arc<Dataset>,
        val: Arc<Dataset>,
        rank: u64,
    ) -> Result<Rank, TrainError> {
        cfg.validate()?;
        if train_data.episodes.is_empty() {
            return Err(TrainError::field(
                "train.episodes.train",
                "no training episodes in this shard",
            ));
        }
        let tc = &cfg.train;
        let robots = train_data.episodes[0].robots.len();
        if robots == 0 {
            return Err(TrainError::field(
                "train.episodes.train",
                format!("episode {} has no robots", train_data.episodes[0].episode_id),
            ));
        }
        let learner = Learner::new(&tc.learner(), cfg.obs_shape(), tc.num_envs * robots, rank)?;
        let collector =
            Collector::new(&learner, assets.clone(), train_data, tc.num_envs, tc.seed, rank)?;
        Ok(Rank {
            learner,
            collector,
            schedule: Schedule::of(tc),
            cfg,
            config_toml,
            run_dir: run_dir.to_path_buf(),
            assets,
            val,
            build: None,
            builds_before: Vec::new(),
        })
    }

    /// Record `build` in every checkpoint this trainer writes, after the
    /// builds that trained the checkpoint it was restored from.
    pub fn with_build(mut self, build: BuildInfo) -> Rank {
        self.build = Some(build);
        self
    }

    /// The builds that trained the run up to now, oldest first.
    pub fn builds(&self) -> Vec<BuildInfo> {
        let mut h = self.builds_before.clone();
        if let Some(b) = &self.build {
            extend_builds(&mut h, b);
        }
        h
    }

    pub fn val_data(&self) -> &Dataset {
        &self.val
    }

    /// The warm-up, if still to run (see [`crate::warmup::warmup`]); with
    /// `write_files` the frozen encoder goes to the run's `encoder.bpk`;
    /// `stop` ends it early when the job is stopping.
    pub fn warmup(
        &mut self,
        collective: &mut dyn Collective,
        sink: &mut dyn MetricsSink,
        write_files: bool,
        on_stage: &mut dyn FnMut(&crate::warmup::WarmupProgress),
        stop: &dyn Fn() -> bool,
    ) -> Result<navthinker_learner::Ran<()>, TrainError> {
        let file = write_files.then(|| self.run_dir.join("encoder.bpk"));
        warmup(
            &self.cfg,
            &mut self.learner,
            &mut self.collector,
            collective,
            sink,
            file.as_deref(),
            on_stage,
            stop,
        )
    }

    /// One training step ([`crate::update::update`]).
    pub fn step(
        &mut self,
        collective: &mut dyn Collective,
        control: &mut dyn FnMut(usize) -> Control,
        after_rollout: &mut dyn FnMut(&RolloutReport),
    ) -> Result<Option<StepReport>, UpdateError> {
        update(&mut self.learner, &mut self.collector, collective, control, after_rollout)
    }

    /// The messages of a finished step besides its stats: its episodes and
    /// (`world`: on rank 0) the due world-model metrics and pictures.
    pub fn step_messages(
        &self,
        c: &RolloutReport,
        world: bool,
        sink: &mut dyn MetricsSink,
    ) -> Result<(), TrainError> {
        episode_messages(c, self.learner.update, self.learner.env_steps, sink)?;
        if world {
            world_messages(&self.learner, &self.collector, &self.schedule, sink)?;
        }
        Ok(())
    }

    /// Whether the held-out evaluation is due after the current update.
    pub fn eval_due(&self) -> bool {
        !self.val.episodes.is_empty() && self.schedule.eval_due(self.learner.update)
    }

    /// `train.max_nonfinite_updates` updates in a row had a step skipped
    /// for a non-finite gradient: the run must stop.
    pub fn diverged(&self) -> bool {
        self.learner.nonfinite_in_row >= self.cfg.train.max_nonfinite_updates
    }

    pub fn checkpoint_due(&self) -> bool {
        self.schedule.checkpoint_due(self.learner.update)
    }

    /// Run the validation episodes at `indices` with the current policy.
    pub fn evaluate_val(
        &self,
        indices: &[usize],
    ) -> Result<Vec<(usize, EpisodeRecord)>, TrainError> {
        let tc = &self.cfg.train;
        let choice = if tc.eval.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
        run_episodes_at(
            &self.learner.acting_nets(),
            &self.assets,
            &self.val,
            indices,
            tc.num_envs.max(8),
            choice,
            tc.seed,
            &|| {},
        )
    }

    /// The whole state as a checkpoint.
    pub fn snapshot(&self) -> Result<Checkpoint, TrainError> {
        let mut ck = self.learner.snapshot(&self.config_toml)?;
        ck.set_builds(&self.builds());
        Ok(ck)
    }

    /// Write `checkpoints/ckpt-<update>.mcap` (keeping the newest `train.checkpoint.keep`).
    pub fn save_checkpoint(&self) -> Result<PathBuf, TrainError> {
        Ok(write_checkpoint(
            &self.run_dir.join("checkpoints"),
            self.learner.update,
            &self.snapshot()?,
            self.cfg.train.checkpoint.keep,
        )?)
    }

    /// Restore a checkpoint as rank `rank` (0 continues its sampling stream
    /// exactly); the environments restart over the current shard.
    pub fn restore(&mut self, ck: &Checkpoint, path: &Path, rank: u64) -> Result<(), TrainError> {
        self.learner.restore(ck, path, rank)?;
        self.builds_before = ResumeRecord::of(ck, path)?.builds;
        self.collector.start_clock(self.learner.env_steps);
        self.collector.reset(&self.learner, None, rank)
    }

    /// New environments over `shard` (when given) for `rank`, fresh recurrent state.
    pub fn reset_envs(&mut self, shard: Option<Arc<Dataset>>, rank: u64) -> Result<(), TrainError> {
        self.collector.reset(&self.learner, shard, rank)
    }
}
