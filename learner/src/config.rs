//! The training configuration (`[train]` in the TOML configs): every PPO,
//! world-model, encoder, reward-shaping, checkpoint and logging knob, with
//! habitat-baselines' DD-PPO defaults. Every struct denies unknown keys.

use std::fmt;
use std::str::FromStr;

use navthinker_model::{
    Backend, DepthDecoderConfig, FalconHeadsConfig, LookaheadConfig, NetworksConfig, PatchEncoderConfig, PolicyConfig,
    ResNetEncoderConfig, RewardDecoderConfig, TrajectoryDecoderConfig, TransitionModelConfig,
};
use serde::{Deserialize, Serialize};

use crate::LearnerError;

/// The rows of the paper's tables, all trained by the same code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Habitat's DD-PPO: depth, goal, previous action; no world model.
    Ppo,
    /// PPO + Falcon's auxiliary heads (human count, positions, futures).
    Falcon,
    /// PPO with the world-model lookahead input `l_t` (LookH).
    NavthinkerLookahead,
    /// LookH + the predicted-trajectory social reward (TrajR).
    #[default]
    Navthinker,
}

impl Method {
    pub const ALL: [Method; 4] = [Method::Ppo, Method::Falcon, Method::NavthinkerLookahead, Method::Navthinker];

    pub fn name(self) -> &'static str {
        match self {
            Method::Ppo => "ppo",
            Method::Falcon => "falcon",
            Method::NavthinkerLookahead => "navthinker-lookahead",
            Method::Navthinker => "navthinker",
        }
    }
    /// The method trains and uses the world model (encoder, transition, decoders).
    pub fn uses_world_model(self) -> bool {
        matches!(self, Method::NavthinkerLookahead | Method::Navthinker)
    }
    /// The method adds the predicted-trajectory social cost to the reward.
    pub fn uses_traj_reward(self) -> bool {
        self == Method::Navthinker
    }
    /// The method trains Falcon's auxiliary heads.
    pub fn uses_falcon_heads(self) -> bool {
        self == Method::Falcon
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = LearnerError;
    fn from_str(s: &str) -> Result<Method, LearnerError> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            LearnerError::config("train.method", format!("unknown method `{s}` (expected ppo, falcon, navthinker-lookahead or navthinker)"))
        })
    }
}

/// The whole `[train]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub method: Method,
    /// Seed of everything random in a run (environments, sampling, initial weights).
    pub seed: u64,
    /// Compute backend: `flex`, `tch`, `tch-cuda:N`, `cuda:N`.
    pub backend: String,
    /// Environments in the rollout VecEnv.
    pub num_envs: usize,
    /// PPO updates of a run (`navthinker train --updates` overrides it).
    pub updates: u64,
    /// Run name under `runs/` when `--run-dir` is not given.
    pub run_name: String,
    pub episodes: EpisodesConfig,
    pub ppo: PpoConfig,
    pub model: ModelConfig,
    pub encoder: EncoderConfig,
    pub world_model: WorldModelConfig,
    pub traj_reward: TrajRewardConfig,
    pub falcon: FalconConfig,
    pub checkpoint: CheckpointConfig,
    pub log: LogConfig,
    pub eval: EvalConfig,
    pub cluster: ClusterConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            method: Method::Navthinker,
            seed: 1,
            backend: "flex".into(),
            num_envs: 8,
            updates: 1000,
            run_name: "navthinker".into(),
            episodes: EpisodesConfig::default(),
            ppo: PpoConfig::default(),
            model: ModelConfig::default(),
            encoder: EncoderConfig::default(),
            world_model: WorldModelConfig::default(),
            traj_reward: TrajRewardConfig::default(),
            falcon: FalconConfig::default(),
            checkpoint: CheckpointConfig::default(),
            cluster: ClusterConfig::default(),
            log: LogConfig::default(),
            eval: EvalConfig::default(),
        }
    }
}

