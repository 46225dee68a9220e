//! The collector: this rank's environments (a [`VecEnv`] over its shard)
//! and the recurrent state that runs through them, stepping the policy with
//! world-model lookahead into [`RolloutStorage`] and the world model's replay.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use navthinker_env::vec_env::Buffers;
use navthinker_env::{Action, AssetCache, Dataset, EpisodeRecord, VecEnv};
use navthinker_learner::acting::{Acted, ActionChoice, Context, Observation};
use navthinker_learner::config::{TrajRewardConfig, TrajectoryTargets};
use navthinker_learner::targets::select_targets;
use navthinker_learner::tensors::goal_features;
use navthinker_learner::{ActingNets, Learner, ObsShape, RolloutStorage, StepRows};
use rand::Rng;

use crate::TrainError;
use crate::imagine::{Panel, imagine_panel};

/// What the collection loop is told before each step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Take the step.
    Continue,
    /// End the rollout here and learn from it (DD-PPO preemption).
    Preempt,
    /// Drop the rollout (a stop, a new generation).
    Abort,
}

/// One rollout.
#[derive(Debug, Default)]
pub struct RolloutReport {
    /// Steps taken (each a step of every row).
    pub steps: usize,
    /// Robot-steps taken.
    pub robot_steps: u64,
    pub aborted: bool,
    pub preempted: bool,
    /// Episodes that finished during the rollout.
    pub episodes: Vec<EpisodeRecord>,
    pub seconds: f64,
    pub env_seconds: f64,
    pub world_seconds: f64,
    pub policy_seconds: f64,
    /// Sum of the trajectory-reward terms added (TrajR).
    pub social_sum: f64,
}

/// The episode streams restart from a seed that depends on where the run is and on the rank.
fn env_seed(seed: u64, update: u64, rank: u64) -> u64 {
    seed ^ update.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ rank.wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

/// This rank's environments and recurrent state.
pub struct Collector {
    assets: Arc<AssetCache>,
    train_data: Arc<Dataset>,
    num_envs: usize,
    seed: u64,
    rank: u64,
    venv: VecEnv,
    rows: usize,
    robots: usize,
    /// The rollout being collected (what the PPO update learns from).
    pub storage: RolloutStorage,
    hidden: Vec<f32>,
    prev: Vec<i64>,
    keep: Vec<f32>,
    ctx: Option<Context>,
    uniforms: Vec<f32>,
    recent: VecDeque<bool>,
    traj: Option<TrajRewardConfig>,
    /// The run's clock: SPS counts from here (after the warm-up).
    started: Instant,
    steps_at_start: u64,
}

impl std::fmt::Debug for Collector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Collector")
            .field("rows", &self.rows)
            .field("rank", &self.rank)
            .finish_non_exhaustive()
    }
}

impl Collector {
    /// `num_envs` environments over `train_data` for `learner` (whose rows
    /// they must match), the episode streams of `rank` at `learner.update`.
    pub fn new(
        learner: &Learner,
        assets: Arc<AssetCache>,
        train_data: Arc<Dataset>,
        num_envs: usize,
        seed: u64,
        rank: u64,
    ) -> Result<Collector, TrainError> {
        if train_data.episodes.is_empty() {
            return Err(TrainError::field(
                "train.episodes.train",
                "no training episodes in this shard",
            ));
        }
        let venv = VecEnv::new(
            assets.clone(),
            train_data.clone(),
            num_envs,
            env_seed(seed, learner.update, rank),
        )?;
        let (rows, robots) = (venv.num_envs() * venv.robots_per_env(), venv.robots_per_env());
        if rows != learner.rows() {
            return Err(TrainError::field(
                "train.episodes.train",
                format!("{rows} robot rows, the learner was built for {}", learner.rows()),
            ));
        }
        let hs = learner.networks().policy.state_size();
        let net = learner.networks();
        let ctx = learner.has_replay().then(|| {
            Context::new(
                rows,
                net.transition.history,
                net.transition.patches * net.transition.d_model,
            )
        });
        let traj =
            learner.method().uses_traj_reward().then(|| learner.config().traj_reward.clone());
        Ok(Collector {
            assets,
            train_data,
            num_envs,
            seed,
            rank,
            venv,
            rows,
            robots,
            storage: learner.rollout_storage(),
            hidden: vec![0.0; rows * hs],
            prev: vec![Action::COUNT as i64; rows],
            keep: vec![0.0; rows],
            ctx,
            uniforms: vec![0.0; rows],
            recent: VecDeque::new(),
            traj,
            started: Instant::now(),
            steps_at_start: learner.env_steps,
        })
    }

