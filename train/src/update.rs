//! The training step, one function for both drivers: collect a rollout →
//! count the robot-steps of every rank → GAE + PPO → world model → stats.
//! The single-process driver calls it with [`Local::single`], a cluster
//! worker with its ring; everything that differs between them (how a
//! rollout is cut short, what is told to a coordinator) comes in through
//! `control` and `after_rollout`.
//!
//! [`Local::single`]: navthinker_collective::Local::single

use navthinker_collective::{Collective, CollectiveError};
use navthinker_learner::{LearnReport, Learner, LearnerError};
use navthinker_runfiles::TrainStats;

use crate::TrainError;
use crate::collector::{Collector, Control, RolloutReport};

/// A finished training step.
#[derive(Debug)]
pub struct StepReport {
    pub collected: RolloutReport,
    /// This rank's `/train/stats` of the update.
    pub stats: TrainStats,
}

/// Where a training step failed; it decides what the state is worth.
#[derive(Debug, thiserror::Error)]
pub enum UpdateError {
    /// Collecting the rollout failed (the simulator refused a step).
    #[error("collecting the rollout: {0}")]
    Collect(TrainError),
    /// Counting the ranks' robot-steps failed: no weight has moved, the state is still usable.
    #[error("counting the ranks' robot-steps: {0}")]
    Counters(CollectiveError),
    /// The update itself failed part-way through its optimizer steps: the state must be replaced.
    #[error("learning: {0}")]
    Learn(LearnerError),
}

/// One training step. `control(steps_done)` is asked before each rollout
/// step; `after_rollout` runs once the rollout is complete (or preempted),
/// before any rank communicates. `Ok(None)`: the rollout was aborted and
/// nothing was learned.
pub fn update(
    learner: &mut Learner,
    collector: &mut Collector,
    collective: &mut dyn Collective,
    control: &mut dyn FnMut(usize) -> Control,
    after_rollout: &mut dyn FnMut(&RolloutReport),
) -> Result<Option<StepReport>, UpdateError> {
    let collected = collector.collect(learner, control).map_err(UpdateError::Collect)?;
    if collected.aborted {
        return Ok(None);
    }
    after_rollout(&collected);
    // Everyone's robot-steps (also the first sign of a dead peer, before any weight moves).
    let global =
        collective.sum_counters(&[collected.robot_steps as f64]).map_err(UpdateError::Counters)?;
    let global = global.first().copied().unwrap_or(0.0) as u64;
    let robots = collector.robots();
    let learned = learner
        .learn(&mut collector.storage, robots, global, collective)
        .map_err(UpdateError::Learn)?;
    let stats = stats(learner, collector, &collected, &learned);
    tracing::info!(
        "update {} done: {} env steps, {:.1} SPS, recent SR {:.2}, collect {:.2} s, PPO {:.2} s, world model {:.2} s",
        learner.update,
        learner.env_steps,
        stats.sps.unwrap_or(0.0),
        stats.recent_sr,
        collected.seconds,
        learned.ppo_seconds,
        learned.world_seconds
    );
    Ok(Some(StepReport { collected, stats }))
}

/// This rank's stats of the update just learned.
fn stats(
    learner: &Learner,
    collector: &Collector,
    c: &RolloutReport,
    l: &LearnReport,
) -> TrainStats {
    let rollout = &collector.storage;
    let n = (rollout.len * rollout.rows).max(1) as f64;
    let p = &l.ppo;
    let falcon = learner.method().uses_falcon_heads();
    let w = l.world;
    let ev = f64::from(p.explained_variance);
    TrainStats {
        update: learner.update,
        env_step: learner.env_steps,
        policy: p.policy.into(),
        value: p.value.into(),
        entropy: p.entropy.into(),
        approx_kl: p.approx_kl.into(),
        clipfrac: p.clipfrac.into(),
        explained_variance: ev.is_finite().then_some(ev),
        grad_norm: p.grad_norm.into(),
        nonfinite_steps: (l.nonfinite_steps > 0).then_some(f64::from(l.nonfinite_steps)),
        aux_count: falcon.then_some(p.aux_count.into()),
        aux_position: falcon.then_some(p.aux_position.into()),
        aux_future: falcon.then_some(p.aux_future.into()),
        sps: Some(collector.sps(learner.env_steps)),
        lr: l.lr,
        rollout_steps: rollout.len as f64,
        recent_sr: collector.recent_sr(),
        episodes: c.episodes.len() as f64,
        reward_mean: rollout.rewards[..rollout.len * rollout.rows]
            .iter()
            .map(|&x| f64::from(x))
            .sum::<f64>()
            / n,
        social_reward_mean: c.social_sum / n,
        collect_s: c.seconds,
        env_s: c.env_seconds,
        world_model_acting_s: c.world_seconds,
        policy_acting_s: c.policy_seconds,
        ppo_update_s: l.ppo_seconds,
        wm_update_s: l.world_seconds,
        wm_latent: w.map(|s| s.latent.into()),
        wm_depth_l1: w.map(|s| s.depth.into()),
        wm_trajectory: w.map(|s| s.trajectory.into()),
        wm_presence: w.map(|s| s.presence.into()),
        wm_reward: w.map(|s| s.reward.into()),
        wm_grad_norm: w.map(|s| s.grad_norm.into()),
        ..Default::default()
    }
}
