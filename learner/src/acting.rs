//! The acting step shared by training rollouts and checkpoint evaluation:
//! encode the frame, imagine every action from the H-frame context, pool
//! the imaginations into the lookahead, run the policy, choose actions, and
//! (TrajR) the social cost of the executed action's predicted trajectories.

use std::time::Instant;

use burn::tensor::activation::{sigmoid, softmax};
use burn::tensor::{Bool, Device, Int, Tensor};
use navthinker_model::{PatchEncoder, PolicyInput, WorldModel};

use crate::actor_critic::ActorCritic;
use crate::config::{TrajRewardConfig, TransitionKind};
use crate::social::social_cost;
use crate::tensors::{bool_tensor, goal_features, int_tensor, tensor, to_vec};

/// Per-row world-model context: the last `H` frames' features and actions.
#[derive(Debug, Clone)]
pub struct Context {
    pub rows: usize,
    pub history: usize,
    /// `P · D` floats per frame.
    pub frame: usize,
    /// `[rows, H, P·D]`, oldest first.
    pub z: Vec<f32>,
    /// `[rows, H − 1]`: the action taken after each of the first `H − 1` frames.
    pub actions: Vec<i64>,
    /// `[rows, H]`: the frame belongs to the current episode.
    pub valid: Vec<bool>,
}

impl Context {
    pub fn new(rows: usize, history: usize, frame: usize) -> Context {
        Context {
            rows,
            history,
            frame,
            z: vec![0.0; rows * history * frame],
            actions: vec![0; rows * history.saturating_sub(1)],
            valid: vec![false; rows * history],
        }
    }

    /// Push the newest frame of every row; `prev_action[i]` is the action
    /// taken after the frame that was newest before (ignored at an episode
    /// start, `keep[i] == 0`, which clears the row's history).
    pub fn push(&mut self, z: &[f32], prev_action: &[i64], keep: &[f32]) {
        let (h, f) = (self.history, self.frame);
        for i in 0..self.rows {
            let zs = &mut self.z[i * h * f..(i + 1) * h * f];
            zs.copy_within(f.., 0);
            zs[(h - 1) * f..].copy_from_slice(&z[i * f..(i + 1) * f]);
            let vs = &mut self.valid[i * h..(i + 1) * h];
            vs.copy_within(1.., 0);
            vs[h - 1] = true;
            if h > 1 {
                let a = &mut self.actions[i * (h - 1)..(i + 1) * (h - 1)];
                a.copy_within(1.., 0);
                a[h - 2] = prev_action[i];
            }
            if keep[i] == 0.0 {
                vs[..h - 1].iter_mut().for_each(|v| *v = false);
            }
        }
    }
}

/// One acting step's inputs for `rows` robots.
#[derive(Debug)]
pub struct Observation<'a> {
    /// `[rows, S·S]` depth in [0, 1].
    pub depth: &'a [f32],
    /// `[rows, 2]` `(ρ, φ)`.
    pub gps: &'a [f32],
    pub prev_action: &'a [i64],
    pub keep: &'a [f32],
    /// `[rows, N, HUMAN_STATE_DIM]`: every human's privileged state-goal
    /// row, by simulator slot, for a conditioned trajectory head (training
    /// and evaluation only; `None` on a robot, where that head's predictions,
    /// and so TrajR and the predicted humans, are left out).
    pub human_state: Option<&'a [f32]>,
}

