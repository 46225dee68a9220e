//! The neural networks of NavThinker on burn 0.22.
//!
//! Networks take tensors and know nothing of the simulator or the cluster.
//! Each is a `#[derive(Config)]` + `#[derive(Module)]` pair; `forward`
//! documents its `# Shapes`. The backend is chosen at run time by
//! [`Backend`] (default: `flex`, pure Rust on the CPU).
//!
//! * [`Policy`]: DD-PPO actor-critic (ResNet-GN depth encoder, action and
//!   goal embeddings, a GRU stepped with an explicit hidden state, optional
//!   lookahead fusion) and [`FalconHeads`].
//! * [`PatchEncoder`]: the frozen ViT observation model `z = enc(d)`.
//! * [`TransitionModel`]: the block-causal action-conditioned transformer,
//!   with [`TransitionModel::imagine`] for all actions at once.
//! * [`DepthDecoder`] (DPT-style), [`TrajectoryDecoder`], [`RewardDecoder`],
//!   [`LookaheadProjection`].
//! * [`losses`]: losses and world-model metrics; [`grads`]: gradients as
//!   one flat buffer with a global-norm clip.
//! * [`ReferenceNet`]: the fixed net benchmarked against PyTorch; [`bench`].

pub mod backend;
pub mod bench;
mod bundle;
pub mod decoders;
mod error;
pub mod grads;
pub mod gru;
pub mod losses;
pub mod policy;
pub mod reference;
pub mod resnet;
pub mod transformer;
pub mod vit;
pub mod world_model;

pub use backend::{Backend, BackendError};
pub use bundle::{NetworksConfig, WorldModel};
pub use decoders::{
    DepthDecoder, DepthDecoderConfig, LookaheadConfig, LookaheadProjection, RewardDecoder,
    RewardDecoderConfig, TrajectoryDecoder, TrajectoryDecoderConfig, TrajectoryPrediction,
};
pub use error::{ShapeError, WeightsError};
pub use gru::{GruCell, GruCellConfig, LstmCell, LstmCellConfig};
pub use policy::{
    FalconHeads, FalconHeadsConfig, FalconOutput, Policy, PolicyConfig, PolicyInput, PolicyOutput,
};
pub use reference::{ReferenceBatch, ReferenceNet, ReferenceNetConfig, ReferenceTrainer};
pub use resnet::{ResNetEncoder, ResNetEncoderConfig};
pub use vit::{LoadReport, PatchEncoder, PatchEncoderConfig};
pub use world_model::{TransitionModel, TransitionModelConfig};

/// burn itself, so dependents use the exact same version and features.
pub use burn;
