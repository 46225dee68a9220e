//! `train.model`'s sizes turned into every network's configuration
//! ([`ModelConfig::networks`]), checked field by field.

use navthinker_model::{
    DepthDecoderConfig, FalconHeadsConfig, LookaheadConfig, NetworksConfig, PatchEncoderConfig,
    PolicyConfig, ResNetEncoderConfig, RewardDecoderConfig, TrajectoryDecoderConfig,
    TransitionModelConfig,
};

use super::{EncoderConfig, EncoderKind, ModelConfig, PolicyBackbone, RnnKind};
use crate::LearnerError;

impl ModelConfig {
    /// Every network's configuration for depth frames of side `resolution`,
    /// with our own trained patch encoder.
    pub fn networks(
        &self,
        resolution: usize,
        max_humans: usize,
        horizon: usize,
    ) -> Result<NetworksConfig, LearnerError> {
        self.networks_for(resolution, max_humans, horizon, &EncoderConfig::default())
    }

    /// The patch encoder's configuration, its grid side and its `D`: our
    /// own trained ViT over `resolution`² depth, or Depth-Anything-V2's.
    fn patch_encoder(
        &self,
        resolution: usize,
        encoder: &EncoderConfig,
    ) -> Result<(PatchEncoderConfig, usize, usize), LearnerError> {
        let bad = |f: &str, m: String| Err(LearnerError::config(format!("train.model.{f}"), m));
        Ok(match encoder.kind {
            EncoderKind::Trained => {
                if self.patch_size == 0 || !resolution.is_multiple_of(self.patch_size) {
                    return bad(
                        "patch_size",
                        format!(
                            "{} must divide env.depth.resolution = {resolution}",
                            self.patch_size
                        ),
                    );
                }
                let pe = PatchEncoderConfig::new()
                    .with_image_size(resolution)
                    .with_patch_size(self.patch_size)
                    .with_d_model(self.d_model)
                    .with_layers(self.encoder_layers)
                    .with_heads(self.heads);
                (pe, resolution / self.patch_size, self.d_model)
            }
            EncoderKind::Dav2Vits => {
                let size = if encoder.input_size == 0 { 518 } else { encoder.input_size };
                if !size.is_multiple_of(14) || size > 1036 {
                    return Err(LearnerError::config(
                        "train.encoder.input_size",
                        format!(
                            "{size} must be a multiple of 14 (the ViT's patch) up to 1036 (Depth-Anything-V2's weights are for 518; 224 is the paper's other size)"
                        ),
                    ));
                }
                let mut pe = PatchEncoderConfig::depth_anything_v2_vits()
                    .with_image_size(size)
                    .with_depth_input(true);
                match encoder.vit.as_slice() {
                    [] => {}
                    &[dm, layers, heads]
                        if dm > 0 && layers > 0 && heads > 0 && dm.is_multiple_of(heads) =>
                    {
                        pe = pe.with_d_model(dm).with_layers(layers).with_heads(heads)
                    }
                    v => {
                        return Err(LearnerError::config(
                            "train.encoder.vit",
                            format!(
                                "{v:?}: give [d_model, blocks, heads], heads dividing d_model (or leave it out for ViT-S)"
                            ),
                        ));
                    }
                }
                let d = pe.d_model;
                (pe, size / 14, d)
            }
        })
    }

    /// [`ModelConfig::networks`] with the patch encoder `encoder` chooses:
    /// Depth-Anything-V2's sets the world model's `P` and `D`.
    pub fn networks_for(
        &self,
        resolution: usize,
        max_humans: usize,
        horizon: usize,
        encoder: &EncoderConfig,
    ) -> Result<NetworksConfig, LearnerError> {
        let (patch_enc, grid, d) = self.patch_encoder(resolution, encoder)?;
        self.check_sizes(d)?;
        let net = self.assemble(patch_enc, grid, d, resolution, max_humans, horizon);
        net.check().map_err(|m| LearnerError::config("train.model", m.0))?;
        Ok(net)
    }

    /// The sizes' own checks, given the world model's `D`: heads dividing
    /// it, every size nonzero, at most 4 recurrent layers.
    fn check_sizes(&self, d: usize) -> Result<(), LearnerError> {
        let bad = |f: &str, m: String| Err(LearnerError::config(format!("train.model.{f}"), m));
        if self.heads == 0 || !d.is_multiple_of(self.heads) {
            return bad(
                "heads",
                format!("{} must divide the world model's d_model = {d}", self.heads),
            );
        }
        for (f, v) in [
            ("policy_hidden", self.policy_hidden),
            ("policy_base_planes", self.policy_base_planes),
            ("policy_rnn_layers", self.policy_rnn_layers),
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
        if self.policy_rnn_layers > 4 {
            return bad(
                "policy_rnn_layers",
                format!("{} must be in 1..=4", self.policy_rnn_layers),
            );
        }
        Ok(())
    }

    /// The policy's ResNet depth encoder for `policy_backbone` (input size
    /// and base planes not yet set).
    fn policy_encoder(&self) -> ResNetEncoderConfig {
        let b = self.policy_base_planes;
        match self.policy_backbone {
            PolicyBackbone::Small => ResNetEncoderConfig::cpu_default()
                .with_num_groups(if b.is_multiple_of(8) { 8 } else { 1 }),
            // Habitat's ResNet encoders: GroupNorm with base_planes / 2 groups.
            PolicyBackbone::Resnet18 => {
                ResNetEncoderConfig::resnet18_256().with_num_groups((b / 2).max(1))
            }
            PolicyBackbone::Resnet50 => {
                ResNetEncoderConfig::resnet50_256().with_num_groups((b / 2).max(1))
            }
        }
    }

    /// Every network's configuration around the patch encoder `patch_enc`
    /// (`grid`² patches of width `d`), unchecked.
    fn assemble(
        &self,
        patch_enc: PatchEncoderConfig,
        grid: usize,
        d: usize,
        resolution: usize,
        max_humans: usize,
        horizon: usize,
    ) -> NetworksConfig {
        let p = grid * grid;
        let b = self.policy_base_planes;
        let encoder = self.policy_encoder();
        NetworksConfig::new()
            .with_encoder(patch_enc)
            .with_transition(
                TransitionModelConfig::new()
                    .with_d_model(d)
                    .with_patches(p)
                    .with_layers(self.transition_layers)
                    .with_heads(self.heads)
                    .with_history(self.history),
            )
            .with_depth(
                DepthDecoderConfig::new()
                    .with_d_model(d)
                    .with_grid(grid)
                    .with_output_size(resolution)
                    .with_features(self.decoder_features),
            )
            .with_trajectory(
                TrajectoryDecoderConfig::new()
                    .with_d_model(d)
                    .with_humans(max_humans)
                    .with_horizon(horizon),
            )
            .with_reward(RewardDecoderConfig::new().with_d_model(d))
            .with_lookahead(
                LookaheadConfig::new().with_d_model(d).with_d_lookahead(self.d_lookahead),
            )
            .with_policy(
                PolicyConfig::new()
                    .with_hidden(self.policy_hidden)
                    .with_rnn_layers(self.policy_rnn_layers)
                    .with_lstm(self.policy_rnn == RnnKind::Lstm)
                    .with_encoder(encoder.with_input_size(resolution).with_base_planes(b)),
            )
            .with_falcon(
                FalconHeadsConfig::new()
                    .with_hidden(self.policy_hidden)
                    .with_humans(max_humans)
                    .with_horizon(horizon),
            )
    }
}