    /// The rank whose episode streams these are.
    pub fn rank(&self) -> u64 {
        self.rank
    }

    /// Robot rows per environment.
    pub fn robots(&self) -> usize {
        self.robots
    }

    pub fn venv_mut(&mut self) -> &mut VecEnv {
        &mut self.venv
    }

    /// The current depth frames `[rows, S·S]`.
    pub fn depth(&self) -> &[f32] {
        &self.venv.buffers.depth
    }

    /// The world model's imagination panel (see [`crate::imagine`]) for
    /// robot 0 of environment 0 at its current observation (`None`
    /// without a world model). The recurrent state and context are not advanced.
    pub fn imagine_panel(&self, learner: &Learner) -> Result<Option<Panel>, TrainError> {
        let Some(ctx) = self.ctx.as_ref() else { return Ok(None) };
        let nets = learner.acting_nets();
        if nets.world.is_none() {
            return Ok(None);
        }
        let b = &self.venv.buffers;
        let mut peek = Some(ctx.clone());
        let obs = Observation {
            depth: &b.depth,
            gps: &b.gps_compass,
            prev_action: &self.prev,
            keep: &self.keep,
            human_state: Some(&b.human_state),
        };
        let acted =
            nets.act(&obs, &self.hidden, peek.as_mut(), ActionChoice::Greedy, None, &self.uniforms);
        let c = peek.as_ref().expect("the peeked context");
        let px = learner.shape().side * learner.shape().side;
        Ok(Some(imagine_panel(
            &nets,
            self.venv.env(0),
            0,
            c,
            0,
            &b.depth[..px],
            acted.actions[0] as usize,
        )?))
    }

    /// Success rate over the last 100 finished robot-episodes of this rank.
    pub fn recent_sr(&self) -> f64 {
        if self.recent.is_empty() {
            0.0
        } else {
            self.recent.iter().filter(|&&b| b).count() as f64 / self.recent.len() as f64
        }
    }

    /// Robot-steps per second learned from since [`Collector::start_clock`].
    pub fn sps(&self, env_steps: u64) -> f64 {
        env_steps.saturating_sub(self.steps_at_start) as f64
            / self.started.elapsed().as_secs_f64().max(1e-9)
    }

    /// Start the SPS clock (after the warm-up, or a restore) at `env_steps`.
    pub fn start_clock(&mut self, env_steps: u64) {
        self.started = Instant::now();
        self.steps_at_start = env_steps;
    }

    /// Start new environments (over `train_data` when given: a new shard)
    /// for `rank` at `update`, with fresh recurrent state. The replay is kept.
    pub fn reset(
        &mut self,
        learner: &Learner,
        train_data: Option<Arc<Dataset>>,
        rank: u64,
    ) -> Result<(), TrainError> {
        if let Some(d) = train_data {
            if d.episodes.is_empty() {
                return Err(TrainError::field(
                    "train.episodes.train",
                    "no training episodes in this shard",
                ));
            }
            self.train_data = d;
        }
        self.rank = rank;
        let venv = VecEnv::new(
            self.assets.clone(),
            self.train_data.clone(),
            self.num_envs,
            env_seed(self.seed, learner.update, rank),
        )?;
        if venv.num_envs() * venv.robots_per_env() != self.rows {
            return Err(TrainError::field(
                "train.episodes.train",
                "this shard has a different number of robots per episode",
            ));
        }
        self.venv = venv;
        self.hidden.iter_mut().for_each(|x| *x = 0.0);
        self.prev.iter_mut().for_each(|x| *x = Action::COUNT as i64);
        self.keep.iter_mut().for_each(|x| *x = 0.0);
        if let Some(c) = self.ctx.as_mut() {
            *c = Context::new(c.rows, c.history, c.frame);
        }
        Ok(())
    }

    /// Seconds the acting networks alone take for one rollout: `num_steps`
    /// acting steps plus the bootstrap step, on the current observation (a
    /// copy of the world-model context advances as in a rollout; nothing is
    /// stored and the simulator is not stepped). For `bench train`'s bound.
    pub fn time_acting(&self, learner: &Learner) -> f64 {
        let nets = learner.acting_nets();
        let b = &self.venv.buffers;
        let mut ctx = self.ctx.clone();
        let obs = Observation {
            depth: &b.depth,
            gps: &b.gps_compass,
            prev_action: &self.prev,
            keep: &self.keep,
            human_state: Some(&b.human_state),
        };
        let t = Instant::now();
        for _ in 0..self.storage.num_steps {
            nets.act(
                &obs,
                &self.hidden,
                ctx.as_mut(),
                ActionChoice::Sample,
                self.traj.as_ref(),
                &self.uniforms,
            );
        }
        let mut peek = ctx.clone();
        nets.act(&obs, &self.hidden, peek.as_mut(), ActionChoice::Greedy, None, &self.uniforms);
        t.elapsed().as_secs_f64()
    }