/// What one acting step produced (host copies).
#[derive(Debug, Clone, Default)]
pub struct Acted {
    pub actions: Vec<i64>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
    /// Recurrent state after the step, `[rows, state_size]` (every layer's; `h` and `c` for an LSTM).
    pub hidden: Vec<f32>,
    /// Pooled imagined features `[rows, |A|, D]` (lookahead methods).
    pub pooled: Vec<f32>,
    /// Encoded current frames `[rows, P·D]` (world-model methods).
    pub z: Vec<f32>,
    /// `−c_soc · max(0, m − min_i ‖p̂_i‖)` per row (TrajR only; else zeros).
    pub social: Vec<f32>,
    /// The policy's probabilities `[rows, |A|]`.
    pub probs: Vec<f32>,
    /// With [`ActingNets::act_summarized`] on a lookahead method, per row and
    /// candidate action `[rows, |A|]`: the nearest human the trajectory head
    /// predicts (at its last step) after the imagined action, metres
    /// (`f32::INFINITY` when none is predicted present), and the imagined
    /// frame's mean squared feature change from the current one. Else empty.
    pub nearest: Vec<f32>,
    pub change: Vec<f32>,
    /// With [`ActingNets::act_summarized`] on a lookahead method, what the
    /// trajectory head predicts after each imagined action: positions
    /// `[rows, |A|, N, T, 2]` (metres, in the robot frame after the action:
    /// x forward, y left) and presence probabilities `[rows, |A|, N]`. Else empty.
    pub predicted: Vec<f32>,
    pub presence: Vec<f32>,
    /// Seconds spent in the encoder, imagination and trajectory decoding.
    pub world_seconds: f64,
    /// Seconds spent in the policy (and sampling).
    pub policy_seconds: f64,
}

/// Inference copies of the networks a method acts with.
#[derive(Debug)]
pub struct ActingNets {
    pub ac: ActorCritic,
    pub encoder: Option<PatchEncoder>,
    pub world: Option<WorldModel>,
    /// The transition model's `H` and `P · D` (for [`Context`]).
    pub history: usize,
    pub frame: usize,
    /// `train.world_model.transition`: learned, or the current frame for every action.
    pub transition: TransitionKind,
    pub device: Device,
}

/// How actions are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionChoice {
    Sample,
    Greedy,
}

impl ActingNets {
    /// `ẑ^{(a)}_{t+1}` for every action from a context window (see
    /// [`navthinker_model::TransitionModel::imagine`]); with
    /// `transition = "copy-last"`, the window's newest frame for every action.
    ///
    /// # Shapes
    /// - `z`: `[n, K, P, D]`, `past_actions`: `[n, K − 1]`, `valid`: `[n, K]`
    /// - output: `[n, |A|, P, D]`
    pub fn imagine(
        &self,
        wm: &WorldModel,
        z: Tensor<4>,
        past_actions: Option<Tensor<2, Int>>,
        valid: Tensor<2, Bool>,
    ) -> Tensor<4> {
        match self.transition {
            TransitionKind::Learned => wm.transition.imagine(z, past_actions, Some(valid)),
            TransitionKind::CopyLast => {
                let [n, k, p, d] = z.dims();
                let na = wm.transition.num_actions();
                z.slice_dim(1, k - 1..k).expand([n, na, p, d])
            }
        }
    }

    /// `ẑ^{(a)}_{t+1}` for every row of `ctx` and every action:
    /// `[rows, |A|, P·D]` (`None` without a world model).
    pub fn imagine_context(&self, ctx: &Context) -> Option<Vec<f32>> {
        let wm = self.world.as_ref()?;
        let (zc, pa, valid) =
            context_tensors(ctx, 0..ctx.rows, wm.transition.patches(), &self.device);
        Some(to_vec(self.imagine(wm, zc, pa, valid)))
    }

    /// The depth decoded from row `row`'s newest context frame `z_t`,
    /// then from its imagination `ẑ^{(a)}_{t+1}` of every action:
    /// `[1 + |A|, S·S]`, normalized depth (`None` without a world model).
    pub fn imagine_depth(&self, ctx: &Context, row: usize) -> Option<Vec<f32>> {
        let wm = self.world.as_ref()?;
        let (zc, pa, valid) =
            context_tensors(ctx, row..row + 1, wm.transition.patches(), &self.device);
        let [_, h, p, d] = zc.dims();
        let imagined = self.imagine(wm, zc.clone(), pa, valid); // [1, A, P, D]
        let na = imagined.dims()[1];
        let now = zc.slice_dim(1, h - 1..h).reshape([1, p, d]);
        Some(to_vec(wm.depth.forward(Tensor::cat(vec![now, imagined.reshape([na, p, d])], 0))))
    }