/// Where training and validation episodes come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodesConfig {
    /// Training episodes: `default:NAME` or an episode file.
    pub train: String,
    /// Held-out episodes for the periodic evaluation: `default:NAME` or a file.
    pub val: String,
    /// For `default:` sets: keep the set's seed and scenes but draw start–goal
    /// pairs with geodesic distance at most this (metres); 0 keeps `[episodes]`.
    pub max_geodesic: f32,
    /// For `default:` sets: how many episodes to draw (0 = the set's count).
    pub train_count: usize,
    /// For `default:` sets: validation episodes to draw (0 = the set's count).
    pub val_count: usize,
}

impl Default for EpisodesConfig {
    fn default() -> Self {
        EpisodesConfig {
            train: "default:hm3d-like/train".into(),
            val: "default:hm3d-like/val".into(),
            max_geodesic: 0.0,
            train_count: 0,
            val_count: 0,
        }
    }
}

/// PPO (habitat-baselines' DD-PPO defaults; CleanRL's order of operations).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Steps per rollout per robot.
    pub num_steps: usize,
    pub gamma: f32,
    /// GAE λ (habitat's `tau`).
    pub gae_lambda: f32,
    pub clip: f32,
    /// Clip the value update to `clip` around the old value (habitat: on).
    pub clipped_value_loss: bool,
    pub value_coef: f32,
    pub entropy_coef: f32,
    pub lr: f64,
    pub eps: f32,
    /// Clip the *global* gradient norm to this.
    pub max_grad_norm: f32,
    pub epochs: usize,
    /// Minibatches per epoch, split by environment (recurrent).
    pub minibatches: usize,
    /// Normalise advantages over the rollout (habitat's DD-PPO: off).
    pub normalize_advantage: bool,
    /// Decay the learning rate linearly to 0 over `updates`.
    pub linear_lr_decay: bool,
    /// Preemption: see [`crate::StragglerPolicy`] (used with several workers).
    pub sync_frac: f32,
    pub min_fraction: f32,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            num_steps: 128,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            clipped_value_loss: true,
            value_coef: 0.5,
            entropy_coef: 0.01,
            lr: 2.5e-4,
            eps: 1e-5,
            max_grad_norm: 0.2,
            epochs: 2,
            minibatches: 2,
            normalize_advantage: false,
            linear_lr_decay: false,
            sync_frac: 0.6,
            min_fraction: 0.25,
        }
    }
}

/// Network sizes (the rest of each network follows from these and the depth resolution).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// GRU hidden size.
    pub policy_hidden: usize,
    /// ResNet width of the first stage.
    pub policy_base_planes: usize,
    /// Patch encoder: patch side (the depth resolution must be a multiple).
    pub patch_size: usize,
    /// Token width `D` of the encoder and the world model.
    pub d_model: usize,
    pub encoder_layers: usize,
    pub heads: usize,
    pub transition_layers: usize,
    /// Frames the transition model sees (`H`).
    pub history: usize,
    /// Per-action lookahead feature size `d_l`.
    pub d_lookahead: usize,
    /// Channels of the depth decoder's fusion path.
    pub decoder_features: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            policy_hidden: 512,
            policy_base_planes: 16,
            patch_size: 8,
            d_model: 128,
            encoder_layers: 4,
            heads: 4,
            transition_layers: 2,
            history: 3,
            d_lookahead: 128,
            decoder_features: 32,
        }
    }
}

