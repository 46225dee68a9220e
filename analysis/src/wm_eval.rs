//! The world model of a checkpoint judged on its own policy's rollouts
//! (`navthinker wm-eval`, the paper's Table V protocol): the policy runs
//! held-out episodes, and every step's imagination of the action taken is
//! scored against the next observation, beside the copy-last-frame and
//! constant-velocity baselines (see [`navthinker_learner::wm_score`]).

use navthinker_env::{AssetCache, Dataset, EpisodeRecord};
use navthinker_learner::targets::select_targets;
use navthinker_learner::wm_score::{ScoredStep, WmReport, WmScorer, to_world};
use navthinker_learner::{ActingNets, ActionChoice};

use navthinker_train::evaluate::{ObservedStep, run_episodes_observed};
use navthinker_train::{AppConfig, TrainError};

/// What [`wm_eval`] measured.
#[derive(Debug, Clone)]
pub struct WmEvaluation {
    pub report: WmReport,
    pub records: Vec<EpisodeRecord>,
}

/// Run `data`'s episodes with `nets` (the checkpoint trained with `cfg`),
/// `batch` at a time, and score its world model on every step.
pub fn wm_eval(
    nets: &ActingNets,
    cfg: &AppConfig,
    assets: &AssetCache,
    data: &Dataset,
    batch: usize,
    choice: ActionChoice,
    progress: &(dyn Fn() + Sync),
) -> Result<WmEvaluation, TrainError> {
    let Some(wm) = nets.world.as_ref() else {
        return Err(TrainError::field(
            "checkpoint",
            "its method has no world model (wm-eval needs navthinker, navthinker-lookahead or navthinker-base)",
        ));
    };
    if nets.encoder.is_none() {
        return Err(TrainError::field("checkpoint", "it has no frozen encoder"));
    }
    let shape = cfg.obs_shape();
    let net = cfg.train.learner().networks(shape)?;
    let (p, d) = (net.transition.patches, net.transition.d_model);
    let (nh, t) = (shape.humans, shape.horizon);
    let na = net.policy.num_actions;
    let k = data.episodes.first().map_or(1, |e| e.robots.len());
    let rows = batch.clamp(1, data.episodes.len().max(1)) * k;
    let mode = cfg.train.world_model.trajectory_targets;
    let mut probe =
        WmScorer::new(rows, p * d, shape.side * shape.side, nh, t, na, nets.device.clone());
    let mut observe = |s: &ObservedStep<'_>| {
        let Some(imagined) = s.context.and_then(|ctx| nets.imagine_context(ctx)) else { return };
        let targets = select_targets(mode, s.future, s.mask, s.visible, rows, nh, t);
        let state = targets.gather_state(
            s.state,
            if s.state.is_empty() { 0 } else { navthinker_env::HUMAN_STATE_DIM },
            nh,
        );
        let per = (t + 1) * 2;
        let mut humans_world = Vec::with_capacity(rows * nh * 2);
        for r in 0..rows {
            for i in 0..nh {
                let q = &s.future[(r * nh + i) * per..(r * nh + i) * per + 2];
                humans_world.extend_from_slice(&to_world(&s.pose[r * 3..r * 3 + 3], [q[0], q[1]]));
            }
        }
        let step = ScoredStep {
            z: &s.acted.z,
            depth: s.depth,
            imagined: &imagined,
            targets: &targets,
            state: &state,
            humans_world: &humans_world,
            pose: s.pose,
            keep: s.keep,
            live: s.live,
            actions: &s.acted.actions,
        };
        probe.observe(wm, &step, p);
    };
    let all: Vec<usize> = (0..data.episodes.len()).collect();
    let records = run_episodes_observed(
        nets,
        assets,
        data,
        &all,
        batch,
        choice,
        cfg.train.seed,
        progress,
        Some(&mut observe),
    )?;
    Ok(WmEvaluation {
        report: probe.report(),
        records: records.into_iter().map(|(_, r)| r).collect(),
    })
}
