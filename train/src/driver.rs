//! The single-process driver: `navthinker train --in-process`. The same
//! [`Rank`] and the same training step as a cluster worker, with the
//! one-rank [`Local`] collective and the run's files written here.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use navthinker_collective::Local;
use navthinker_env::{AssetCache, EpisodeRecord, Summary};
use navthinker_learner::Ran;
use navthinker_runfiles::{
    BuildInfo, Checkpoint, MetricsWriter, RunsError, list_checkpoints, newest_checkpoint, topics,
    write_atomic,
};

use crate::TrainError;
use crate::collector::Control;
use crate::config::AppConfig;
use crate::dataset::load_splits;
use crate::messages::eval_message;
use crate::rank::Rank;
use crate::update::StepReport;

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct RunSpec {
    pub config: AppConfig,
    /// The resolved configuration as TOML (saved as `config.toml` and in every checkpoint).
    pub config_toml: String,
    pub run_dir: PathBuf,
    /// Continue from the newest readable checkpoint of `run_dir`.
    pub resume: bool,
    /// The build running it (heads `config.toml`, recorded in every checkpoint).
    pub build: BuildInfo,
}

/// What the progress display is told after each update.
#[derive(Debug, Clone, Copy, Default)]
pub struct Progress {
    pub update: u64,
    pub updates: u64,
    pub env_steps: u64,
    pub sps: f64,
    /// Success rate over the last 100 finished robot-episodes.
    pub recent_sr: f64,
    pub stage: &'static str,
    /// During the warm-up: how far its stage is.
    pub warmup: Option<crate::warmup::WarmupProgress>,
}

/// How a run ended.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    pub updates: u64,
    pub env_steps: u64,
    pub interrupted: bool,
    pub last_checkpoint: Option<PathBuf>,
    /// The last held-out evaluation (if any ran).
    pub last_eval: Option<Summary>,
    pub warnings: Vec<String>,
    /// Updates of this job whose trajectory reward (TrajR) was not 0.
    pub traj_reward_nonzero: u64,
    /// Updates this job trained.
    pub trained_updates: u64,
}

