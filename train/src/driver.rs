//! The single-process driver: `navthinker train --in-process`. The same
//! [`Trainer`] and the same training step as a cluster worker, with the
//! one-rank [`Local`] collective and the run's files written here.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use navthinker_collective::Local;
use navthinker_env::{AssetCache, EpisodeRecord, Summary};
use navthinker_learner::Ran;
use navthinker_runfiles::{
    BuildInfo, MetricsWriter, list_checkpoints, newest_checkpoint, topics, write_atomic,
};

use crate::TrainError;
use crate::collector::Control;
use crate::config::AppConfig;
use crate::dataset::load_splits;
use crate::messages::eval_message;
use crate::trainer::Trainer;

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
    let cfg = &spec.config;
    cfg.validate()?;
    let tc = &cfg.train;
    let dir = &spec.run_dir;
    let ck_dir = dir.join("checkpoints");
    std::fs::create_dir_all(&ck_dir).map_err(|e| navthinker_runfiles::RunsError::io(&ck_dir, e))?;
    let mut warnings = Vec::new();
    // Resume state first: it decides what the run directory's files become.
    let resumed = if spec.resume {
        match newest_checkpoint(&ck_dir)? {
            Some((p, ck, w)) => {
                warnings.extend(w);
                Some((p, ck))
            }
            None => {
                return Err(navthinker_runfiles::RunsError::file(
                    &ck_dir,
                    "no readable checkpoint to resume from",
                )
                .into());
            }
        }
    } else {
        if !list_checkpoints(&ck_dir)?.is_empty() {
            return Err(navthinker_runfiles::RunsError::file(dir, "the run directory already has checkpoints: use --resume to continue it, or another --run-dir").into());
        }
        None
    };
    let header = spec.build.config_header(&cfg.train.backend);
    write_atomic(&dir.join("config.toml"), format!("{header}{}", spec.config_toml).as_bytes())?;
    let assets = Arc::new(AssetCache::new(cfg.env.clone()));
    let (train_data, val_data) = load_splits(cfg, &assets)?;
    let mut t = Trainer::new(
        Arc::new(cfg.clone()),
        spec.config_toml.as_str().into(),
        dir,
        assets,
        Arc::new(train_data),
        Arc::new(val_data),
        0,
    )?
    .with_build(spec.build.clone());
    if let Some((p, ck)) = &resumed {
        t.restore(ck, p, 0)?;
        tracing::info!(
            "resuming {} at update {}, {} env steps",
            p.display(),
            t.learner.update,
            t.learner.env_steps
        );
    }
    let mut metrics = MetricsWriter::create(
        &dir.join("metrics.mcap"),
        resumed.as_ref().map(|_| t.learner.update),
    )?;
    if let Some(p) = metrics.set_aside() {
        warnings.push(format!(
            "{}: not readable, kept as {}; the run's metrics start again here",
            dir.join("metrics.mcap").display(),
            p.display()
        ));
    }
    let updates = tc.updates;
    let mut collective = Local::single();
    // A stop during the warm-up ends the run at once: nothing is trained
    // yet, so there is no checkpoint to write.
    match t.warmup(
        &mut collective,
        &mut metrics,
        true,
        &mut |w| {
            on_progress(&Progress {
                updates,
                stage: w.stage,
                warmup: Some(*w),
                ..Default::default()
            })
        },
        &|| stop.load(Ordering::Relaxed),
    )? {
        Ran::Stopped(during) => {
            tracing::info!(
                "stopped during {during}: no update was trained, so no checkpoint is written"
            );
            metrics.finish()?;
            let last_checkpoint = resumed.as_ref().map(|(p, _)| p.clone());
            return Ok(RunOutcome {
                updates: t.learner.update,
                env_steps: t.learner.env_steps,
                interrupted: true,
                last_checkpoint,
                last_eval: None,
                warnings,
                traj_reward_nonzero: 0,
                trained_updates: 0,
            });
        }
        Ran::Done(()) => {}
    }

    // The newest checkpoint known to be good: the one resumed from, then each written.
    let (mut last_ckpt, mut last_eval, mut interrupted) =
        (resumed.as_ref().map(|(p, _)| p.clone()), None, false);
    let started_at = t.learner.update;
    let mut traj_reward_nonzero = 0;
    while t.learner.update < updates {
        let stepped = t.step(
            &mut collective,
            &mut |_| if stop.load(Ordering::Relaxed) { Control::Abort } else { Control::Continue },
            &mut |_| {},
        );
        let Some(done) = stepped? else {
            interrupted = true;
            break;
        };
        t.step_messages(&done.collected, true, &mut metrics)?;
        metrics
            .json(topics::TRAIN_STATS, &serde_json::to_value(&done.stats).unwrap_or_default())?;
        if done.stats.social_reward_mean != 0.0 {
            traj_reward_nonzero += 1;
        }
        if t.diverged() {
            metrics.finish()?;
            return Err(TrainError::Diverged {
                update: t.learner.update,
                in_row: t.learner.nonfinite_in_row,
                last_checkpoint: last_ckpt,
            });
        }
        let prog = |t: &Trainer, stage| Progress {
            update: t.learner.update,
            updates,
            env_steps: t.learner.env_steps,
            sps: done.stats.sps.unwrap_or(0.0),
            recent_sr: t.collector.recent_sr(),
            stage,
            warmup: None,
        };
        if t.eval_due() {
            on_progress(&prog(&t, "eval"));
            let all: Vec<usize> = (0..t.val_data().episodes.len()).collect();
            let recs: Vec<EpisodeRecord> =
                t.evaluate_val(&all)?.into_iter().map(|(_, r)| r).collect();
            let (m, s) = eval_message(t.learner.update, t.learner.env_steps, &recs);
            metrics.json(topics::EVAL_VAL, &serde_json::to_value(&m).unwrap_or_default())?;
            last_eval = Some(s);
        }
        if t.checkpoint_due() && t.learner.update < updates {
            // A failed periodic checkpoint (a full disk, a read-only directory) does not end
            // the run: it is said, and the next one is tried at its time. The final one must be written.
            match t.save_checkpoint() {
                Ok(p) => last_ckpt = Some(p),
                Err(e) => {
                    let w = format!(
                        "update {}: checkpoint not written ({e}); training goes on, the next one is due in {} updates",
                        t.learner.update, tc.checkpoint.every
                    );
                    tracing::warn!("{w}");
                    warnings.push(w);
                }
            }
        }
        if let Err(e) = metrics.flush() {
            // A full disk: the messages wait in memory, the next flush tries again.
            tracing::warn!(
                "update {}: {e} ({} messages kept in memory)",
                t.learner.update,
                metrics.pending()
            );
        }
        on_progress(&prog(&t, "train"));
    }
    if t.learner.update > 0
        && (interrupted || (t.learner.update > started_at && t.checkpoint_due()))
    {
        match t.save_checkpoint() {
            Ok(p) => last_ckpt = Some(p),
            Err(e) => {
                metrics.finish()?;
                return Err(TrainError::FinalCheckpoint {
                    update: t.learner.update,
                    message: e.to_string(),
                    last_checkpoint: last_ckpt,
                });
            }
        }
    }
    metrics.finish()?;
    let trained_updates = t.learner.update - started_at;
    Ok(RunOutcome {
        updates: t.learner.update,
        env_steps: t.learner.env_steps,
        interrupted,
        last_checkpoint: last_ckpt,
        last_eval,
        warnings,
        traj_reward_nonzero,
        trained_updates,
    })
}
