//! World-model training (its own Adam, never touched by the PPO loss) and
//! its held-out metrics.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Bool, Device, Int, Tensor};
use navthinker_collective::Collective;
use navthinker_model::losses::{
    ade_fde, cos_sim, depth_l1, depth_rmse, latent_consistency, presence_bce, reward_mse, scalar,
    trajectory_l2,
};
use navthinker_model::{NetworksConfig, TrajectoryPrediction, WorldModel};
use serde::Serialize;

use crate::LearnerError;
use crate::config::{DecoderInput, TransitionKind, WorldModelConfig};
use crate::replay::{ReplayShape, WindowBatch};
use crate::step::{reduce_clip_step, reduce_clip_step_empty};
use crate::tensors::{bool_tensor, int_tensor, tensor, to_vec};

/// Losses of one world-model update.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct WorldStats {
    pub latent: f32,
    pub depth: f32,
    pub trajectory: f32,
    pub presence: f32,
    pub reward: f32,
    pub total: f32,
    pub grad_norm: f32,
}

/// Held-out metrics (`/worldmodel/eval`): the run files' type.
pub use navthinker_runfiles::WorldEval;

/// Tensors of a window batch on `device`.
struct Windows {
    z: Tensor<4>,
    actions: Tensor<2, burn::tensor::Int>,
    valid: Tensor<2, Bool>,
    last: Tensor<3>,
    target_z: Tensor<3>,
    depth: Tensor<4>,
    last_depth: Tensor<4>,
    future: Tensor<4>,
    future_mask: Tensor<3>,
    presence: Tensor<2>,
    /// The humans' state-goal rows at `τ` (a conditioned trajectory head's input).
    state: Option<Tensor<3>>,
    reward: Tensor<1>,
}

/// The trajectory head on `z`, given the state-goal rows when it is conditioned.
fn predict_trajectory(
    wm: &WorldModel,
    z: Tensor<3>,
    state: &Option<Tensor<3>>,
) -> TrajectoryPrediction {
    match state {
        Some(s) => wm.trajectory.forward_conditioned(z, s.clone()),
        None => wm.trajectory.forward(z),
    }
}

fn windows(b: &WindowBatch, sh: &ReplayShape, p: usize, d: usize, device: &Device) -> Windows {
    let (n, h) = (b.size, sh.history);
    let side = (sh.pixels as f64).sqrt() as usize;
    let z = tensor(b.z.clone(), [n, h, p, d], device);
    let last = z.clone().slice_dim(1, h - 1..h).reshape([n, p, d]);
    let mask = tensor(b.target_mask.clone(), [n, sh.humans], device);
    Windows {
        z,
        actions: int_tensor(b.actions.clone(), [n, h], device),
        valid: bool_tensor(b.valid.clone(), [n, h], device),
        last,
        target_z: tensor(b.target_z.clone(), [n, p, d], device),
        depth: tensor(b.target_depth.clone(), [n, 1, side, side], device),
        last_depth: tensor(b.last_depth.clone(), [n, 1, side, side], device),
        future: tensor(b.target_future.clone(), [n, sh.humans, sh.horizon, 2], device),
        future_mask: mask.clone().unsqueeze_dim::<3>(2).expand([n, sh.humans, sh.horizon]),
        presence: mask,
        state: (sh.state > 0)
            .then(|| tensor(b.target_state.clone(), [n, sh.humans, sh.state], device)),
        reward: tensor(b.target_reward.clone(), [n], device),
    }
}

/// The world-model losses of one batch of windows (scalar tensors).
#[derive(Debug, Clone)]
pub struct WorldLosses {
    /// `‖ẑ_τ − z_τ‖²` per patch: the transition model's loss.
    pub latent: Tensor<1>,
    pub depth: Tensor<1>,
    pub trajectory: Tensor<1>,
    pub presence: Tensor<1>,
    pub reward: Tensor<1>,
    /// The heads' weighted sum (`depth_weight · depth + …`).
    pub heads: Tensor<1>,
    /// The weighted coupling losses on `ẑ_τ` (0 unless their weights are set).
    pub coupling: Tensor<1>,
    /// `latent + heads`.
    pub total: Tensor<1>,
}

