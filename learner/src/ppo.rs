//! The PPO update (CleanRL's order, habitat-baselines' DD-PPO defaults):
//! GAE over the rollout, then `epochs` passes of `minibatches` recurrent
//! minibatches split by environment; each minibatch replays its rows' whole
//! rollout through the GRU from the stored initial state, computes the
//! clipped surrogate, clipped value loss and entropy (plus Falcon's
//! auxiliary losses for `falcon`), and steps Adam through the ranks' collective with a global-norm clip.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};
use navthinker_model::losses::{PpoCoefficients, cross_entropy, ppo_losses, scalar, trajectory_l2};
use navthinker_model::{FalconOutput, PolicyInput, PolicyOutput};
use rand::Rng;
use rand::seq::SliceRandom;
use serde::Serialize;

use navthinker_collective::Collective;

use crate::LearnerError;
use crate::actor_critic::ActorCritic;
use crate::config::PpoConfig;
use crate::rollout::RolloutStorage;
use crate::step::{reduce_clip_step, reduce_clip_step_empty};
use crate::tensors::{int_tensor, tensor};

/// Means over the minibatches of one update (`/train/stats`).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct PpoStats {
    pub policy: f32,
    pub value: f32,
    pub entropy: f32,
    pub approx_kl: f32,
    pub clipfrac: f32,
    pub explained_variance: f32,
    pub grad_norm: f32,
    /// Falcon's auxiliary losses before the `0.1·sigmoid` weighting (0 for other methods).
    pub aux_count: f32,
    pub aux_position: f32,
    pub aux_future: f32,
    /// Optimizer steps skipped because some rank's gradient was not finite
    /// (the same on every rank; their losses and non-finite norms are in the means).
    pub skipped_steps: u32,
}

/// The actor-critic with its Adam state.
pub struct PpoTrainer {
    ac: Option<ActorCritic>,
    optim: ModuleOptimizer,
    device: Device,
    inner: Device,
    cfg: PpoConfig,
    aux_coef: f32,
}

impl std::fmt::Debug for PpoTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PpoTrainer").field("cfg", &self.cfg).finish_non_exhaustive()
    }
}

impl PpoTrainer {
    /// `ac` on the autodiff `device`; `aux_coef` weights Falcon's losses (if the heads exist).
    pub fn new(ac: ActorCritic, cfg: &PpoConfig, aux_coef: f32, device: &Device) -> PpoTrainer {
        PpoTrainer {
            ac: Some(ac),
            optim: AdamConfig::new().with_epsilon(cfg.eps).init(),
            device: device.clone(),
            inner: device.clone().inner(),
            cfg: cfg.clone(),
            aux_coef,
        }
    }

    pub fn model(&self) -> &ActorCritic {
        self.ac.as_ref().expect("the actor-critic is present between updates")
    }

    /// An inference copy for acting.
    pub fn inference(&self) -> ActorCritic {
        self.model().valid()
    }

    pub fn optimizer(&self) -> &ModuleOptimizer {
        &self.optim
    }

    pub fn restore(&mut self, ac: ActorCritic, optim: ModuleOptimizer) {
        self.ac = Some(ac);
        self.optim = optim;
    }

    /// The learning rate of update `update` of `total` (linear decay to 0 if configured).
    pub fn lr(&self, update: u64, total: u64) -> f64 {
        if self.cfg.linear_lr_decay && total > 0 {
            self.cfg.lr * (1.0 - update.min(total) as f64 / total as f64)
        } else {
            self.cfg.lr
        }
    }