    /// One step for all rows: encode, imagine every action, lookahead, policy, sample, social cost.
    pub fn act(
        &self,
        obs: &Observation<'_>,
        hidden: &[f32],
        ctx: Option<&mut Context>,
        choice: ActionChoice,
        traj: Option<&TrajRewardConfig>,
        uniforms: &[f32],
    ) -> Acted {
        self.act_inner(obs, hidden, ctx, choice, traj, uniforms).0
    }

    /// [`ActingNets::act`] with the per-action summary of the imagination
    /// ([`Acted::nearest`], [`Acted::change`]) on lookahead methods.
    pub fn act_summarized(
        &self,
        obs: &Observation<'_>,
        hidden: &[f32],
        ctx: Option<&mut Context>,
        choice: ActionChoice,
        uniforms: &[f32],
        presence_threshold: f32,
    ) -> Acted {
        let (mut out, imagined) = self.act_inner(obs, hidden, ctx, choice, None, uniforms);
        if let (Some(wm), Some(im)) = (&self.world, imagined) {
            let [n, na, p, d] = im.dims();
            let z = tensor(out.z.clone(), [n, 1, p, d], &self.device);
            out.change =
                to_vec((im.clone() - z).powi_scalar(2).mean_dim(3).mean_dim(2).reshape([n * na]));
            // Each row's state rows once per candidate action.
            let state = obs.human_state.filter(|_| wm.trajectory.is_conditioned()).map(|s| {
                let per = s.len() / n.max(1);
                (0..n * na)
                    .flat_map(|r| s[(r / na) * per..(r / na + 1) * per].iter().copied())
                    .collect::<Vec<f32>>()
            });
            let Some((pos, pres)) = self.predict_humans(wm, im.reshape([n * na, p, d]), state)
            else {
                return out;
            };
            let nh = pres.len() / (n * na).max(1);
            let t = pos.len() / (n * na * nh * 2).max(1);
            out.nearest = (0..n * na)
                .map(|r| {
                    (0..nh)
                        .filter(|&h| pres[r * nh + h] >= presence_threshold)
                        .map(|h| {
                            let o = ((r * nh + h) * t + t - 1) * 2;
                            pos[o].hypot(pos[o + 1])
                        })
                        .fold(f32::INFINITY, f32::min)
                })
                .collect();
            out.predicted = pos;
            out.presence = pres;
        }
        out
    }

    /// Whether the trajectory head is the state-goal–conditioned one (it
    /// needs [`Observation::human_state`]).
    pub fn trajectory_conditioned(&self) -> bool {
        self.world.as_ref().is_some_and(|w| w.trajectory.is_conditioned())
    }

    /// The trajectory head on `z` `[m, P, D]`: positions `[m, N, T, 2]` and
    /// presence probabilities `[m, N]`. The conditioned head takes `state`
    /// (`[m, N, S]`, host) and its presence is the state's present flag;
    /// without `state` it predicts nothing (`None`).
    fn predict_humans(
        &self,
        wm: &WorldModel,
        z: Tensor<3>,
        state: Option<Vec<f32>>,
    ) -> Option<(Vec<f32>, Vec<f32>)> {
        if !wm.trajectory.is_conditioned() {
            let pred = wm.trajectory.forward(z);
            return Some((to_vec(pred.positions), to_vec(sigmoid(pred.presence))));
        }
        let state = state?;
        let m = z.dims()[0];
        let dim = crate::HUMAN_STATE_DIM;
        let nh = state.len() / (m * dim).max(1);
        let present: Vec<f32> = state.chunks_exact(dim).map(|r| r[0]).collect();
        let pred = wm.trajectory.forward_conditioned(z, tensor(state, [m, nh, dim], &self.device));
        Some((to_vec(pred.positions), present))
    }

