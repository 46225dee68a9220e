//! [`Learner`]: one rank's algorithm state — networks and their optimizers,
//! the frozen encoder, the world model's replay, counters and the sampling
//! RNG — and what is done with it: learning from a rollout, the encoder's
//! pre-training and the world model's warm-up, checkpoints that resume
//! bit-exactly. It never sees the simulator: rollouts arrive as
//! [`RolloutStorage`], world-model data as [`StepRows`], and every gradient
//! goes through the [`Collective`] it is handed.

use std::path::Path;
use std::time::Instant;

use burn::module::Module;
use burn::optim::AdamConfig;
use burn::store::ModuleRecord;
use burn::tensor::Device;
use navthinker_collective::Collective;
use navthinker_model::grads::{flatten_params, param_hash};
use navthinker_model::{NetworksConfig, PatchEncoder};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::LearnerError;
use crate::Ran;
use crate::acting::ActingNets;
use crate::actor_critic::ActorCritic;
use crate::config::{LearnerConfig, Method};
use crate::encoder::{EncoderPretrainer, freeze, pretrain_encoder};
use crate::ppo::{PpoStats, PpoTrainer};
use crate::replay::{Replay, ReplayShape, ReplayStep};
use crate::rollout::RolloutStorage;
use crate::tensors::{tensor, to_vec};
use crate::world_model::{WorldEval, WorldStats, WorldTrainer, evaluate_world};

mod checkpoint;
pub use checkpoint::{load_acting, load_world_model};

/// What the observations look like: depth side and the privileged human
/// targets' sizes (humans × future steps).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsShape {
    pub side: usize,
    pub humans: usize,
    pub horizon: usize,
}

/// One time step of every row, owned, as the world model's replay takes it.
#[derive(Debug, Clone, Default)]
pub struct StepRows {
    /// `[rows, S·S]` depth in [0, 1].
    pub depth: Vec<f32>,
    /// `[rows, humans, horizon, 2]` human positions after this step (robot frame).
    pub future: Vec<f32>,
    /// `[rows, humans]`.
    pub mask: Vec<f32>,
    /// `[rows, humans, HUMAN_STATE_DIM]`: the state-goal rows of the target
    /// slots, for a conditioned trajectory head (empty otherwise).
    pub state: Vec<f32>,
    /// 0 where this step starts an episode.
    pub keep: Vec<f32>,
    pub actions: Vec<i64>,
    pub rewards: Vec<f32>,
    pub active: Vec<bool>,
}

/// What one [`Learner::learn`] did.
#[derive(Debug, Clone, Copy, Default)]
pub struct LearnReport {
    pub lr: f64,
    pub ppo: PpoStats,
    /// The last world-model update's losses (world-model methods, when the replay had windows).
    pub world: Option<WorldStats>,
    pub ppo_seconds: f64,
    pub world_seconds: f64,
    /// Optimizer steps (PPO and world model) skipped for a non-finite gradient.
    pub nonfinite_steps: u32,
}

/// One rank's algorithm state.
pub struct Learner {
    cfg: LearnerConfig,
    net: NetworksConfig,
    shape: ObsShape,
    device: Device,
    inner: Device,
    ppo: PpoTrainer,
    world: Option<WorldTrainer>,
    encoder: Option<PatchEncoder>,
    /// Updates finished.
    pub update: u64,
    /// Robot-steps learned from, over all ranks.
    pub env_steps: u64,
    /// Updates in a row, up to the last, in which an optimizer step was
    /// skipped for a non-finite gradient (the same on every rank).
    pub nonfinite_in_row: u32,
    /// The sampling stream (actions, minibatch order, replay windows).
    pub rng: ChaCha8Rng,
    /// This rank's stream offset (0 for rank 0: its stream is the checkpoint's own).
    stream_offset: u64,
    rows: usize,
    /// Rows kept out of world-model training for held-out metrics.
    held_out_rows: usize,
    replay: Option<Replay>,
    holdout: Option<Replay>,
}

impl std::fmt::Debug for Learner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Learner")
            .field("method", &self.cfg.method)
            .field("update", &self.update)
            .field("env_steps", &self.env_steps)
            .finish_non_exhaustive()
    }
}