impl ModelConfig {
    /// Every network's configuration for depth frames of side `resolution`.
    pub fn networks(&self, resolution: usize, max_humans: usize, horizon: usize) -> Result<NetworksConfig, LearnerError> {
        let bad = |f: &str, m: String| Err(LearnerError::config(format!("train.model.{f}"), m));
        if self.patch_size == 0 || !resolution.is_multiple_of(self.patch_size) {
            return bad("patch_size", format!("{} must divide env.depth.resolution = {resolution}", self.patch_size));
        }
        if self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return bad("heads", format!("{} must divide d_model = {}", self.heads, self.d_model));
        }
        for (f, v) in [
            ("policy_hidden", self.policy_hidden),
            ("policy_base_planes", self.policy_base_planes),
            ("encoder_layers", self.encoder_layers),
            ("transition_layers", self.transition_layers),
            ("history", self.history),
            ("d_lookahead", self.d_lookahead),
            ("decoder_features", self.decoder_features),
        ] {
            if v == 0 {
                return bad(f, "must be > 0".into());
            }
        }
        let grid = resolution / self.patch_size;
        let p = grid * grid;
        let d = self.d_model;
        let groups = if self.policy_base_planes.is_multiple_of(8) { 8 } else { 1 };
        let net = NetworksConfig::new()
            .with_encoder(
                PatchEncoderConfig::new()
                    .with_image_size(resolution)
                    .with_patch_size(self.patch_size)
                    .with_d_model(d)
                    .with_layers(self.encoder_layers)
                    .with_heads(self.heads),
            )
            .with_transition(
                TransitionModelConfig::new()
                    .with_d_model(d)
                    .with_patches(p)
                    .with_layers(self.transition_layers)
                    .with_heads(self.heads)
                    .with_history(self.history),
            )
            .with_depth(DepthDecoderConfig::new().with_d_model(d).with_grid(grid).with_output_size(resolution).with_features(self.decoder_features))
            .with_trajectory(TrajectoryDecoderConfig::new().with_d_model(d).with_humans(max_humans).with_horizon(horizon))
            .with_reward(RewardDecoderConfig::new().with_d_model(d))
            .with_lookahead(LookaheadConfig::new().with_d_model(d).with_d_lookahead(self.d_lookahead))
            .with_policy(
                PolicyConfig::new().with_hidden(self.policy_hidden).with_encoder(
                    ResNetEncoderConfig::cpu_default()
                        .with_input_size(resolution)
                        .with_base_planes(self.policy_base_planes)
                        .with_num_groups(groups),
                ),
            )
            .with_falcon(FalconHeadsConfig::new().with_hidden(self.policy_hidden).with_humans(max_humans).with_horizon(horizon));
        net.check().map_err(|m| LearnerError::config("train.model", m))?;
        Ok(net)
    }
}

/// Step 1: pre-training the patch encoder by depth reconstruction, then freezing it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// Use this encoder record (a burnpack file from a run's `encoder.bpk`) instead of pre-training.
    pub file: String,
    /// Depth frames collected by the warm-up behaviour (random moves in half the environments, noisy A* in the others).
    pub frames: usize,
    /// Adam steps of reconstruction.
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    /// In the A* half of the warm-up, the probability of a random move instead.
    pub astar_noise: f32,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig { file: String::new(), frames: 4096, steps: 600, batch: 32, lr: 1e-3, astar_noise: 0.3 }
    }
}

/// Step 2: the world model trained from a replay buffer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelConfig {
    /// Robot-steps the replay buffer holds (oldest dropped first).
    pub replay_capacity: usize,
    /// Robot-steps of the warm-up behaviour (noisy A*) before the first PPO update.
    pub warmup_steps: usize,
    /// World-model updates on the warm-up data before policy training starts.
    pub warmup_updates: usize,
    /// World-model updates after each PPO update.
    pub updates_per_ppo_update: usize,
    /// Windows (of `history` frames + target) per world-model update.
    pub batch: usize,
    pub lr: f64,
    pub max_grad_norm: f32,
    pub depth_weight: f32,
    pub traj_weight: f32,
    pub presence_weight: f32,
    pub reward_weight: f32,
    /// Fraction of robot streams kept out of training for the held-out metrics.
    pub holdout_fraction: f32,
    /// Report CosSim / depth RMSE / ADE / FDE on the held-out buffer every this many PPO updates.
    pub eval_every: u64,
    /// Held-out windows per report.
    pub eval_windows: usize,
}

