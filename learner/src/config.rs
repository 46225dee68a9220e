//! The algorithms' configuration: the method, PPO (habitat-baselines'
//! DD-PPO defaults), network sizes, encoder pre-training, the world model,
//! the trajectory reward and Falcon's auxiliary losses. These are sections
//! of `[train]` in the TOML configs (the `train` crate owns the whole tree);
//! every struct denies unknown keys, every check names its field.

use std::fmt;
use std::str::FromStr;

use navthinker_model::{Backend, NetworksConfig};
use serde::{Deserialize, Serialize};

use crate::LearnerError;

mod networks;
mod switches;
mod validate;
pub use switches::{DecoderInput, TrajectoryConditioning, TrajectoryTargets, TransitionKind};

/// The rows of the paper's tables, all trained by the same code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Habitat's DD-PPO: depth, goal, previous action; no world model.
    Ppo,
    /// PPO + Falcon's auxiliary heads (human count, positions, futures).
    Falcon,
    /// NavThinker's pipeline without LookH and TrajR (the ablation tables'
    /// first row): Falcon's auxiliary heads, which NavThinker's released
    /// configuration keeps, and the world model co-trained on the policy's
    /// rollouts, whose features do not reach the policy.
    NavthinkerBase,
    /// The base + the world-model lookahead input `l_t` (LookH).
    NavthinkerLookahead,
    /// LookH + the predicted-trajectory social reward (TrajR).
    #[default]
    Navthinker,
}

impl Method {
    pub const ALL: [Method; 5] = [
        Method::Ppo,
        Method::Falcon,
        Method::NavthinkerBase,
        Method::NavthinkerLookahead,
        Method::Navthinker,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Method::Ppo => "ppo",
            Method::Falcon => "falcon",
            Method::NavthinkerBase => "navthinker-base",
            Method::NavthinkerLookahead => "navthinker-lookahead",
            Method::Navthinker => "navthinker",
        }
    }
    /// The method trains the world model (encoder pre-training, replay,
    /// transition and decoders).
    pub fn uses_world_model(self) -> bool {
        matches!(self, Method::NavthinkerBase | Method::NavthinkerLookahead | Method::Navthinker)
    }
    /// The policy takes the pooled imaginations of every action (LookH).
    pub fn uses_lookahead(self) -> bool {
        matches!(self, Method::NavthinkerLookahead | Method::Navthinker)
    }
    /// The method adds the predicted-trajectory social cost to the reward.
    pub fn uses_traj_reward(self) -> bool {
        self == Method::Navthinker
    }
    /// The method trains Falcon's auxiliary heads (Falcon, and every
    /// NavThinker row: NavThinker's configuration keeps Falcon's three
    /// auxiliary losses at 0.1 each).
    pub fn uses_falcon_heads(self) -> bool {
        self != Method::Ppo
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
            LearnerError::config("train.method", format!("unknown method `{s}` (expected ppo, falcon, navthinker-base, navthinker-lookahead or navthinker)"))
        })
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
    /// Read only from configurations written before these moved to
    /// `[train.cluster]` (the config loader moves them there); never written.
    #[serde(skip_serializing)]
    pub sync_frac: Option<f32>,
    #[serde(skip_serializing)]
    pub min_fraction: Option<f32>,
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
            sync_frac: None,
            min_fraction: None,
        }
    }
}

/// Network sizes (the rest of each network follows from these and the depth resolution).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Recurrent hidden size (the width of `e_t`).
    pub policy_hidden: usize,
    /// ResNet width of the first stage.
    pub policy_base_planes: usize,
    /// The policy's depth encoder: `small` (one basic block per stage, 3×3
    /// stem: the CPU default), `resnet18` or `resnet50` (habitat's, 7×7
    /// stem; Falcon and NavThinker use `resnet50` with base 32).
    pub policy_backbone: PolicyBackbone,
    /// The recurrent core's cells: `gru` (the NavThinker paper's text) or
    /// `lstm` (Falcon's and NavThinker's code).
    pub policy_rnn: RnnKind,
    /// Recurrent layers (Falcon's and NavThinker's code: 2).
    pub policy_rnn_layers: usize,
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
            policy_backbone: PolicyBackbone::Small,
            policy_rnn: RnnKind::Gru,
            policy_rnn_layers: 1,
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

/// The policy's ResNet depth encoder (`train.model.policy_backbone`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyBackbone {
    /// One basic block per stage, 3×3 stem (fast on CPU).
    Small,
    /// ResNet-18: [2, 2, 2, 2] basic blocks, 7×7 stem.
    Resnet18,
    /// ResNet-50: [3, 4, 6, 3] bottleneck blocks, 7×7 stem.
    Resnet50,
}

/// The policy's recurrent cells (`train.model.policy_rnn`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RnnKind {
    Gru,
    Lstm,
}

/// Which frozen patch encoder (`train.encoder.kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EncoderKind {
    /// Our ViT of `train.model` (patch_size, d_model, encoder_layers,
    /// heads), pre-trained here by depth reconstruction.
    #[default]
    Trained,
    /// The paper's: Depth-Anything-V2's ViT-S/14 encoder (D 384, 12
    /// blocks, 6 heads) from the user's `weights` file, its input rule
    /// (depth to 3 channels, resized to `input_size`, ImageNet
    /// normalisation); `P = (input_size / 14)²` and `D` set the world
    /// model's sizes.
    Dav2Vits,
}