impl Learner {
    /// Fresh networks from `cfg.seed` (the same on every rank) for `rows`
    /// robot rows of observations shaped `shape`; `stream_offset` (the rank)
    /// separates the ranks' sampling streams.
    pub fn new(
        cfg: &LearnerConfig,
        shape: ObsShape,
        rows: usize,
        stream_offset: u64,
    ) -> Result<Learner, LearnerError> {
        let method = cfg.method;
        let device = cfg
            .backend()?
            .train_device()
            .map_err(|e| LearnerError::config("train.backend", e.to_string()))?;
        let inner = device.clone().inner();
        let net = cfg.networks(shape)?;
        device.seed(cfg.seed);
        inner.seed(cfg.seed);
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(stream_offset);
        let ppo = PpoTrainer::new(
            ActorCritic::init(method, &net, &device),
            &cfg.ppo,
            cfg.falcon.aux_coef,
            &device,
        );
        let world = method.uses_world_model().then(|| {
            WorldTrainer::new(net.init_world_model(&device), &net, &cfg.world_model, &device)
        });
        let frame = net.transition.patches * net.transition.d_model;
        let held_out_rows = if world.is_some() && rows >= 2 {
            ((cfg.world_model.holdout_fraction * rows as f32).round() as usize).clamp(0, rows - 1)
        } else {
            0
        };
        let rshape = |r: usize| ReplayShape {
            rows: r,
            history: net.transition.history,
            frame,
            pixels: shape.side * shape.side,
            humans: shape.humans,
            horizon: shape.horizon,
            state: net.trajectory.state_dim,
        };
        let replay = world
            .as_ref()
            .map(|_| Replay::new(rshape(rows - held_out_rows), cfg.world_model.replay_capacity));
        let holdout = (held_out_rows > 0).then(|| {
            Replay::new(rshape(held_out_rows), (cfg.world_model.replay_capacity / 8).max(64))
        });
        let learner = Learner {
            cfg: cfg.clone(),
            net,
            shape,
            device,
            inner,
            ppo,
            world,
            encoder: None,
            update: 0,
            env_steps: 0,
            nonfinite_in_row: 0,
            rng,
            stream_offset,
            rows,
            held_out_rows,
            replay,
            holdout,
        };
        // burn initialises a parameter on its first use, from the device's
        // random state at that moment: touch them all now, so the initial
        // weights depend on the seed alone (not on what a driver did first).
        let _ = learner.param_hash();
        Ok(learner)
    }