impl Default for WorldModelConfig {
    fn default() -> Self {
        WorldModelConfig {
            replay_capacity: 20_000,
            warmup_steps: 2048,
            warmup_updates: 200,
            updates_per_ppo_update: 4,
            batch: 16,
            lr: 3e-4,
            max_grad_norm: 1.0,
            depth_weight: 1.0,
            traj_weight: 0.5,
            presence_weight: 0.1,
            reward_weight: 0.1,
            holdout_fraction: 0.1,
            eval_every: 10,
            eval_windows: 64,
        }
    }
}

/// Step 3's reward shaping: `−c_soc · max(0, m − min_i ‖p̂_i − p_robot‖)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrajRewardConfig {
    pub c_soc: f32,
    /// Margin `m`, metres (robot centre to predicted human centre).
    pub margin: f32,
    /// A predicted human counts when its presence probability is at least this.
    pub presence_threshold: f32,
}

impl Default for TrajRewardConfig {
    fn default() -> Self {
        TrajRewardConfig { c_soc: 0.1, margin: 0.5, presence_threshold: 0.5 }
    }
}

/// Falcon's auxiliary losses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FalconConfig {
    /// Each auxiliary loss is weighted by this.
    pub aux_coef: f32,
}

impl Default for FalconConfig {
    fn default() -> Self {
        FalconConfig { aux_coef: 0.1 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Write a checkpoint every this many updates (and at the end).
    pub every: u64,
    /// Keep the newest this many checkpoints.
    pub keep: usize,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        CheckpointConfig { every: 25, keep: 3 }
    }
}

/// The coordinator and its workers (`navthinker train` runs them on loopback).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterConfig {
    /// Workers `navthinker train` launches (`--workers` overrides; each gets
    /// the machine's cores divided among them as its threads).
    pub workers: usize,
    /// A worker without a heartbeat for this long is dead (a new generation starts without it).
    pub heartbeat_timeout_s: f32,
    /// How often workers send a heartbeat.
    pub heartbeat_interval_ms: u32,
    /// Limit on every receive of the ring all-reduce (the longest a peer may lag).
    pub ring_timeout_s: f32,
    /// Limit on forming the ring of a generation.
    pub connect_timeout_s: f32,
    /// How long a worker keeps trying to reach a lost coordinator.
    pub reconnect_s: f32,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig { workers: 2, heartbeat_timeout_s: 10.0, heartbeat_interval_ms: 1000, ring_timeout_s: 300.0, connect_timeout_s: 20.0, reconnect_s: 120.0 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Write depth / predicted-depth images every this many updates (0 = never).
    pub image_every: u64,
    /// Show a progress bar.
    pub progress: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig { image_every: 25, progress: true }
    }
}

/// The periodic evaluation on held-out episodes during training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Evaluate every this many updates (0 = only at the end).
    pub every: u64,
    /// Episodes of the validation set per evaluation (0 = all).
    pub episodes: usize,
    /// Greedy (arg-max) actions; else sampled.
    pub greedy: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { every: 50, episodes: 100, greedy: false }
    }
}

impl TrainConfig {
    /// The backend named by `backend`.
    pub fn backend(&self) -> Result<Backend, LearnerError> {
        self.backend.parse::<Backend>().map_err(|e| LearnerError::config("train.backend", e.to_string()))
    }