impl EncoderKind {
    fn is_trained(&self) -> bool {
        *self == EncoderKind::Trained
    }
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

/// Step 1: pre-training the patch encoder by depth reconstruction, then freezing it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// `trained` (default) or `dav2-vits` (see [`EncoderKind`]). The fields
    /// for `dav2-vits` are left out of a written config while unset, so
    /// configs without them keep their hashes.
    #[serde(skip_serializing_if = "EncoderKind::is_trained")]
    pub kind: EncoderKind,
    /// `dav2-vits`: the user's Depth-Anything-V2 weights
    /// (`depth_anything_v2_vits.pth`, a PyTorch state dict, or a
    /// safetensors conversion). Nothing is downloaded.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub weights: String,
    /// `dav2-vits`: the side the depth is resized to (a multiple of 14; 0:
    /// 518, the weights' own 37 × 37 grid; at another size, e.g. the
    /// paper's 224, the weights' position embeddings are resampled to its
    /// grid as DINOv2 does).
    #[serde(skip_serializing_if = "is_zero")]
    pub input_size: usize,
    /// `dav2-vits` with a smaller DINOv2 of the same layout (tests,
    /// distilled encoders): `[d_model, blocks, heads]`; empty: ViT-S's.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub vit: Vec<usize>,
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
        EncoderConfig {
            kind: EncoderKind::Trained,
            weights: String::new(),
            input_size: 0,
            vit: Vec::new(),
            file: String::new(),
            frames: 4096,
            steps: 600,
            batch: 32,
            lr: 1e-3,
            astar_noise: 0.3,
        }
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
    /// What the depth, trajectory and reward heads are trained on.
    pub decoder_input: DecoderInput,
    /// How `ẑ_{t+1}` is made: the learned transition model, or the
    /// current frame for every action (the ablation that tells imagination
    /// from features).
    pub transition: TransitionKind,
    /// Whose futures the trajectory head is trained to predict.
    pub trajectory_targets: TrajectoryTargets,
    /// What the trajectory head sees besides the frame's features.
    #[serde(skip_serializing_if = "TrajectoryConditioning::is_none")]
    pub trajectory_conditioning: TrajectoryConditioning,
    /// Coupling losses (the paper's Table V): the depth and trajectory
    /// losses of the heads applied to the prediction `ẑ_τ`, with these
    /// weights, so they reach the transition model (and the heads). 0 with
    /// `decoder_input = "encoder"` is Eq. 7 as written.
    pub coupling_depth_weight: f32,
    pub coupling_traj_weight: f32,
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
            decoder_input: DecoderInput::Encoder,
            transition: TransitionKind::Learned,
            trajectory_targets: TrajectoryTargets::Visible,
            trajectory_conditioning: TrajectoryConditioning::None,
            coupling_depth_weight: 0.0,
            coupling_traj_weight: 0.0,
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

/// What a [`crate::Learner`] needs of the configuration: the method, its
/// seed, backend and schedule, and every algorithm section.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnerConfig {
    pub method: Method,
    /// Seed of the initial weights and of the sampling stream.
    pub seed: u64,
    /// Compute backend: `flex`, `tch`, `tch-cuda:N`, `cuda:N`.
    pub backend: String,
    /// PPO updates of the run (the learning-rate schedule runs over these).
    pub updates: u64,
    pub ppo: PpoConfig,
    pub model: ModelConfig,
    pub encoder: EncoderConfig,
    pub world_model: WorldModelConfig,
    pub traj_reward: TrajRewardConfig,
    pub falcon: FalconConfig,
}

/// A field check: `Ok` when `ok`, else the error naming `field`.
pub(crate) fn check(ok: bool, field: &str, message: &str) -> Result<(), LearnerError> {
    if ok { Ok(()) } else { Err(LearnerError::config(field, message)) }
}

impl LearnerConfig {
    /// Every network's configuration for observations shaped `shape`, with
    /// the patch encoder `encoder` chooses.
    pub fn networks(&self, shape: crate::ObsShape) -> Result<NetworksConfig, LearnerError> {
        let mut net =
            self.model.networks_for(shape.side, shape.humans, shape.horizon, &self.encoder)?;
        if self.world_model.trajectory_conditioning == TrajectoryConditioning::StateGoal {
            net.trajectory.state_dim = crate::HUMAN_STATE_DIM;
        }
        Ok(net)
    }

    /// The backend named by `backend`.
    pub fn backend(&self) -> Result<Backend, LearnerError> {
        self.backend
            .parse::<Backend>()
            .map_err(|e| LearnerError::config("train.backend", e.to_string()))
    }

    /// Range checks of every algorithm section; `num_envs` bounds the
    /// minibatches (they are split by environment).
    pub fn validate(&self, num_envs: usize) -> Result<(), LearnerError> {
        self.backend()?;
        self.ppo.validate(num_envs)?;
        self.encoder.validate(self.method)?;
        self.world_model.validate()?;
        check(
            (0.0..=100.0).contains(&self.traj_reward.c_soc),
            "train.traj_reward.c_soc",
            "must be in [0, 100]",
        )?;
        check(
            (0.0..=10.0).contains(&self.traj_reward.margin),
            "train.traj_reward.margin",
            "must be in [0, 10] m",
        )?;
        check(
            (0.0..=1.0).contains(&self.traj_reward.presence_threshold),
            "train.traj_reward.presence_threshold",
            "must be in [0, 1]",
        )?;
        check(
            (0.0..=100.0).contains(&self.falcon.aux_coef),
            "train.falcon.aux_coef",
            "must be in [0, 100]",
        )?;
        Ok(())
    }
}
