//! The networks of one method, configured together so their sizes agree.

use crate::ShapeError;
use burn::config::Config;
use burn::module::Module;
use burn::tensor::Device;

use crate::decoders::{
    DepthDecoder, DepthDecoderConfig, LookaheadConfig, RewardDecoder, RewardDecoderConfig,
    TrajectoryDecoder, TrajectoryDecoderConfig,
};
use crate::policy::{FalconHeadsConfig, PolicyConfig};
use crate::vit::PatchEncoderConfig;
use crate::world_model::{TransitionModel, TransitionModelConfig};

/// Every network of NavThinker with matching sizes. The defaults are the CPU
/// configuration: 64×64 depth, `P = 64`, `D = 128`, `d_l = 128`, GRU 512.
#[derive(Config, Debug)]
pub struct NetworksConfig {
    /// Frozen patch encoder.
    #[config(default = "PatchEncoderConfig::tiny()")]
    pub encoder: PatchEncoderConfig,
    /// Transition model.
    #[config(default = "TransitionModelConfig::new()")]
    pub transition: TransitionModelConfig,
    /// Depth decoder.
    #[config(default = "DepthDecoderConfig::new()")]
    pub depth: DepthDecoderConfig,
    /// Trajectory decoder.
    #[config(default = "TrajectoryDecoderConfig::new()")]
    pub trajectory: TrajectoryDecoderConfig,
    /// Reward decoder.
    #[config(default = "RewardDecoderConfig::new()")]
    pub reward: RewardDecoderConfig,
    /// Lookahead projection.
    #[config(default = "LookaheadConfig::new()")]
    pub lookahead: LookaheadConfig,
    /// Policy (its `lookahead_dim` is set from `lookahead` by [`NetworksConfig::lookahead_policy`]).
    #[config(default = "PolicyConfig::new()")]
    pub policy: PolicyConfig,
    /// Falcon's auxiliary heads.
    #[config(default = "FalconHeadsConfig::new()")]
    pub falcon: FalconHeadsConfig,
}

impl NetworksConfig {
    /// The policy configuration with the lookahead input of this world model.
    pub fn lookahead_policy(&self) -> PolicyConfig {
        self.policy.clone().with_lookahead_dim(self.lookahead.output_dim())
    }

    /// Check that every size agrees (the encoder's `P`, `D` and grid feed
    /// the transition model and decoders; action counts match).
    pub fn check(&self) -> Result<(), ShapeError> {
        self.encoder.check().map_err(|e| e.within("encoder"))?;
        self.transition.check().map_err(|e| e.within("transition"))?;
        self.policy.encoder.check().map_err(|e| e.within("policy.encoder"))?;
        let d = self.encoder.d_model;
        let p = self.encoder.num_patches();
        let mut bad = Vec::new();
        for (name, v) in [
            ("transition.d_model", self.transition.d_model),
            ("depth.d_model", self.depth.d_model),
            ("trajectory.d_model", self.trajectory.d_model),
            ("reward.d_model", self.reward.d_model),
            ("lookahead.d_model", self.lookahead.d_model),
        ] {
            if v != d {
                bad.push(format!("{name} = {v} but encoder.d_model = {d}"));
            }
        }
        if self.transition.patches != p {
            bad.push(format!(
                "transition.patches = {} but the encoder makes {p}",
                self.transition.patches
            ));
        }
        if self.depth.grid != self.encoder.grid() {
            bad.push(format!(
                "depth.grid = {} but the encoder grid is {}",
                self.depth.grid,
                self.encoder.grid()
            ));
        }
        let a = self.policy.num_actions;
        if self.transition.num_actions != a || self.lookahead.num_actions != a {
            bad.push(format!(
                "action counts differ: policy {a}, transition {}, lookahead {}",
                self.transition.num_actions, self.lookahead.num_actions
            ));
        }
        if self.falcon.hidden != self.policy.hidden {
            bad.push(format!(
                "falcon.hidden = {} but policy.hidden = {}",
                self.falcon.hidden, self.policy.hidden
            ));
        }
        if bad.is_empty() { Ok(()) } else { Err(ShapeError(bad.join("; "))) }
    }

    /// Build the world model (transition model and decoders) on `device`.
    pub fn init_world_model(&self, device: &Device) -> WorldModel {
        WorldModel {
            transition: self.transition.init(device),
            depth: self.depth.init(device),
            trajectory: self.trajectory.init(device),
            reward: self.reward.init(device),
        }
    }
}

/// The trainable world model: transition model and decoder heads, stepped by
/// their own optimizer. The frozen encoder is kept apart.
#[derive(Module, Debug)]
pub struct WorldModel {
    /// `ẑ_{t+1} = f(z_{t−H+1..t}, a_{t−H+1..t})`.
    pub transition: TransitionModel,
    /// `ẑ → d̂`.
    pub depth: DepthDecoder,
    /// `ẑ → human trajectories`.
    pub trajectory: TrajectoryDecoder,
    /// `ẑ → r̂`.
    pub reward: RewardDecoder,
}