    pub fn method(&self) -> Method {
        self.cfg.method
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

    pub fn networks(&self) -> &NetworksConfig {
        &self.net
    }

    pub fn shape(&self) -> ObsShape {
        self.shape
    }

    /// Robot rows this learner's rollouts have.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Width of the lookahead input stored with each rollout step (0 without lookahead).
    pub fn lookahead_dim(&self) -> usize {
        if self.cfg.method.uses_lookahead() {
            self.net.policy.num_actions * self.net.transition.d_model
        } else {
            0
        }
    }

    /// A rollout buffer for this learner's rows.
    pub fn rollout_storage(&self) -> RolloutStorage {
        let s = self.shape;
        RolloutStorage::new(
            self.cfg.ppo.num_steps,
            self.rows,
            s.side,
            self.lookahead_dim(),
            s.humans,
            s.horizon,
            self.net.policy.state_size(),
        )
    }

    /// Whether the warm-up (encoder pre-training, first world-model updates) is still to run.
    pub fn needs_warmup(&self) -> bool {
        self.world.is_some() && self.encoder.is_none()
    }

    /// Whether the world model is trained from a replay (world-model methods).
    pub fn has_replay(&self) -> bool {
        self.replay.is_some()
    }

    /// FNV-1a over the trainable state (policy, world model, encoder), bit by bit.
    pub fn param_hash(&self) -> u64 {
        let mut h = param_hash(self.ppo.model());
        if let Some(w) = &self.world {
            h = h.rotate_left(17) ^ param_hash(w.model());
        }
        if let Some(e) = &self.encoder {
            h = h.rotate_left(17) ^ param_hash(e);
        }
        h
    }

    /// Trainable floats of the actor-critic, the world model and the patch
    /// encoder: the lengths of the gradient buffers their all-reduces carry.
    pub fn param_counts(&self) -> (usize, usize, usize) {
        (
            flatten_params(self.ppo.model()).len(),
            self.world.as_ref().map(|w| flatten_params(w.model()).len()).unwrap_or(0),
            self.encoder.as_ref().map(|e| flatten_params(e).len()).unwrap_or(0),
        )
    }

    /// Whether every trainable weight (policy, world model, encoder) is finite.
    pub fn params_finite(&self) -> bool {
        let finite = |v: Vec<f32>| v.iter().all(|x| x.is_finite());
        finite(flatten_params(self.ppo.model()))
            && self.world.as_ref().is_none_or(|w| finite(flatten_params(w.model())))
            && self.encoder.as_ref().is_none_or(|e| finite(flatten_params(e)))
    }

    /// Inference copies of the current networks, for acting.
    pub fn acting_nets(&self) -> ActingNets {
        ActingNets {
            ac: self.ppo.inference(),
            encoder: self.encoder.clone(),
            world: self.world.as_ref().map(|w| w.inference()),
            history: self.net.transition.history,
            frame: self.net.transition.patches * self.net.transition.d_model,
            transition: self.cfg.world_model.transition,
            device: self.inner.clone(),
        }
    }

    /// Seed both devices' parameter initialisation (burn initialises lazily,
    /// on first use): networks built after this start from the same weights
    /// on every rank, whatever each drew before.
    fn reseed_devices(&self, salt: u64) {
        self.device.seed(self.cfg.seed ^ salt);
        self.inner.seed(self.cfg.seed ^ salt);
    }

    /// Step 1: pre-train the patch encoder on `frames` (`[n, S·S]`) by
    /// masked reconstruction, each rank taking `1/ranks` of every batch,
    /// freeze it, and start the world model's depth decoder from the
    /// pre-training decoder. Returns the last reconstruction loss; `stop`
    /// is asked before each step (see [`pretrain_encoder`]).
    pub fn pretrain_encoder(
        &mut self,
        frames: &[f32],
        collective: &mut dyn Collective,
        stop: &dyn Fn() -> bool,
    ) -> Result<Ran<f32>, LearnerError> {
        self.reseed_devices(0x5eed_0fe4_c0de);
        let ranks = collective.world_size().max(1);
        let pre = EncoderPretrainer {
            encoder: self.net.encoder.init(&self.device),
            decoder: self.net.depth.init(&self.device),
        };
        let mut ecfg = self.cfg.encoder.clone();
        ecfg.batch = ecfg.batch.div_ceil(ranks).max(1);
        let (pre, loss) = crate::done_or_return!(pretrain_encoder(
            pre,
            frames,
            self.shape.side,
            self.net.encoder.num_patches(),
            &ecfg,
            &self.device,
            &mut self.rng,
            collective,
            stop,
        )?);
        self.encoder = Some(freeze(&pre.encoder));
        if let Some(w) = self.world.as_mut() {
            let mut wm = w.model().clone();
            wm.depth = pre.decoder;
            w.restore(wm, AdamConfig::new().with_epsilon(1e-8).init(), 0);
        }
        Ok(Ran::Done(loss))
    }

    /// Step 1 from a file instead: a frozen encoder record (a run's `encoder.bpk`).
    pub fn load_encoder(&mut self, path: &Path) -> Result<(), LearnerError> {
        self.reseed_devices(0x5eed_0fe4_c0de);
        let rec = ModuleRecord::load(path)
            .map_err(|e| LearnerError::file(path, format!("encoder record: {e}")))?;
        let enc = self.net.encoder.init(&self.inner).try_load_record(rec).map_err(|e| {
            LearnerError::file(path, format!("encoder record does not fit train.model: {e}"))
        })?;
        self.encoder = Some(enc);
        Ok(())
    }

    /// Load Depth-Anything-V2's encoder weights (`train.encoder.kind =
    /// "dav2-vits"`) as the frozen encoder; returns how many tensors came
    /// from the file and the file's tensors left unused (its depth head).
    pub fn load_dav2(&mut self, path: &Path) -> Result<navthinker_model::LoadReport, LearnerError> {
        let (enc, report) = self
            .net
            .encoder
            .init(&self.inner)
            .load_dinov2(path)
            .map_err(|e| LearnerError::config("train.encoder.weights", e.to_string()))?;
        self.encoder = Some(enc);
        Ok(report)
    }

    /// Save the frozen encoder as a burnpack file.
    pub fn save_encoder(&self, path: &Path) -> Result<(), LearnerError> {
        let Some(enc) = &self.encoder else { return Ok(()) };
        enc.clone().save_file(path).map_err(|e| LearnerError::file(path, e.to_string()))
    }

    /// Encode warm-up steps with the frozen encoder into the replay buffers.
    pub fn fill_replay(&mut self, steps: &[StepRows]) {
        let Some(enc) = self.encoder.clone() else { return };
        let side = self.shape.side;
        for s in steps {
            let z = to_vec(enc.forward(tensor(
                s.depth.clone(),
                [self.rows, 1, side, side],
                &self.inner,
            )));
            self.push_replay(&z, s);
        }
    }

    /// One step of every row into the replay (the held-out rows into the held-out buffer).
    pub fn push_replay(&mut self, z: &[f32], s: &StepRows) {
        let n = self.held_out_rows;
        let (frame, px) = (
            self.net.transition.patches * self.net.transition.d_model,
            self.shape.side * self.shape.side,
        );
        let (humans, fut) = (self.shape.humans, self.shape.humans * self.shape.horizon * 2);
        let (z_h, z_t) = z.split_at(n * frame);
        let (d_h, d_t) = s.depth.split_at(n * px);
        let (f_h, f_t) = s.future.split_at(n * fut);
        let (m_h, m_t) = s.mask.split_at(n * humans);
        let (s_h, s_t) =
            s.state.split_at((n * humans * self.net.trajectory.state_dim).min(s.state.len()));
        let (k_h, k_t) = s.keep.split_at(n);
        let (r_h, r_t) = s.rewards.split_at(n);
        let (a_h, a_t) = s.actions.split_at(n);
        let (v_h, v_t) = s.active.split_at(n);
        if let Some(rp) = self.replay.as_mut() {
            rp.push(&ReplayStep {
                z: z_t,
                depth: d_t,
                future: f_t,
                mask: m_t,
                state: s_t,
                keep: k_t,
                actions: a_t,
                rewards: r_t,
                active: v_t,
            });
        }
        if let Some(h) = self.holdout.as_mut() {
            h.push(&ReplayStep {
                z: z_h,
                depth: d_h,
                future: f_h,
                mask: m_h,
                state: s_h,
                keep: k_h,
                actions: a_h,
                rewards: r_h,
                active: v_h,
            });
        }
    }

    /// `updates` world-model steps on replay windows, each rank taking
    /// `batch / ranks` windows (`batch` 0: the configured batch, all ranks
    /// alike); a rank with an empty replay takes part with weight 0.
    /// Returns the last step's losses.
    fn world_steps(
        &mut self,
        updates: usize,
        batch: usize,
        collective: &mut dyn Collective,
    ) -> Result<Option<WorldStats>, LearnerError> {
        let mut last = None;
        if let (Some(w), Some(rp)) = (self.world.as_mut(), self.replay.as_ref()) {
            for _ in 0..updates {
                match rp.sample(batch, &mut self.rng) {
                    Some(b) => last = Some(w.step(&b, &rp.shape, collective)?),
                    None if collective.world_size() > 1 => w.step_empty(collective)?,
                    None => {}
                }
            }
        }
        Ok(last)
    }

    /// The networks' share of one [`Learner::learn`], each piece alone at
    /// the same shapes (for `bench train`'s bound): seconds of the PPO epochs
    /// over `rollout` (see [`PpoTrainer::time_update`]) and of the world-model
    /// steps on windows sampled before each clock starts. The weights take
    /// these steps: call it when the run is over.
    pub fn time_learn(
        &mut self,
        rollout: &RolloutStorage,
        robots: usize,
        collective: &mut dyn Collective,
    ) -> Result<(f64, f64), LearnerError> {
        let lr = self.ppo.lr(self.update, self.cfg.updates);
        let ppo = self.ppo.time_update(rollout, robots, lr, collective, &mut self.rng)?;
        let mut world = 0.0;
        if let (Some(w), Some(rp)) = (self.world.as_mut(), self.replay.as_ref()) {
            for _ in 0..self.cfg.world_model.updates_per_ppo_update {
                if let Some(b) = rp.sample(self.cfg.world_model.batch, &mut self.rng) {
                    let t = Instant::now();
                    w.step(&b, &rp.shape, collective)?;
                    world += t.elapsed().as_secs_f64();
                }
            }
        }
        Ok((ppo, world))
    }

    /// Step 2's warm-up: the first world-model updates on the warm-up replay
    /// (a fixed budget: every rank takes its share of each batch). `stop` is
    /// asked before each update: when it says so, the warm-up ends with
    /// [`Ran::Stopped`].
    pub fn warmup_world_model(
        &mut self,
        collective: &mut dyn Collective,
        stop: &dyn Fn() -> bool,
    ) -> Result<Ran<Option<WorldStats>>, LearnerError> {
        let ranks = collective.world_size().max(1);
        let batch = self.cfg.world_model.batch.div_ceil(ranks).max(1);
        let mut last = None;
        for _ in 0..self.cfg.world_model.warmup_updates {
            if stop() {
                return Ok(Ran::Stopped("the world model's warm-up"));
            }
            last = self.world_steps(1, batch, collective)?.or(last);
        }
        Ok(Ran::Done(last))
    }

    /// Learn from the rollout just collected: GAE + PPO over `rollout`
    /// (minibatches split by environment, `robots` rows per environment),
    /// then the world-model updates; every gradient through `collective`.
    /// `global_robot_steps` (this rollout's robot-steps over all ranks) is
    /// added to `env_steps`.
    pub fn learn(
        &mut self,
        rollout: &mut RolloutStorage,
        robots: usize,
        global_robot_steps: u64,
        collective: &mut dyn Collective,
    ) -> Result<LearnReport, LearnerError> {
        let tp = Instant::now();
        let lr = self.ppo.lr(self.update, self.cfg.updates);
        let ppo = self.ppo.update(rollout, robots, lr, collective, &mut self.rng)?;
        let ppo_seconds = tp.elapsed().as_secs_f64();
        let tw = Instant::now();
        let world = self.world_steps(
            self.cfg.world_model.updates_per_ppo_update,
            self.cfg.world_model.batch,
            collective,
        )?;
        let world_seconds = tw.elapsed().as_secs_f64();
        self.update += 1;
        self.env_steps += global_robot_steps;
        let nonfinite_steps =
            ppo.skipped_steps + self.world.as_mut().map(WorldTrainer::take_skipped).unwrap_or(0);
        self.nonfinite_in_row = if nonfinite_steps > 0 { self.nonfinite_in_row + 1 } else { 0 };
        if nonfinite_steps > 0 {
            tracing::warn!(
                "update {}: {nonfinite_steps} optimizer steps skipped for a non-finite gradient ({} updates in a row)",
                self.update,
                self.nonfinite_in_row
            );
        }
        Ok(LearnReport { lr, ppo, world, ppo_seconds, world_seconds, nonfinite_steps })
    }

    /// Held-out world-model metrics on up to `train.world_model.eval_windows`
    /// windows (the held-out buffer, else the training replay), with the
    /// first window's true and predicted depth; `None` without windows.
    pub fn evaluate_world_model(&self) -> Option<(WorldEval, bool, Vec<f32>, Vec<f32>)> {
        let w = self.world.as_ref()?;
        let rp = self.holdout.as_ref().or(self.replay.as_ref())?;
        let picks = rp.all_targets(self.cfg.world_model.eval_windows);
        if picks.is_empty() {
            return None;
        }
        let wb = rp.windows(&picks);
        let (ev, predicted) = evaluate_world(
            &w.inference(),
            self.cfg.world_model.transition,
            &wb,
            &rp.shape,
            &self.net,
            &self.inner,
        );
        let px = self.shape.side * self.shape.side;
        Some((ev, self.holdout.is_some(), wb.target_depth[..px].to_vec(), predicted))
    }
}