    /// Range checks; each error names the field.
    pub fn validate(&self) -> Result<(), LearnerError> {
        let check = |ok: bool, f: &str, m: &str| if ok { Ok(()) } else { Err(LearnerError::config(f, m)) };
        self.backend()?;
        check(self.num_envs >= 1, "train.num_envs", "must be >= 1")?;
        let p = &self.ppo;
        check(p.num_steps >= 1, "train.ppo.num_steps", "must be >= 1")?;
        check((0.0..=1.0).contains(&p.gamma), "train.ppo.gamma", "must be in [0, 1]")?;
        check((0.0..=1.0).contains(&p.gae_lambda), "train.ppo.gae_lambda", "must be in [0, 1]")?;
        check(p.clip > 0.0 && p.clip < 1.0, "train.ppo.clip", "must be in (0, 1)")?;
        check(p.value_coef >= 0.0 && p.entropy_coef >= 0.0, "train.ppo.value_coef", "loss coefficients must be >= 0")?;
        check(p.lr > 0.0 && p.lr < 1.0, "train.ppo.lr", "must be in (0, 1)")?;
        check(p.eps > 0.0, "train.ppo.eps", "must be > 0")?;
        check(p.max_grad_norm > 0.0, "train.ppo.max_grad_norm", "must be > 0")?;
        check(p.epochs >= 1, "train.ppo.epochs", "must be >= 1")?;
        check(p.minibatches >= 1 && p.minibatches <= self.num_envs, "train.ppo.minibatches", "must be in 1..=num_envs (minibatches are split by environment)")?;
        check(p.sync_frac > 0.0 && p.sync_frac <= 1.0, "train.ppo.sync_frac", "must be in (0, 1]")?;
        check(p.min_fraction > 0.0 && p.min_fraction <= 1.0, "train.ppo.min_fraction", "must be in (0, 1]")?;
        let e = &self.encoder;
        if e.file.is_empty() && self.method.uses_world_model() {
            check(e.frames >= e.batch && e.batch >= 1, "train.encoder.frames", "must be >= batch >= 1")?;
        }
        check(e.lr > 0.0, "train.encoder.lr", "must be > 0")?;
        check((0.0..=1.0).contains(&e.astar_noise), "train.encoder.astar_noise", "must be in [0, 1]")?;
        let w = &self.world_model;
        check(w.batch >= 1, "train.world_model.batch", "must be >= 1")?;
        check(w.replay_capacity >= 64, "train.world_model.replay_capacity", "must be >= 64")?;
        check(w.lr > 0.0, "train.world_model.lr", "must be > 0")?;
        check(w.max_grad_norm > 0.0, "train.world_model.max_grad_norm", "must be > 0")?;
        check((0.0..0.9).contains(&w.holdout_fraction), "train.world_model.holdout_fraction", "must be in [0, 0.9)")?;
        check(w.eval_windows >= 1, "train.world_model.eval_windows", "must be >= 1")?;
        check(self.traj_reward.c_soc >= 0.0 && self.traj_reward.margin >= 0.0, "train.traj_reward", "c_soc and margin must be >= 0")?;
        check((0.0..=1.0).contains(&self.traj_reward.presence_threshold), "train.traj_reward.presence_threshold", "must be in [0, 1]")?;
        check(self.falcon.aux_coef >= 0.0, "train.falcon.aux_coef", "must be >= 0")?;
        check(self.checkpoint.every >= 1, "train.checkpoint.every", "must be >= 1")?;
        check(self.checkpoint.keep >= 1, "train.checkpoint.keep", "must be >= 1")?;
        let c = &self.cluster;
        check(c.workers >= 1, "train.cluster.workers", "must be >= 1")?;
        check(c.heartbeat_timeout_s > 0.0, "train.cluster.heartbeat_timeout_s", "must be > 0")?;
        check(c.heartbeat_interval_ms >= 10, "train.cluster.heartbeat_interval_ms", "must be >= 10")?;
        check(f64::from(c.heartbeat_interval_ms) / 1000.0 < f64::from(c.heartbeat_timeout_s), "train.cluster.heartbeat_interval_ms", "must be shorter than heartbeat_timeout_s")?;
        check(c.ring_timeout_s > 0.0 && c.connect_timeout_s > 0.0 && c.reconnect_s > 0.0, "train.cluster", "timeouts must be > 0")?;
        check(!self.run_name.is_empty() && !self.run_name.contains(['/', '\\']), "train.run_name", "must be a non-empty name without slashes")?;
        Ok(())
    }
}