/// Train in this process until `train.updates`, or until `stop` is set
/// (then the rollout in flight is dropped and a checkpoint of the last
/// finished update is written).
pub fn train(
    spec: &RunSpec,
    stop: &AtomicBool,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<RunOutcome, TrainError> {
    spec.config.validate()?;
    let mut warnings = Vec::new();
    // Resume state first: it decides what the run directory's files become.
    let resumed = resume_state(spec, &mut warnings)?;
    let (mut t, mut metrics) = start(spec, resumed.as_ref(), &mut warnings)?;
    let updates = spec.config.train.updates;
    let mut collective = Local::single();
    // A stop during the warm-up ends the run at once: nothing is trained
    // yet, so there is no checkpoint to write.
    let warm = t.warmup(
        &mut collective,
        &mut metrics,
        true,
        &mut |w| {
            let stage = w.stage;
            on_progress(&Progress { updates, stage, warmup: Some(*w), ..Default::default() })
        },
        &|| stop.load(Ordering::Relaxed),
    )?;
    let mut run = Run {
        // The newest checkpoint known to be good: the one resumed from, then each written.
        last_checkpoint: resumed.map(|(p, _)| p),
        last_eval: None,
        interrupted: false,
        traj_reward_nonzero: 0,
        started_at: t.learner.update,
        warnings,
    };
    if let Ran::Stopped(during) = warm {
        tracing::info!(
            "stopped during {during}: no update was trained, so no checkpoint is written"
        );
        metrics.finish()?;
        run.interrupted = true;
        return Ok(run.outcome(&t));
    }
    while t.learner.update < updates {
        let stepped = t.step(
            &mut collective,
            &mut |_| if stop.load(Ordering::Relaxed) { Control::Abort } else { Control::Continue },
            &mut |_| {},
        );
        let Some(done) = stepped? else {
            run.interrupted = true;
            break;
        };
        run.record(&mut t, &done, &mut metrics)?;
        if t.diverged() {
            metrics.finish()?;
            return Err(TrainError::Diverged {
                update: t.learner.update,
                in_row: t.learner.nonfinite_in_row,
                last_checkpoint: run.last_checkpoint,
            });
        }
        run.after_update(&mut t, &done, &mut metrics, on_progress)?;
    }
    run.finish(&t, metrics)
}

/// The newest readable checkpoint to resume from (`spec.resume`); a fresh
/// run refuses a directory that has checkpoints already.
fn resume_state(
    spec: &RunSpec,
    warnings: &mut Vec<String>,
) -> Result<Option<(PathBuf, Checkpoint)>, TrainError> {
    let ck_dir = spec.run_dir.join("checkpoints");
    std::fs::create_dir_all(&ck_dir).map_err(|e| RunsError::io(&ck_dir, e))?;
    if !spec.resume {
        if !list_checkpoints(&ck_dir)?.is_empty() {
            return Err(RunsError::file(&spec.run_dir, "the run directory already has checkpoints: use --resume to continue it, or another --run-dir").into());
        }
        return Ok(None);
    }
    match newest_checkpoint(&ck_dir)? {
        Some((p, ck, w)) => {
            warnings.extend(w);
            Ok(Some((p, ck)))
        }
        None => Err(RunsError::file(&ck_dir, "no readable checkpoint to resume from").into()),
    }
}

/// The run's `config.toml`, its trainer (restored from `resumed`) and its
/// metrics file (kept up to the resumed update).
fn start(
    spec: &RunSpec,
    resumed: Option<&(PathBuf, Checkpoint)>,
    warnings: &mut Vec<String>,
) -> Result<(Rank, MetricsWriter), TrainError> {
    let (cfg, dir) = (&spec.config, &spec.run_dir);
    let header = spec.build.config_header(&cfg.train.backend);
    write_atomic(&dir.join("config.toml"), format!("{header}{}", spec.config_toml).as_bytes())?;
    let assets = Arc::new(AssetCache::new(cfg.env.clone()));
    let (train_data, val_data) = load_splits(cfg, &assets)?;
    let mut t = Rank::new(
        Arc::new(cfg.clone()),
        spec.config_toml.as_str().into(),
        dir,
        assets,
        Arc::new(train_data),
        Arc::new(val_data),
        0,
    )?
    .with_build(spec.build.clone());
    if let Some((p, ck)) = resumed {
        t.restore(ck, p, 0)?;
        let (u, steps) = (t.learner.update, t.learner.env_steps);
        tracing::info!("resuming {} at update {u}, {steps} env steps", p.display());
    }
    let path = dir.join("metrics.mcap");
    let metrics = MetricsWriter::create(&path, resumed.map(|_| t.learner.update))?;
    if let Some(p) = metrics.set_aside() {
        warnings.push(format!(
            "{}: not readable, kept as {}; the run's metrics start again here",
            path.display(),
            p.display()
        ));
    }
    Ok((t, metrics))
}

/// What a run has done so far.
struct Run {
    last_checkpoint: Option<PathBuf>,
    last_eval: Option<Summary>,
    interrupted: bool,
    traj_reward_nonzero: u64,
    /// The update the run started (or resumed) at.
    started_at: u64,
    warnings: Vec<String>,
}

impl Run {
    /// An update's messages and stats.
    fn record(
        &mut self,
        t: &mut Rank,
        done: &StepReport,
        metrics: &mut MetricsWriter,
    ) -> Result<(), TrainError> {
        t.step_messages(&done.collected, true, metrics)?;
        metrics
            .json(topics::TRAIN_STATS, &serde_json::to_value(&done.stats).unwrap_or_default())?;
        if done.stats.social_reward_mean != 0.0 {
            self.traj_reward_nonzero += 1;
        }
        Ok(())
    }

    /// After an update: the held-out evaluation and the checkpoint when
    /// due, the metrics flushed, the progress told.
    fn after_update(
        &mut self,
        t: &mut Rank,
        done: &StepReport,
        metrics: &mut MetricsWriter,
        on_progress: &mut dyn FnMut(&Progress),
    ) -> Result<(), TrainError> {
        let prog = |t: &Rank, stage| Progress {
            update: t.learner.update,
            updates: t.config().train.updates,
            env_steps: t.learner.env_steps,
            sps: done.stats.sps.unwrap_or(0.0),
            recent_sr: t.collector.recent_sr(),
            stage,
            warmup: None,
        };
        if t.eval_due() {
            on_progress(&prog(t, "eval"));
            let all: Vec<usize> = (0..t.val_data().episodes.len()).collect();
            let recs: Vec<EpisodeRecord> =
                t.evaluate_val(&all)?.into_iter().map(|(_, r)| r).collect();
            let (m, s) = eval_message(t.learner.update, t.learner.env_steps, &recs);
            metrics.json(topics::EVAL_VAL, &serde_json::to_value(&m).unwrap_or_default())?;
            self.last_eval = Some(s);
        }
        if t.checkpoint_due() && t.learner.update < t.config().train.updates {
            self.periodic_checkpoint(t);
        }
        if let Err(e) = metrics.flush() {
            // A full disk: the messages wait in memory, the next flush tries again.
            let (u, n) = (t.learner.update, metrics.pending());
            tracing::warn!("update {u}: {e} ({n} messages kept in memory)");
        }
        on_progress(&prog(t, "train"));
        Ok(())
    }

    /// A failed periodic checkpoint (a full disk, a read-only directory) does
    /// not end the run: it is said, and the next one is tried at its time.
    fn periodic_checkpoint(&mut self, t: &Rank) {
        match t.save_checkpoint() {
            Ok(p) => self.last_checkpoint = Some(p),
            Err(e) => {
                let w = format!(
                    "update {}: checkpoint not written ({e}); training goes on, the next one is due in {} updates",
                    t.learner.update,
                    t.config().train.checkpoint.every
                );
                tracing::warn!("{w}");
                self.warnings.push(w);
            }
        }
    }

    /// The last checkpoint (it must be written) and the metrics file closed.
    fn finish(mut self, t: &Rank, metrics: MetricsWriter) -> Result<RunOutcome, TrainError> {
        let u = t.learner.update;
        if u > 0 && (self.interrupted || (u > self.started_at && t.checkpoint_due())) {
            match t.save_checkpoint() {
                Ok(p) => self.last_checkpoint = Some(p),
                Err(e) => {
                    metrics.finish()?;
                    return Err(TrainError::FinalCheckpoint {
                        update: u,
                        message: e.to_string(),
                        last_checkpoint: self.last_checkpoint,
                    });
                }
            }
        }
        metrics.finish()?;
        Ok(self.outcome(t))
    }

    fn outcome(self, t: &Rank) -> RunOutcome {
        RunOutcome {
            updates: t.learner.update,
            env_steps: t.learner.env_steps,
            interrupted: self.interrupted,
            last_checkpoint: self.last_checkpoint,
            last_eval: self.last_eval,
            warnings: self.warnings,
            traj_reward_nonzero: self.traj_reward_nonzero,
            trained_updates: t.learner.update - self.started_at,
        }
    }
}
