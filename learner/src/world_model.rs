//! World-model training (its own Adam, never touched by the PPO loss) and
//! its held-out metrics.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Bool, Device, Tensor};
use navthinker_collective::Collective;
use navthinker_model::losses::{ade_fde, cos_sim, depth_l1, depth_rmse, latent_consistency, presence_bce, reward_mse, scalar, trajectory_l2};
use navthinker_model::{NetworksConfig, WorldModel};
use serde::Serialize;

use crate::LearnerError;
use crate::config::WorldModelConfig;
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

/// Held-out metrics (`/worldmodel/eval`).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct WorldEval {
    pub windows: usize,
    /// Cosine similarity of `ẑ_{t+1}` to `z_{t+1}` over patches.
    pub cos_sim: f32,
    /// The same for the copy-last-frame guess `ẑ_{t+1} = z_t` (the baseline to beat).
    pub cos_sim_copy: f32,
    pub latent: f32,
    /// Depth decoded from `ẑ_{t+1}` against the true depth at `t+1` (normalized depth).
    pub depth_rmse: f32,
    /// Trajectories decoded from `ẑ_{t+1}` (metres).
    pub ade: f32,
    pub fde: f32,
}

/// Tensors of a window batch on `device`.
struct Windows {
    z: Tensor<4>,
    actions: Tensor<2, burn::tensor::Int>,
    valid: Tensor<2, Bool>,
    last: Tensor<3>,
    target_z: Tensor<3>,
    depth: Tensor<4>,
    future: Tensor<4>,
    future_mask: Tensor<3>,
    presence: Tensor<2>,
    reward: Tensor<1>,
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
        future: tensor(b.target_future.clone(), [n, sh.humans, sh.horizon, 2], device),
        future_mask: mask.clone().unsqueeze_dim::<3>(2).expand([n, sh.humans, sh.horizon]),
        presence: mask,
        reward: tensor(b.target_reward.clone(), [n], device),
    }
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
    pub fn new(wm: WorldModel, net: &NetworksConfig, cfg: &WorldModelConfig, device: &Device) -> WorldTrainer {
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
    pub fn step(&mut self, b: &WindowBatch, sh: &ReplayShape, collective: &mut dyn Collective) -> Result<WorldStats, LearnerError> {
        let wm = self.wm.take().expect("the world model is present between updates");
        let w = windows(b, sh, self.patches, self.d_model, &self.device);
        let pred = wm.transition.predict(w.z, w.actions, Some(w.valid)); // [B, P, D]
        let latent = latent_consistency(pred.clone(), w.target_z);
        let ones = w.depth.ones_like();
        let depth = depth_l1(wm.depth.forward(pred.clone()), w.depth, ones);
        let traj = wm.trajectory.forward(pred.clone());
        let trajectory = trajectory_l2(traj.positions, w.future, w.future_mask);
        let presence = presence_bce(traj.presence, w.presence);
        let reward = reward_mse(wm.reward.forward(pred), w.reward);
        let c = &self.cfg;
        let total = latent.clone()
            + depth.clone().mul_scalar(c.depth_weight)
            + trajectory.clone().mul_scalar(c.traj_weight)
            + presence.clone().mul_scalar(c.presence_weight)
            + reward.clone().mul_scalar(c.reward_weight);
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
        let (wm, info) = reduce_clip_step(wm, &grads, collective, b.size as f32, c.max_grad_norm, &mut self.optim, c.lr, &self.inner)?;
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
        let (wm, info) = reduce_clip_step_empty(wm, collective, self.cfg.max_grad_norm, &mut self.optim, self.cfg.lr, &self.inner)?;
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

/// Held-out metrics of an inference world model on fixed windows; also
/// returns the first window's predicted depth (for pictures).
pub fn evaluate_world(wm: &WorldModel, b: &WindowBatch, sh: &ReplayShape, net: &NetworksConfig, device: &Device) -> (WorldEval, Vec<f32>) {
    let (p, d) = (net.transition.patches, net.transition.d_model);
    let w = windows(b, sh, p, d, device);
    let n = b.size;
    let pred = wm.transition.predict(w.z, w.actions, Some(w.valid));
    let flat = |t: Tensor<3>| t.reshape([n * p, d]);
    let depth_pred = wm.depth.forward(pred.clone());
    let traj = wm.trajectory.forward(pred.clone());
    let (ade, fde) = ade_fde(traj.positions, w.future, w.future_mask);
    let first = to_vec(depth_pred.clone().slice_dim(0, 0..1));
    let ev = WorldEval {
        windows: n,
        cos_sim: cos_sim(flat(pred.clone()), flat(w.target_z.clone())),
        cos_sim_copy: cos_sim(flat(w.last), flat(w.target_z.clone())),
        latent: scalar(latent_consistency(pred, w.target_z)),
        depth_rmse: depth_rmse(depth_pred, w.depth.clone(), w.depth.ones_like()),
        ade,
        fde,
    };
    (ev, first)
}