    /// The step, and the imagined frames `[rows, |A|, P, D]` of lookahead methods.
    fn act_inner(
        &self,
        obs: &Observation<'_>,
        hidden: &[f32],
        ctx: Option<&mut Context>,
        choice: ActionChoice,
        traj: Option<&TrajRewardConfig>,
        uniforms: &[f32],
    ) -> (Acted, Option<Tensor<4>>) {
        let t0 = Instant::now();
        let dev = &self.device;
        let n = obs.keep.len();
        let side = ((obs.depth.len() / n.max(1)) as f64).sqrt() as usize;
        let depth = tensor(obs.depth.to_vec(), [n, 1, side, side], dev);
        let mut out = Acted::default();
        let (lookahead, imagined) = self.encode_and_imagine(obs, &depth, ctx, traj, &mut out);
        out.world_seconds = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let probs = self.run_policy(obs, hidden, depth, lookahead, &mut out);
        choose_actions(&mut out, &probs, n, choice, uniforms);
        out.policy_seconds = t1.elapsed().as_secs_f64();
        out.social = vec![0.0; n];
        let t2 = Instant::now();
        self.add_social_cost(obs, traj, imagined.clone(), &mut out);
        out.world_seconds += t2.elapsed().as_secs_f64();
        (out, imagined)
    }

    /// Encode the frame (`out.z`) into `ctx` and, where the lookahead or
    /// TrajR needs them, imagine every action (`out.pooled`): the policy's
    /// lookahead input and the imagined frames `[n, |A|, P, D]`.
    fn encode_and_imagine(
        &self,
        obs: &Observation<'_>,
        depth: &Tensor<4>,
        ctx: Option<&mut Context>,
        traj: Option<&TrajRewardConfig>,
        out: &mut Acted,
    ) -> (Option<Tensor<2>>, Option<Tensor<4>>) {
        let dev = &self.device;
        let n = obs.keep.len();
        let mut imagined = None;
        let lookahead = match (&self.encoder, &self.world, ctx) {
            (Some(enc), Some(wm), Some(ctx)) => {
                let z = enc.forward(depth.clone()); // [n, P, D]
                let [_, p, d] = z.dims();
                out.z = to_vec(z);
                ctx.push(&out.z, obs.prev_action, obs.keep);
                let (zc, pa, valid) = context_tensors(ctx, 0..n, p, dev);
                // Imagination feeds the lookahead input and the trajectory
                // reward; without either (navthinker-base) the frame is only
                // encoded, for the world model's replay.
                if self.ac.lookahead.is_some() || traj.is_some() {
                    let im = self.imagine(wm, zc, pa, valid); // [n, |A|, P, D]
                    let na = im.dims()[1];
                    let pooled = im.clone().mean_dim(2).reshape([n, na, d]);
                    out.pooled = to_vec(pooled.clone());
                    imagined = Some(im);
                    self.ac.lookahead.as_ref().map(|l| l.forward_pooled(pooled))
                } else {
                    None
                }
            }
            _ => None,
        };
        (lookahead, imagined)
    }

    /// The policy's step for every row (`out.probs`, `out.values`,
    /// `out.hidden`); returns the probabilities `[n, |A|]`.
    fn run_policy(
        &self,
        obs: &Observation<'_>,
        hidden: &[f32],
        depth: Tensor<4>,
        lookahead: Option<Tensor<2>>,
        out: &mut Acted,
    ) -> Vec<f32> {
        let dev = &self.device;
        let n = obs.keep.len();
        let input = PolicyInput {
            depth,
            goal: tensor(goal_features(obs.gps), [n, 3], dev),
            prev_action: int_tensor(obs.prev_action.to_vec(), [n], dev),
            lookahead,
        };
        let hs = self.ac.policy.state_size();
        let o = self.ac.policy.step(
            &input,
            tensor(hidden.to_vec(), [n, hs], dev),
            tensor(obs.keep.to_vec(), [n], dev),
        );
        let probs = to_vec(softmax(o.logits, 1));
        out.probs = probs.clone();
        out.values = to_vec(o.value);
        out.hidden = to_vec(o.state);
        probs
    }