/// The losses of `wm` on windows `b` under `cfg` (`decoder_input`,
/// `transition` and the weights); `p` patches of width `d`.
pub fn world_losses(
    wm: &WorldModel,
    b: &WindowBatch,
    sh: &ReplayShape,
    p: usize,
    d: usize,
    cfg: &WorldModelConfig,
    device: &Device,
) -> WorldLosses {
    let w = windows(b, sh, p, d, device);
    let pred = next_latent(wm, cfg.transition, w.z, w.actions, w.valid, w.last); // [B, P, D]
    let latent = latent_consistency(pred.clone(), w.target_z.clone());
    // Eq. 7: the heads read the real z_τ (their losses never reach the
    // transition model), or the prediction ẑ_τ (they do).
    let heads_in = match cfg.decoder_input {
        DecoderInput::Encoder => w.target_z,
        DecoderInput::Predicted => pred.clone(),
    };
    let ones = w.depth.ones_like();
    let depth = depth_l1(wm.depth.forward(heads_in.clone()), w.depth.clone(), ones);
    let traj = predict_trajectory(wm, heads_in.clone(), &w.state);
    let trajectory = trajectory_l2(traj.positions, w.future.clone(), w.future_mask.clone());
    let presence = presence_bce(traj.presence, w.presence);
    let reward = reward_mse(wm.reward.forward(heads_in), w.reward);
    let heads = depth.clone().mul_scalar(cfg.depth_weight)
        + trajectory.clone().mul_scalar(cfg.traj_weight)
        + presence.clone().mul_scalar(cfg.presence_weight)
        + reward.clone().mul_scalar(cfg.reward_weight);
    // Table V's coupling: the heads' depth and trajectory losses on ẑ_τ.
    let zero = || latent.zeros_like();
    let coupling_depth = if cfg.coupling_depth_weight > 0.0 {
        depth_l1(wm.depth.forward(pred.clone()), w.depth.clone(), w.depth.ones_like())
    } else {
        zero()
    };
    let coupling_traj = if cfg.coupling_traj_weight > 0.0 {
        trajectory_l2(
            predict_trajectory(wm, pred, &w.state).positions,
            w.future.clone(),
            w.future_mask.clone(),
        )
    } else {
        zero()
    };
    let coupling = coupling_depth.clone().mul_scalar(cfg.coupling_depth_weight)
        + coupling_traj.clone().mul_scalar(cfg.coupling_traj_weight);
    let total = latent.clone() + heads.clone() + coupling.clone();
    WorldLosses { latent, depth, trajectory, presence, reward, heads, coupling, total }
}

/// The world model being trained, with its optimizer.
pub struct WorldTrainer {
    wm: Option<WorldModel>,
    optim: ModuleOptimizer,
    device: Device,
    inner: Device,
    cfg: WorldModelConfig,
    patches: usize,
    d_model: usize,
    pub updates: u64,
    /// Steps skipped for a non-finite gradient since the last [`WorldTrainer::take_skipped`].
    skipped: u32,
}

impl std::fmt::Debug for WorldTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorldTrainer").field("updates", &self.updates).finish_non_exhaustive()
    }
}

impl WorldTrainer {
    /// `wm` on the autodiff `device`.
    pub fn new(
        wm: WorldModel,
        net: &NetworksConfig,
        cfg: &WorldModelConfig,
        device: &Device,
    ) -> WorldTrainer {
        WorldTrainer {
            wm: Some(wm),
            optim: AdamConfig::new().with_epsilon(1e-8).init(),
            device: device.clone(),
            inner: device.clone().inner(),
            cfg: cfg.clone(),
            patches: net.transition.patches,
            d_model: net.transition.d_model,
            updates: 0,
            skipped: 0,
        }
    }

    pub fn model(&self) -> &WorldModel {
        self.wm.as_ref().expect("the world model is present between updates")
    }

    /// An inference copy (for imagination during rollouts).
    pub fn inference(&self) -> WorldModel {
        self.model().valid()
    }

    pub fn optimizer(&self) -> &ModuleOptimizer {
        &self.optim
    }

    /// Replace weights and optimizer state (resume).
    pub fn restore(&mut self, wm: WorldModel, optim: ModuleOptimizer, updates: u64) {
        self.wm = Some(wm);
        self.optim = optim;
        self.updates = updates;
    }

