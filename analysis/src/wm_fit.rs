//! Training a world model offline on a checkpoint's own rollouts
//! (`navthinker wm-fit`): how many world-model steps, on how many windows,
//! at which learning rate, a predictive model needs, measured instead of
//! guessed; and the paper's Table V rows (which losses train the model) on
//! the same data.
//!
//! The checkpoint's policy runs `train_episodes` training episodes; every
//! step goes into a replay exactly as a training run's rollouts do (frozen
//! encoder features, depth, the trajectory targets, actions, rewards). A
//! world model (the checkpoint's, or fresh) then takes `steps` updates on
//! windows sampled from it, with the held-out metrics on the validation
//! episodes' windows every `eval_every` steps, and at the end the full
//! [`crate::wm_eval`] report on the validation episodes.

use std::path::Path;
use std::time::Instant;

use navthinker_collective::Local;
use navthinker_env::{AssetCache, Dataset};
use navthinker_learner::replay::{Replay, ReplayShape, ReplayStep, WindowBatch};
use navthinker_learner::targets::select_targets;
use navthinker_learner::world_model::{WorldEval, WorldStats, WorldTrainer, evaluate_world};
use navthinker_learner::{ActingNets, ActionChoice};
use navthinker_runfiles::Checkpoint;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::wm_eval::wm_eval;
use navthinker_train::evaluate::{ObservedStep, run_episodes_observed};
use navthinker_train::{AppConfig, TrainError};

/// Where the world model starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum FitInit {
    /// The checkpoint's world model, trained further.
    Checkpoint,
    /// The checkpoint's decoders with a fresh transition model.
    FreshTransition,
    /// Everything fresh (from `train.seed`).
    Fresh,
}

/// What [`wm_fit`] does.
#[derive(Debug, Clone)]
pub struct FitSettings {
    pub init: FitInit,
    pub steps: usize,
    /// Held-out metrics every this many steps (and at the end).
    pub eval_every: usize,
    /// At most this many held-out windows per report.
    pub eval_windows: usize,
    pub batch_episodes: usize,
}

/// One held-out report during the fit.
#[derive(Debug, Clone, Serialize)]
pub struct FitPoint {
    pub step: usize,
    pub seconds: f64,
    pub train: WorldStats,
    pub eval: WorldEval,
}

/// Everything the fit measured.
#[derive(Debug, Clone, Serialize)]
pub struct FitReport {
    /// Training windows the replay holds, and held-out ones.
    pub train_windows: usize,
    pub eval_windows: usize,
    /// Seconds of rollouts (both sets) and of the world-model steps.
    pub collect_seconds: f64,
    pub fit_seconds: f64,
    pub points: Vec<FitPoint>,
    /// The world model's full report on the validation episodes after the fit.
    pub report: navthinker_learner::wm_score::WmReport,
}

/// Roll `nets`' policy on `data`, every step into a replay of `batch · K` rows.
fn collect(
    nets: &ActingNets,
    cfg: &AppConfig,
    assets: &AssetCache,
    data: &Dataset,
    batch: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Replay, TrainError> {
    let shape = cfg.obs_shape();
    let net = cfg.train.learner().networks(shape)?;
    let k = data.episodes.first().map_or(1, |e| e.robots.len());
    let rows = batch.clamp(1, data.episodes.len().max(1)) * k;
    // Room for `batch` slots each running its share of the episodes to the step budget; a ring that
    // still overflows (very uneven slots) drops its oldest steps.
    let steps: usize =
        (data.episodes.len().div_ceil(batch.max(1)) + 1) * (cfg.env.robot.max_steps as usize + 1);
    let rshape = ReplayShape {
        rows,
        history: net.transition.history,
        frame: net.transition.patches * net.transition.d_model,
        pixels: shape.side * shape.side,
        humans: shape.humans,
        horizon: shape.horizon,
        state: net.trajectory.state_dim,
    };
    let mut replay = Replay::new(rshape, steps * rows);
    let mode = cfg.train.world_model.trajectory_targets;
    let mut observe = |s: &ObservedStep<'_>| {
        let t =
            select_targets(mode, s.future, s.mask, s.visible, rows, shape.humans, shape.horizon);
        let state = t.gather_state(s.state, rshape.state, shape.humans);
        replay.push(&ReplayStep {
            z: &s.acted.z,
            depth: s.depth,
            future: &t.future,
            mask: &t.mask,
            state: &state,
            keep: s.keep,
            actions: &s.acted.actions,
            rewards: s.rewards,
            active: s.live,
        });
    };
    let all: Vec<usize> = (0..data.episodes.len()).collect();
    run_episodes_observed(
        nets,
        assets,
        data,
        &all,
        batch,
        ActionChoice::Sample,
        cfg.train.seed,
        progress,
        Some(&mut observe),
    )?;
    Ok(replay)
}

