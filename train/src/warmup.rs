//! Steps 1–2 of the pipeline before the first PPO update: warm-up data
//! (random moves in odd environments, noisy A* in even ones), the patch
//! encoder's pre-training (or a frozen encoder from a file), the replay
//! filled with the encoded warm-up sequences, and the world model's first
//! updates — each rank taking its share of every fixed budget.

use std::path::Path;
use std::time::Instant;

use navthinker_collective::Collective;
use navthinker_env::baselines::{Agent, Baseline};
use navthinker_env::{Action, HUMAN_STATE_DIM, VecEnv};
use navthinker_learner::config::TrajectoryTargets;
use navthinker_learner::targets::select_targets;
use navthinker_learner::{Learner, Ran, StepRows, done_or_return};
use navthinker_runfiles::{Metric, MetricsSink, WarmupMetrics};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::TrainError;
use crate::collector::Collector;
use crate::config::AppConfig;

/// `robot_steps` of the warm-up behaviour over `venv`: random moves in odd
/// environments, A* with a random move at probability `noise` in even ones
/// (STOP is never drawn at random, so episodes end by success, contact or timeout).
/// `stop` is asked before each step: when it says so, the collection ends
/// with [`Ran::Stopped`].
#[allow(clippy::too_many_arguments)]
pub fn collect_warmup(
    venv: &mut VecEnv,
    robot_steps: usize,
    noise: f32,
    rng: &mut ChaCha8Rng,
    humans: usize,
    horizon: usize,
    targets: TrajectoryTargets,
    stop: &dyn Fn() -> bool,
) -> Result<Ran<Vec<StepRows>>, TrainError> {
    let (envs, k) = (venv.num_envs(), venv.robots_per_env());
    let rows = envs * k;
    let mut agents: Vec<Box<dyn Agent>> = (0..envs).map(|_| Baseline::Astar.make()).collect();
    for (e, a) in agents.iter_mut().enumerate() {
        a.reset(venv.env(e));
    }
    let mut keep = vec![0.0f32; rows];
    let mut steps = Vec::new();
    for _ in 0..robot_steps.div_ceil(rows.max(1)) {
        if stop() {
            return Ok(Ran::Stopped("the warm-up's data collection"));
        }
        let mut actions = vec![Action::Stop; rows];
        for e in 0..envs {
            for j in 0..k {
                let env = venv.env(e);
                if !env.robots()[j].active {
                    continue;
                }
                let p = if e % 2 == 1 { 1.0 } else { noise };
                actions[e * k + j] = if rng.random::<f32>() < p {
                    Action::ALL[rng.random_range(1..4)]
                } else {
                    agents[e].act(env, j)
                };
            }
        }
        let b = &venv.buffers;
        let t = select_targets(
            targets,
            &b.human_future,
            &b.human_mask,
            &b.human_visible,
            rows,
            humans,
            horizon,
        );
        let mut step = StepRows {
            depth: b.depth.clone(),
            state: t.gather_state(&b.human_state, HUMAN_STATE_DIM, humans),
            future: t.future,
            mask: t.mask,
            keep: keep.clone(),
            actions: actions.iter().map(|&a| a as i64).collect(),
            rewards: Vec::new(),
            active: b.active.clone(),
        };
        venv.step(&actions, None)?;
        step.rewards = venv.buffers.reward.clone();
        steps.push(step);
        for e in 0..envs {
            let reset = venv.buffers.reset[e];
            for j in 0..k {
                keep[e * k + j] = if reset { 0.0 } else { 1.0 };
            }
            if reset {
                agents[e].reset(venv.env(e));
            }
        }
    }
    let _ = venv.take_finished();
    Ok(Ran::Done(steps))
}

/// Where the warm-up stands: a stage (`data collection`, `encoder pre-training`,
/// `world-model warm-up`),
/// its units done (robot-steps collected, pre-training steps, world-model
/// updates) and their total. Reported before each unit and once at the end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WarmupProgress {
    pub stage: &'static str,
    pub done: u64,
    pub total: u64,
    /// What a unit is (`robot-steps`, `steps`, `updates`).
    pub unit: &'static str,
}