    /// GAE and the PPO epochs over `rollout`, splitting its rows into minibatches by
    /// environment (`robots` rows per environment).
    pub fn update(
        &mut self,
        rollout: &mut RolloutStorage,
        robots: usize,
        lr: f64,
        collective: &mut dyn Collective,
        rng: &mut impl Rng,
    ) -> Result<PpoStats, LearnerError> {
        let c = self.cfg.clone();
        rollout.compute_gae(c.gamma, c.gae_lambda);
        let mut stats =
            PpoStats { explained_variance: rollout.explained_variance(), ..Default::default() };
        if c.normalize_advantage {
            rollout.normalize_advantages();
        }
        let (mut count, mut empty_skipped) = (0.0f32, 0u32);
        for rows in self.minibatch_rows(rollout.rows, robots, rng) {
            if let Some(s) = self.minibatch(rollout, &rows, lr, collective, &mut empty_skipped)? {
                stats.skipped_steps += s.skipped_steps;
                stats.policy += s.policy;
                stats.value += s.value;
                stats.entropy += s.entropy;
                stats.approx_kl += s.approx_kl;
                stats.clipfrac += s.clipfrac;
                stats.grad_norm += s.grad_norm;
                stats.aux_count += s.aux_count;
                stats.aux_position += s.aux_position;
                stats.aux_future += s.aux_future;
                count += 1.0;
            }
        }
        stats.skipped_steps += empty_skipped;
        if count > 0.0 {
            for v in [
                &mut stats.policy,
                &mut stats.value,
                &mut stats.entropy,
                &mut stats.approx_kl,
                &mut stats.clipfrac,
                &mut stats.grad_norm,
                &mut stats.aux_count,
                &mut stats.aux_position,
                &mut stats.aux_future,
            ] {
                *v /= count;
            }
        }
        Ok(stats)
    }

    /// One minibatch step; `None` when this rank had no active rows (it took
    /// part with weight 0, adding to `empty_skipped` if that step was skipped).
    fn minibatch(
        &mut self,
        rollout: &RolloutStorage,
        rows: &[usize],
        lr: f64,
        collective: &mut dyn Collective,
        empty_skipped: &mut u32,
    ) -> Result<Option<PpoStats>, LearnerError> {
        let mb = Minibatch::gather(rollout, rows);
        if mb.active.is_empty() {
            if collective.world_size() > 1 {
                // The other ranks step: step with them, contributing nothing.
                let ac = self.ac.take().expect("the actor-critic is present between updates");
                let (ac, info) = reduce_clip_step_empty(
                    ac,
                    collective,
                    self.cfg.max_grad_norm,
                    &mut self.optim,
                    lr,
                    &self.inner,
                )?;
                self.ac = Some(ac);
                *empty_skipped += u32::from(info.skipped);
            }
            return Ok(None);
        }
        self.step_minibatch(rollout, rows, mb, lr, collective).map(Some)
    }

    /// Seconds the PPO epochs over `rollout` (its advantages as the last
    /// [`PpoTrainer::update`] left them) spend in the networks alone: the
    /// same minibatches, each timed alone.
    ///
    /// Each minibatch's host buffers are gathered before its clock starts, so
    /// what is timed is the networks' work (tensor uploads, forward, losses,
    /// backward, the gradient's flatten and clip, Adam). The weights take the steps.
    pub fn time_update(
        &mut self,
        rollout: &RolloutStorage,
        robots: usize,
        lr: f64,
        collective: &mut dyn Collective,
        rng: &mut impl Rng,
    ) -> Result<f64, LearnerError> {
        let mut total = 0.0;
        for rows in self.minibatch_rows(rollout.rows, robots, rng) {
            let mb = Minibatch::gather(rollout, &rows);
            if mb.active.is_empty() {
                continue;
            }
            let t = std::time::Instant::now();
            self.step_minibatch(rollout, &rows, mb, lr, collective)?;
            total += t.elapsed().as_secs_f64();
        }
        Ok(total)
    }

    /// The rows of every minibatch of every epoch, in order: each epoch
    /// shuffles the environments (`robots` rows each) and cuts them into
    /// `minibatches` near-equal parts.
    fn minibatch_rows(&self, rows: usize, robots: usize, rng: &mut impl Rng) -> Vec<Vec<usize>> {
        let envs = rows / robots.max(1);
        let mb = self.cfg.minibatches.min(envs).max(1);
        let mut out = Vec::with_capacity(self.cfg.epochs * mb);
        for _ in 0..self.cfg.epochs {
            let mut order: Vec<usize> = (0..envs).collect();
            order.shuffle(rng);
            for chunk in 0..mb {
                out.push(
                    order[chunk * envs / mb..(chunk + 1) * envs / mb]
                        .iter()
                        .flat_map(|&e| e * robots..(e + 1) * robots)
                        .collect(),
                );
            }
        }
        out
    }

