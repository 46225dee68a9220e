//! The messages a training step leaves in `metrics.mcap` besides its stats:
//! finished episodes, held-out world-model metrics and pictures, the
//! held-out evaluation.

use navthinker_env::{EpisodeRecord, Summary};
use navthinker_learner::Learner;
use navthinker_runfiles::{
    DepthImage, EvalMessage, Metric, MetricsSink, TrainEpisode, WorldModelEval,
};

use crate::TrainError;
use crate::collector::{Collector, RolloutReport};
use crate::schedule::Schedule;

/// `/train/episodes`: every episode the rollout finished, tagged with the update it fed.
pub fn episode_messages(
    c: &RolloutReport,
    update: u64,
    env_steps: u64,
    sink: &mut dyn MetricsSink,
) -> Result<(), TrainError> {
    for rec in &c.episodes {
        let record = Some(rec.clone());
        sink.write(Metric::Episode(TrainEpisode { update, env_step: env_steps, record }))?;
    }
    Ok(())
}

/// Held-out world-model metrics and depth pictures, when `schedule` says
/// they are due after the learner's current update (pictures of the
/// current frame for methods without a world model).
pub fn world_messages(
    learner: &Learner,
    collector: &Collector,
    schedule: &Schedule,
    sink: &mut dyn MetricsSink,
) -> Result<(), TrainError> {
    let (update, env_step, side) = (learner.update, learner.env_steps, learner.shape().side);
    let image = |depth: &[f32]| DepthImage::square("robot", side, depth).at(update, env_step);
    if learner.has_replay() {
        if !schedule.world_eval_due(update) {
            return Ok(());
        }
        let Some((ev, held_out, target, predicted)) = learner.evaluate_world_model() else {
            return Ok(());
        };
        let eval = Some(ev);
        sink.write(Metric::WorldModel(WorldModelEval { update, env_step, held_out, eval }))?;
        if schedule.image_due(update) {
            sink.write(Metric::Depth(image(&target)))?;
            sink.write(Metric::PredictedDepth(image(&predicted)))?;
            if let Some(p) = collector.imagine_panel(learner)? {
                let panel = DepthImage::new("robot", p.width, p.height, &p.pixels);
                sink.write(Metric::Imagined(panel.at(update, env_step)))?;
            }
        }
    } else if schedule.image_due(update) {
        sink.write(Metric::Depth(image(&collector.depth()[..side * side])))?;
    }
    Ok(())
}

/// The `/eval/val` message of a set of records, and their summary.
pub fn eval_message(update: u64, env_steps: u64, recs: &[EpisodeRecord]) -> (EvalMessage, Summary) {
    let s = Summary::of(recs);
    (s.eval_message(update, env_steps), s)
}