/// The replays a fit trains and is judged on.
#[derive(Debug)]
pub struct FitData {
    pub replay: Replay,
    pub held: Replay,
    /// The held-out windows of the periodic reports.
    pub held_windows: WindowBatch,
    pub collect_seconds: f64,
    /// The checkpoint whose world model each fit starts from (read once).
    pub checkpoint: Checkpoint,
}

/// Roll `nets`' policy (the checkpoint's at `path`) on `train` and on
/// `val` into replays (at most `eval_windows` held-out windows for the
/// periodic reports).
#[allow(clippy::too_many_arguments)]
pub fn collect_fit_data(
    nets: &ActingNets,
    path: &Path,
    cfg: &AppConfig,
    assets: &AssetCache,
    train: &Dataset,
    val: &Dataset,
    s: &FitSettings,
    progress: &(dyn Fn() + Sync),
) -> Result<FitData, TrainError> {
    if nets.encoder.is_none() || nets.world.is_none() {
        return Err(TrainError::field(
            "checkpoint",
            "its method has no world model (wm-fit needs navthinker, navthinker-lookahead or navthinker-base)",
        ));
    }
    let t0 = Instant::now();
    let replay = collect(nets, cfg, assets, train, s.batch_episodes, progress)?;
    let held = collect(nets, cfg, assets, val, s.batch_episodes, progress)?;
    let picks = held.all_targets(s.eval_windows);
    if picks.is_empty() {
        return Err(TrainError::field(
            "--eval-episodes",
            "the validation rollouts gave no windows",
        ));
    }
    let held_windows = held.windows(&picks);
    let checkpoint = navthinker_runfiles::read_checkpoint(path)?;
    Ok(FitData {
        replay,
        held,
        held_windows,
        collect_seconds: t0.elapsed().as_secs_f64(),
        checkpoint,
    })
}

/// Fit a world model on `data` and judge it on `val` (whose rollouts made
/// `data.held`); `nets` and `cfg` are the checkpoint's at `path` (`data.checkpoint`; with any
/// overrides of `cfg.train.world_model`, which decides the batch, learning
/// rate, losses, decoder input and targets). `nets.world` is left holding
/// the fitted model.
#[allow(clippy::too_many_arguments)]
pub fn wm_fit(
    nets: &mut ActingNets,
    data: &FitData,
    path: &Path,
    cfg: &AppConfig,
    assets: &AssetCache,
    val: &Dataset,
    s: &FitSettings,
    progress: &(dyn Fn() + Sync),
    on_point: &mut dyn FnMut(&FitPoint),
) -> Result<FitReport, TrainError> {
    let lcfg = cfg.train.learner();
    let shape = cfg.obs_shape();
    let net = lcfg.networks(shape)?;
    let checkpoint_wm = navthinker_learner::load_world_model(&data.checkpoint, path, &lcfg, shape)?
        .ok_or_else(|| TrainError::field("checkpoint", "it has no `world-model.bpk`"))?;
    let device = lcfg
        .backend()?
        .train_device()
        .map_err(|e| TrainError::field("train.backend", e.to_string()))?;
    device.seed(lcfg.seed);
    let wm = match s.init {
        FitInit::Checkpoint => checkpoint_wm,
        FitInit::FreshTransition => {
            let mut w = checkpoint_wm;
            w.transition = net.transition.init(&device);
            w
        }
        FitInit::Fresh => net.init_world_model(&device),
    };
    let mut trainer = WorldTrainer::new(wm, &net, &lcfg.world_model, &device);
    let mut rng = ChaCha8Rng::seed_from_u64(lcfg.seed);
    let mut collective = Local::single();
    let inner = device.clone().inner();
    let kind = lcfg.world_model.transition;
    let mut points = Vec::new();
    let mut last = WorldStats::default();
    let mut fit_seconds = 0.0;
    for step in 0..=s.steps {
        if step % s.eval_every.max(1) == 0 || step == s.steps {
            let (eval, _) = evaluate_world(
                &trainer.inference(),
                kind,
                &data.held_windows,
                &data.held.shape,
                &net,
                &inner,
            );
            let p = FitPoint { step, seconds: fit_seconds, train: last, eval };
            on_point(&p);
            points.push(p);
        }
        if step == s.steps {
            break;
        }
        let b = data.replay.sample(lcfg.world_model.batch, &mut rng).ok_or_else(|| {
            TrainError::field("--train-episodes", "the training rollouts gave no windows")
        })?;
        let t = Instant::now();
        last = trainer.step(&b, &data.replay.shape, &mut collective)?;
        fit_seconds += t.elapsed().as_secs_f64();
    }
    nets.world = Some(trainer.inference());
    let ev = wm_eval(nets, cfg, assets, val, s.batch_episodes, ActionChoice::Sample, progress)?;
    Ok(FitReport {
        train_windows: data.replay.all_targets(usize::MAX).len(),
        eval_windows: data.held_windows.size,
        collect_seconds: data.collect_seconds,
        fit_seconds,
        points,
        report: ev.report,
    })
}