    fn step_minibatch(
        &mut self,
        rollout: &RolloutStorage,
        rows: &[usize],
        mb: Minibatch,
        lr: f64,
        collective: &mut dyn Collective,
    ) -> Result<PpoStats, LearnerError> {
        let (t_len, m, dev) = (rollout.len, rows.len(), self.device.clone());
        let n = t_len * m;
        let Minibatch { depth, goal, prev, keep, acts, logp, adv, ret, val, look, active } = mb;
        let ac = self.ac.take().expect("the actor-critic is present between updates");
        let obs = ReplayObs { depth, goal, prev, keep, look };
        let out = replay_policy(&ac, rollout, rows, obs, &dev);
        let na = active.len();
        let idx = int_tensor(active.clone(), [na], &dev);
        let pick = |v: Vec<f32>| tensor(v, [n], &dev).select(0, idx.clone());
        let coefs = PpoCoefficients {
            clip: self.cfg.clip,
            value_clip: self.cfg.clipped_value_loss.then_some(self.cfg.clip),
            value_coef: self.cfg.value_coef,
            entropy_coef: self.cfg.entropy_coef,
        };
        let l = ppo_losses(
            out.logits.select(0, idx.clone()),
            out.value.select(0, idx.clone()),
            int_tensor(acts, [n], &dev).select(0, idx.clone()),
            pick(logp),
            pick(adv),
            pick(ret),
            Some(pick(val)),
            coefs,
        );
        let mut s = PpoStats {
            policy: scalar(l.policy.clone()),
            value: scalar(l.value.clone()),
            entropy: scalar(l.entropy.clone()),
            approx_kl: scalar(l.approx_kl.clone()),
            clipfrac: scalar(l.clipfrac.clone()),
            ..Default::default()
        };
        let mut total = l.total;
        if let Some(heads) = &ac.falcon {
            let fo = heads.forward(out.hidden.select(0, idx.clone()));
            let aux = falcon_aux_losses(fo, rollout, rows, &active, &dev, &mut s);
            total = total + aux.mul_scalar(self.aux_coef);
        }
        let grads = GradientsParams::from_grads(total.backward(), &ac);
        let (ac, info) = reduce_clip_step(
            ac,
            &grads,
            collective,
            na as f32,
            self.cfg.max_grad_norm,
            &mut self.optim,
            lr,
            &self.inner,
        )?;
        self.ac = Some(ac);
        s.grad_norm = info.grad_norm;
        s.skipped_steps = u32::from(info.skipped);
        Ok(s)
    }
}

/// A minibatch's observation buffers, as [`Minibatch::gather`] made them.
struct ReplayObs {
    depth: Vec<f32>,
    goal: Vec<f32>,
    prev: Vec<i64>,
    keep: Vec<f32>,
    look: Vec<f32>,
}

/// Replay the minibatch rows' whole rollout through the GRU from their
/// stored initial state (every row's output, time-major).
fn replay_policy(
    ac: &ActorCritic,
    rollout: &RolloutStorage,
    rows: &[usize],
    obs: ReplayObs,
    dev: &Device,
) -> PolicyOutput {
    let (t_len, m) = (rollout.len, rows.len());
    let n = t_len * m;
    let ReplayObs { depth, goal, prev, keep, look } = obs;
    let hs = rollout.hidden_size;
    let h0: Vec<f32> =
        rows.iter().flat_map(|&r| rollout.hidden[r * hs..(r + 1) * hs].iter().copied()).collect();
    let lookahead = match (&ac.lookahead, rollout.lookahead_dim) {
        (Some(l), dim) if dim > 0 => {
            let d = dim / ac.policy.num_actions();
            Some(l.forward_pooled(tensor(look, [n, ac.policy.num_actions(), d], dev)))
        }
        _ => None,
    };
    let obs = PolicyInput {
        depth: tensor(depth, [n, 1, rollout.side, rollout.side], dev),
        goal: tensor(goal, [n, 3], dev),
        prev_action: int_tensor(prev, [n], dev),
        lookahead,
    };
    let (out, _) =
        ac.policy.forward_seq(&obs, tensor(h0, [m, hs], dev), tensor(keep, [t_len, m], dev));
    out
}