/// A `stop` for one stage that reports each unit to `on_stage` first (every
/// call of `stop` is one unit of the stage), counted in steps of `per_call`.
fn ticking<'a>(
    p: WarmupProgress,
    per_call: u64,
    on_stage: &'a std::cell::RefCell<&mut dyn FnMut(&WarmupProgress)>,
    stop: &'a dyn Fn() -> bool,
) -> impl Fn() -> bool + 'a {
    let done = std::cell::Cell::new(0u64);
    move || {
        (on_stage.borrow_mut())(&WarmupProgress { done: done.get().min(p.total), ..p });
        done.set(done.get() + per_call);
        stop()
    }
}

/// The warm-up's progress reports and the job's `stop`, shared by its stages.
struct Stages<'a, 'b> {
    on_stage: std::cell::RefCell<&'a mut dyn FnMut(&WarmupProgress)>,
    stop: &'b dyn Fn() -> bool,
}

impl Stages<'_, '_> {
    /// A `stop` for stage `p` that reports each unit first (see [`ticking`]).
    fn ticking(&self, p: WarmupProgress, per_call: u64) -> impl Fn() -> bool + '_ {
        ticking(p, per_call, &self.on_stage, self.stop)
    }

    /// Reports stage `p` done.
    fn finished(&self, p: WarmupProgress) {
        (self.on_stage.borrow_mut())(&WarmupProgress { done: p.total, ..p })
    }
}

/// The warm-up, when the learner still needs it (world-model methods
/// before their first update). `encoder_file`: where to save the frozen
/// encoder (rank 0 of a run: the run's `encoder.bpk`). The environments
/// restart afterwards and the SPS clock starts. `stop` is asked at every
/// step of every stage: when the job is stopping, the warm-up ends with
/// [`Ran::Stopped`], the learner left part-way (drop it: there is nothing
/// to checkpoint before the first update).
#[allow(clippy::too_many_arguments)]
pub fn warmup(
    cfg: &AppConfig,
    learner: &mut Learner,
    collector: &mut Collector,
    collective: &mut dyn Collective,
    sink: &mut dyn MetricsSink,
    encoder_file: Option<&Path>,
    on_stage: &mut dyn FnMut(&WarmupProgress),
    stop: &dyn Fn() -> bool,
) -> Result<Ran<()>, TrainError> {
    if !learner.needs_warmup() {
        return Ok(Ran::Done(()));
    }
    let stages = Stages { on_stage: std::cell::RefCell::new(on_stage), stop };
    let t0 = Instant::now();
    let tc = &cfg.train;
    let ranks = collective.world_size().max(1);
    let dav2 = tc.encoder.kind == navthinker_learner::config::EncoderKind::Dav2Vits;
    let pretrain = tc.encoder.file.is_empty() && !dav2;
    let want = tc.world_model.warmup_steps.max(if pretrain { tc.encoder.frames } else { 0 });
    let steps =
        done_or_return!(warmup_data(cfg, learner, collector, want.div_ceil(ranks), &stages)?);
    if dav2 {
        load_dav2_encoder(learner, &tc.encoder.weights)?;
    } else if pretrain {
        done_or_return!(pretrain_encoder(cfg, learner, collective, sink, &steps, ranks, &stages)?);
    } else {
        learner.load_encoder(Path::new(&tc.encoder.file))?;
    }
    if let Some(p) = encoder_file {
        learner.save_encoder(p)?;
    }
    learner.fill_replay(&steps);
    let p = WarmupProgress {
        stage: "world-model warm-up",
        done: 0,
        total: tc.world_model.warmup_updates as u64,
        unit: "updates",
    };
    let wm = done_or_return!(learner.warmup_world_model(collective, &stages.ticking(p, 1))?);
    stages.finished(p);
    if let Some(s) = wm {
        sink.write(Metric::Warmup(WarmupMetrics {
            stage: "warmup_train".into(),
            latent: Some(f64::from(s.latent)),
            depth: Some(f64::from(s.depth)),
            trajectory: Some(f64::from(s.trajectory)),
            ..Default::default()
        }))?;
    }
    tracing::info!("warm-up and encoder: {:.1} s", t0.elapsed().as_secs_f64());
    collector.start_clock(learner.env_steps);
    let rank = collector.rank();
    collector.reset(learner, None, rank)?;
    Ok(Ran::Done(()))
}