    /// One rollout of up to `train.ppo.num_steps` steps into `self.storage`
    /// (and the learner's replay); `control(steps_done)` is asked before
    /// each step. Actions are sampled from the learner's stream.
    pub fn collect(
        &mut self,
        learner: &mut Learner,
        control: &mut dyn FnMut(usize) -> Control,
    ) -> Result<RolloutReport, TrainError> {
        let t_update = Instant::now();
        let hs = learner.networks().policy.state_size();
        let nets = learner.acting_nets();
        let mut out = RolloutReport::default();
        self.storage.clear();
        self.storage.hidden[..self.rows * hs].copy_from_slice(&self.hidden);
        while !self.storage.is_full() {
            match control(self.storage.len) {
                Control::Continue => {}
                Control::Preempt => {
                    out.preempted = true;
                    break;
                }
                Control::Abort => {
                    out.aborted = true;
                    break;
                }
            }
            self.step(learner, &nets, &mut out)?;
        }
        out.steps = self.storage.len;
        out.robot_steps = (self.storage.len * self.rows) as u64;
        if !out.aborted && self.storage.len > 0 {
            self.bootstrap(&nets);
        }
        out.seconds = t_update.elapsed().as_secs_f64();
        Ok(out)
    }

    /// One step of every row: act, store step `t` of the rollout, step the
    /// environments, feed the replay, carry the recurrent state on.
    fn step(
        &mut self,
        learner: &mut Learner,
        nets: &ActingNets,
        out: &mut RolloutReport,
    ) -> Result<(), TrainError> {
        let t = self.storage.len;
        for x in self.uniforms.iter_mut() {
            *x = learner.rng.random::<f32>();
        }
        let b = &self.venv.buffers;
        let obs = Observation {
            depth: &b.depth,
            gps: &b.gps_compass,
            prev_action: &self.prev,
            keep: &self.keep,
            human_state: Some(&b.human_state),
        };
        let a = nets.act(
            &obs,
            &self.hidden,
            self.ctx.as_mut(),
            ActionChoice::Sample,
            self.traj.as_ref(),
            &self.uniforms,
        );
        out.world_seconds += a.world_seconds;
        out.policy_seconds += a.policy_seconds;
        let shape = learner.shape();
        store_observation(&mut self.storage, b, &self.prev, &self.keep, &a, t, shape);
        // What the replay needs of `t` before the environments move on.
        let replay = learner.has_replay();
        let seen = if replay { b.human_visible.clone() } else { Vec::new() };
        let state_dim = learner.networks().trajectory.state_dim;
        let state_t = if replay && state_dim > 0 { b.human_state.clone() } else { Vec::new() };
        let (actions, extra) = env_actions(&a, &b.active);
        out.social_sum += extra.iter().map(|&x| f64::from(x)).sum::<f64>();
        let te = Instant::now();
        self.venv.step(&actions, self.traj.as_ref().map(|_| extra.as_slice()))?;
        out.env_seconds += te.elapsed().as_secs_f64();
        let rows = self.rows;
        let rollout = &mut self.storage;
        let b = &self.venv.buffers;
        rollout.rewards[t * rows..(t + 1) * rows].copy_from_slice(&b.reward);
        rollout.dones[t * rows..(t + 1) * rows].copy_from_slice(&b.done);
        rollout.len += 1;
        if replay {
            let mode = learner.config().world_model.trajectory_targets;
            let step = replay_rows(rollout, t, rows, shape, mode, &seen, &state_t, state_dim);
            learner.push_replay(&a.z, &step);
        }
        self.hidden.copy_from_slice(&a.hidden);
        self.prev.copy_from_slice(&a.actions);
        self.after_step(out);
        Ok(())
    }