/// Falcon's auxiliary losses (human count, current positions, futures) of
/// the active rows, recorded unweighted in `s`: `Σ sigmoid(loss)`.
fn falcon_aux_losses(
    fo: FalconOutput,
    rollout: &RolloutStorage,
    rows: &[usize],
    active: &[i64],
    dev: &Device,
    s: &mut PpoStats,
) -> Tensor<1> {
    let (m, na) = (rows.len(), active.len());
    let (nh, hz) = (rollout.humans, rollout.horizon);
    let (mut pos, mut fut, mut mask, mut cnt) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &a in active {
        let (t, k) = (a as usize / m, a as usize % m);
        let j = t * rollout.rows + rows[k];
        let hf = &rollout.human_future[j * nh * (hz + 1) * 2..(j + 1) * nh * (hz + 1) * 2];
        let hm = &rollout.human_mask[j * nh..(j + 1) * nh];
        for h in 0..nh {
            let o = h * (hz + 1) * 2;
            pos.extend_from_slice(&hf[o..o + 2]);
            fut.extend_from_slice(&hf[o + 2..o + (hz + 1) * 2]);
        }
        mask.extend_from_slice(hm);
        cnt.push(hm.iter().filter(|&&x| x > 0.5).count() as i64);
    }
    let mk = tensor(mask, [na, nh], dev);
    let count = cross_entropy(fo.count_logits, int_tensor(cnt, [na], dev));
    let position = trajectory_l2(
        fo.positions.reshape([na, nh, 1, 2]),
        tensor(pos, [na, nh, 1, 2], dev),
        mk.clone().reshape([na, nh, 1]),
    );
    let future = trajectory_l2(
        fo.futures,
        tensor(fut, [na, nh, hz, 2], dev),
        mk.unsqueeze_dim::<3>(2).expand([na, nh, hz]),
    );
    s.aux_count = scalar(count.clone());
    s.aux_position = scalar(position.clone());
    s.aux_future = scalar(future.clone());
    // Falcon: each auxiliary loss enters as aux_coef · sigmoid(loss).
    sigmoid(count) + sigmoid(position) + sigmoid(future)
}

/// One minibatch's rows of a rollout, gathered time-major on the host.
struct Minibatch {
    depth: Vec<f32>,
    goal: Vec<f32>,
    prev: Vec<i64>,
    keep: Vec<f32>,
    acts: Vec<i64>,
    logp: Vec<f32>,
    adv: Vec<f32>,
    ret: Vec<f32>,
    val: Vec<f32>,
    look: Vec<f32>,
    /// Indices (`t·m + k`) of the active robot-steps.
    active: Vec<i64>,
}

impl Minibatch {
    fn gather(rollout: &RolloutStorage, rows: &[usize]) -> Minibatch {
        let (t_len, m) = (rollout.len, rows.len());
        let n = t_len * m;
        let px = rollout.side * rollout.side;
        let mut b = Minibatch {
            depth: Vec::with_capacity(n * px),
            goal: Vec::with_capacity(n * 3),
            prev: Vec::with_capacity(n),
            keep: Vec::with_capacity(n),
            acts: Vec::with_capacity(n),
            logp: Vec::with_capacity(n),
            adv: Vec::with_capacity(n),
            ret: Vec::with_capacity(n),
            val: Vec::with_capacity(n),
            look: Vec::with_capacity(n * rollout.lookahead_dim),
            active: Vec::new(),
        };
        for t in 0..t_len {
            for (k, &r) in rows.iter().enumerate() {
                let j = t * rollout.rows + r;
                b.depth.extend_from_slice(&rollout.depth[j * px..(j + 1) * px]);
                b.goal.extend_from_slice(&rollout.goal[j * 3..j * 3 + 3]);
                b.look.extend_from_slice(
                    &rollout.lookahead[j * rollout.lookahead_dim..(j + 1) * rollout.lookahead_dim],
                );
                b.prev.push(rollout.prev_action[j]);
                b.keep.push(rollout.keep[j]);
                b.acts.push(rollout.actions[j]);
                b.logp.push(rollout.log_probs[j]);
                b.adv.push(rollout.advantages[j]);
                b.ret.push(rollout.returns[j]);
                b.val.push(rollout.values[j]);
                if rollout.active[j] {
                    b.active.push((t * m + k) as i64);
                }
            }
        }
        b
    }
}