/// Step 1: this rank's `robot_steps` of warm-up data ([`collect_warmup`]),
/// reported as the `data collection` stage.
fn warmup_data(
    cfg: &AppConfig,
    learner: &mut Learner,
    collector: &mut Collector,
    robot_steps: usize,
    stages: &Stages<'_, '_>,
) -> Result<Ran<Vec<StepRows>>, TrainError> {
    let tc = &cfg.train;
    let shape = learner.shape();
    let rows = collector.venv_mut().num_envs() * collector.venv_mut().robots_per_env();
    let data = WarmupProgress {
        stage: "data collection",
        done: 0,
        total: (robot_steps.div_ceil(rows.max(1)) * rows) as u64,
        unit: "robot-steps",
    };
    let steps = done_or_return!(collect_warmup(
        collector.venv_mut(),
        robot_steps,
        tc.encoder.astar_noise,
        &mut learner.rng,
        shape.humans,
        shape.horizon,
        tc.world_model.trajectory_targets,
        &stages.ticking(data, rows as u64),
    )?);
    stages.finished(data);
    Ok(Ran::Done(steps))
}

/// The frozen encoder from Depth-Anything-V2 ViT-S weights at `weights`, logged.
fn load_dav2_encoder(learner: &mut Learner, weights: &str) -> Result<(), TrainError> {
    let report = learner.load_dav2(Path::new(weights))?;
    let grid = match report.resampled_from {
        Some(m) => {
            format!("; its {m} x {m} position grid resampled to this input size, bicubic as DINOv2")
        }
        None => String::new(),
    };
    tracing::info!(
        "encoder: Depth-Anything-V2 ViT-S from {} ({} tensors; {} of the file's unused: its depth head{grid})",
        weights,
        report.applied,
        report.unused.len()
    );
    Ok(())
}

/// Step 2: the encoder pre-trained on this rank's share of the warm-up
/// frames in `steps`, reported as the `encoder pre-training` stage, logged
/// and written to `sink`.
fn pretrain_encoder(
    cfg: &AppConfig,
    learner: &mut Learner,
    collective: &mut dyn Collective,
    sink: &mut dyn MetricsSink,
    steps: &[StepRows],
    ranks: usize,
    stages: &Stages<'_, '_>,
) -> Result<Ran<()>, TrainError> {
    let tc = &cfg.train;
    let shape = learner.shape();
    let px = shape.side * shape.side;
    let frames: Vec<f32> = steps
        .iter()
        .flat_map(|s| s.depth.iter().copied())
        .take(tc.encoder.frames.div_ceil(ranks) * px)
        .collect();
    let p = WarmupProgress {
        stage: "encoder pre-training",
        done: 0,
        total: tc.encoder.steps as u64,
        unit: "steps",
    };
    let loss =
        done_or_return!(learner.pretrain_encoder(&frames, collective, &stages.ticking(p, 1))?);
    stages.finished(p);
    tracing::info!("encoder pre-trained: depth L1 {loss:.4}");
    sink.write(Metric::Warmup(WarmupMetrics {
        stage: "encoder_pretrain".into(),
        depth_l1: Some(f64::from(loss)),
        frames: Some((frames.len() / px) as u64),
        ..Default::default()
    }))?;
    Ok(Ran::Done(()))
}