    /// Rows whose episode just reset start afresh; finished episodes are
    /// counted and kept.
    fn after_step(&mut self, out: &mut RolloutReport) {
        let k = self.robots;
        let b = &self.venv.buffers;
        for e in 0..self.rows / k.max(1) {
            let reset = b.reset[e];
            for j in e * k..(e + 1) * k {
                self.keep[j] = if reset { 0.0 } else { 1.0 };
                if reset {
                    self.prev[j] = Action::COUNT as i64;
                }
            }
        }
        for rec in self.venv.take_finished() {
            for r in &rec.robots {
                self.recent.push_back(r.success);
                if self.recent.len() > 100 {
                    self.recent.pop_front();
                }
            }
            out.episodes.push(rec);
        }
    }

    /// Bootstrap values of the observation after the rollout (the context is not advanced).
    fn bootstrap(&mut self, nets: &ActingNets) {
        let b = &self.venv.buffers;
        let mut ctx_peek = self.ctx.clone();
        let obs = Observation {
            depth: &b.depth,
            gps: &b.gps_compass,
            prev_action: &self.prev,
            keep: &self.keep,
            human_state: Some(&b.human_state),
        };
        let last = nets.act(
            &obs,
            &self.hidden,
            ctx_peek.as_mut(),
            ActionChoice::Greedy,
            None,
            &self.uniforms,
        );
        self.storage.last_values.copy_from_slice(&last.values);
    }
}

/// The observation side of step `t` and what the policy did on it.
fn store_observation(
    rollout: &mut RolloutStorage,
    b: &Buffers,
    prev: &[i64],
    keep: &[f32],
    a: &Acted,
    t: usize,
    shape: ObsShape,
) {
    let rows = prev.len();
    let at = |per: usize| t * rows * per..(t + 1) * rows * per;
    let (humans, horizon, px) = (shape.humans, shape.horizon, shape.side * shape.side);
    rollout.depth[at(px)].copy_from_slice(&b.depth);
    rollout.goal[at(3)].copy_from_slice(&goal_features(&b.gps_compass));
    rollout.prev_action[at(1)].copy_from_slice(prev);
    rollout.keep[at(1)].copy_from_slice(keep);
    let look_dim = rollout.lookahead_dim;
    if look_dim > 0 {
        rollout.lookahead[at(look_dim)].copy_from_slice(&a.pooled);
    }
    rollout.human_future[at(humans * (horizon + 1) * 2)].copy_from_slice(&b.human_future);
    rollout.human_mask[at(humans)].copy_from_slice(&b.human_mask);
    rollout.active[at(1)].copy_from_slice(&b.active);
    rollout.actions[at(1)].copy_from_slice(&a.actions);
    rollout.log_probs[at(1)].copy_from_slice(&a.log_probs);
    rollout.values[at(1)].copy_from_slice(&a.values);
}

/// The environments' actions (STOP for rows whose robot is done) and each
/// row's trajectory-reward term (0 for those rows).
fn env_actions(a: &Acted, active: &[bool]) -> (Vec<Action>, Vec<f32>) {
    let actions = a
        .actions
        .iter()
        .zip(active)
        .map(|(&x, &act)| {
            if act { Action::from_index(x as usize).unwrap_or(Action::Stop) } else { Action::Stop }
        })
        .collect();
    let extra = a.social.iter().zip(active).map(|(&s, &act)| if act { s } else { 0.0 }).collect();
    (actions, extra)
}

/// Step `t` of the rollout as the world model's replay keeps it, with the
/// trajectory targets `mode` selects (`seen`: the humans the camera saw at
/// `t`; `state_t`: their state rows, when the head is conditioned).
#[allow(clippy::too_many_arguments)]
fn replay_rows(
    rollout: &RolloutStorage,
    t: usize,
    rows: usize,
    shape: ObsShape,
    mode: TrajectoryTargets,
    seen: &[f32],
    state_t: &[f32],
    state_dim: usize,
) -> StepRows {
    let (humans, horizon, px) = (shape.humans, shape.horizon, shape.side * shape.side);
    let at = |per: usize| t * rows * per..(t + 1) * rows * per;
    let targets = select_targets(
        mode,
        &rollout.human_future[at(humans * (horizon + 1) * 2)],
        &rollout.human_mask[at(humans)],
        seen,
        rows,
        humans,
        horizon,
    );
    let j = at(1);
    StepRows {
        depth: rollout.depth[at(px)].to_vec(),
        state: targets.gather_state(state_t, state_dim, humans),
        future: targets.future,
        mask: targets.mask,
        keep: rollout.keep[j.clone()].to_vec(),
        actions: rollout.actions[j.clone()].to_vec(),
        rewards: rollout.rewards[j.clone()].to_vec(),
        active: rollout.active[j].to_vec(),
    }
}