    /// One update on a batch of windows.
    pub fn step(
        &mut self,
        b: &WindowBatch,
        sh: &ReplayShape,
        collective: &mut dyn Collective,
    ) -> Result<WorldStats, LearnerError> {
        let wm = self.wm.take().expect("the world model is present between updates");
        let l = world_losses(&wm, b, sh, self.patches, self.d_model, &self.cfg, &self.device);
        let (latent, depth, trajectory, presence, reward, total) =
            (l.latent, l.depth, l.trajectory, l.presence, l.reward, l.total);
        let c = &self.cfg;
        let mut s = WorldStats {
            latent: scalar(latent),
            depth: scalar(depth),
            trajectory: scalar(trajectory),
            presence: scalar(presence),
            reward: scalar(reward),
            total: scalar(total.clone()),
            grad_norm: 0.0,
        };
        let grads = GradientsParams::from_grads(total.backward(), &wm);
        let (wm, info) = reduce_clip_step(
            wm,
            &grads,
            collective,
            b.size as f32,
            c.max_grad_norm,
            &mut self.optim,
            c.lr,
            &self.inner,
        )?;
        self.wm = Some(wm);
        self.updates += 1;
        self.skipped += u32::from(info.skipped);
        s.grad_norm = info.grad_norm;
        Ok(s)
    }

    /// Take part in a world-model step with no batch (an empty replay on a
    /// rank that just joined): the other ranks' mean gradient is applied here too.
    pub fn step_empty(&mut self, collective: &mut dyn Collective) -> Result<(), LearnerError> {
        let wm = self.wm.take().expect("the world model is present between updates");
        let (wm, info) = reduce_clip_step_empty(
            wm,
            collective,
            self.cfg.max_grad_norm,
            &mut self.optim,
            self.cfg.lr,
            &self.inner,
        )?;
        self.wm = Some(wm);
        self.updates += 1;
        self.skipped += u32::from(info.skipped);
        Ok(())
    }

    /// Steps skipped for a non-finite gradient since the last call (the same on every rank).
    pub fn take_skipped(&mut self) -> u32 {
        std::mem::take(&mut self.skipped)
    }
}

/// `ẑ_τ` from a window: the transition model's prediction, or the window's
/// newest frame (`transition = "copy-last"`).
fn next_latent(
    wm: &WorldModel,
    kind: TransitionKind,
    z: Tensor<4>,
    actions: Tensor<2, Int>,
    valid: Tensor<2, Bool>,
    last: Tensor<3>,
) -> Tensor<3> {
    match kind {
        TransitionKind::Learned => wm.transition.predict(z, actions, Some(valid)),
        TransitionKind::CopyLast => last,
    }
}

/// Held-out metrics of an inference world model on fixed windows; also
/// returns the first window's predicted depth (for pictures).
pub fn evaluate_world(
    wm: &WorldModel,
    kind: TransitionKind,
    b: &WindowBatch,
    sh: &ReplayShape,
    net: &NetworksConfig,
    device: &Device,
) -> (WorldEval, Vec<f32>) {
    let (p, d) = (net.transition.patches, net.transition.d_model);
    let w = windows(b, sh, p, d, device);
    let n = b.size;
    let pred = next_latent(wm, kind, w.z, w.actions, w.valid, w.last.clone());
    let flat = |t: Tensor<3>| t.reshape([n * p, d]);
    let depth_pred = wm.depth.forward(pred.clone());
    let traj = predict_trajectory(wm, pred.clone(), &w.state);
    let (ade, fde) = ade_fde(traj.positions, w.future, w.future_mask);
    let first = to_vec(depth_pred.clone().slice_dim(0, 0..1));
    let ones = w.depth.ones_like();
    let ev = WorldEval {
        windows: n as u64,
        cos_sim: cos_sim(flat(pred.clone()), flat(w.target_z.clone())),
        cos_sim_copy: cos_sim(flat(w.last.clone()), flat(w.target_z.clone())),
        cos_sim_delta: cos_sim(
            flat(pred.clone() - w.last.clone()),
            flat(w.target_z.clone() - w.last.clone()),
        ),
        latent: scalar(latent_consistency(pred, w.target_z.clone())),
        latent_copy: scalar(latent_consistency(w.last, w.target_z.clone())),
        depth_rmse: depth_rmse(depth_pred, w.depth.clone(), ones.clone()),
        depth_rmse_copy: depth_rmse(w.last_depth, w.depth.clone(), ones.clone()),
        depth_rmse_autoencode: depth_rmse(wm.depth.forward(w.target_z), w.depth, ones),
        ade,
        fde,
    };
    (ev, first)
}