    /// TrajR: `out.social` from the trajectories predicted after each row's
    /// executed action (left as it is without TrajR or a prediction).
    fn add_social_cost(
        &self,
        obs: &Observation<'_>,
        traj: Option<&TrajRewardConfig>,
        imagined: Option<Tensor<4>>,
        out: &mut Acted,
    ) {
        let dev = &self.device;
        let n = obs.keep.len();
        if let (Some(cfg), Some(im), Some(wm)) = (traj, imagined, &self.world) {
            let [_, na, p, d] = im.dims();
            // ẑ^{(a_t)}_{t+1} of the executed action, per row.
            let idx: Vec<i64> =
                out.actions.iter().enumerate().map(|(i, &a)| (i * na) as i64 + a).collect();
            let chosen = im.reshape([n * na, p, d]).select(0, int_tensor(idx, [n], dev));
            if let Some((pos, pres)) =
                self.predict_humans(wm, chosen, obs.human_state.map(<[f32]>::to_vec))
            {
                out.social = social_cost(&pos, &pres, n, cfg);
            }
        }
    }
}

/// Each row's action from its probabilities (`probs`, `[n, |A|]`) by
/// `choice`, and its log-probability (`out.actions`, `out.log_probs`).
fn choose_actions(
    out: &mut Acted,
    probs: &[f32],
    n: usize,
    choice: ActionChoice,
    uniforms: &[f32],
) {
    let na = probs.len() / n.max(1);
    out.actions = Vec::with_capacity(n);
    out.log_probs = Vec::with_capacity(n);
    for (row, &u) in probs.chunks_exact(na).zip(uniforms) {
        let a = match choice {
            ActionChoice::Greedy => {
                row.iter().enumerate().fold(0, |b, (i, &p)| if p > row[b] { i } else { b })
            }
            ActionChoice::Sample => sample(row, u),
        };
        out.actions.push(a as i64);
        out.log_probs.push(row[a].max(1e-30).ln());
    }
}

/// Rows `rows` of a context as the transition model takes them: features
/// `[r, H, P, D]`, past actions `[r, H − 1]` (none for `H = 1`), validity `[r, H]`.
fn context_tensors(
    ctx: &Context,
    rows: std::ops::Range<usize>,
    patches: usize,
    dev: &Device,
) -> (Tensor<4>, Option<Tensor<2, Int>>, Tensor<2, Bool>) {
    let (h, f, r) = (ctx.history, ctx.frame, rows.len());
    let d = f / patches.max(1);
    let zc = tensor(ctx.z[rows.start * h * f..rows.end * h * f].to_vec(), [r, h, patches, d], dev);
    let pa = (h > 1).then(|| {
        int_tensor(ctx.actions[rows.start * (h - 1)..rows.end * (h - 1)].to_vec(), [r, h - 1], dev)
    });
    let valid = bool_tensor(ctx.valid[rows.start * h..rows.end * h].to_vec(), [r, h], dev);
    (zc, pa, valid)
}

/// Inverse-CDF sampling of one categorical row with a uniform `u` in [0, 1).
pub fn sample(probs: &[f32], u: f32) -> usize {
    let mut acc = 0.0;
    for (i, &p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return i;
        }
    }
    probs.len() - 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn context_shifts_and_resets() {
        let mut c = Context::new(1, 3, 1);
        c.push(&[1.0], &[9], &[0.0]);
        c.push(&[2.0], &[1], &[1.0]);
        assert_eq!(c.z, vec![0.0, 1.0, 2.0]);
        assert_eq!(c.valid, vec![false, true, true]);
        assert_eq!(c.actions, vec![9, 1]);
        c.push(&[3.0], &[2], &[1.0]);
        assert_eq!(c.z, vec![1.0, 2.0, 3.0]);
        assert_eq!(c.valid, vec![true, true, true]);
        assert_eq!(c.actions[1], 2);
        c.push(&[4.0], &[3], &[0.0]); // a new episode: only the newest frame counts
        assert_eq!(c.valid, vec![false, false, true]);
    }

    #[test]
    fn sampling_follows_the_cdf() {
        let p = [0.1, 0.6, 0.3, 0.0];
        assert_eq!(sample(&p, 0.05), 0);
        assert_eq!(sample(&p, 0.5), 1);
        assert_eq!(sample(&p, 0.95), 2);
        assert_eq!(sample(&p, 0.99999), 2);
    }
}
