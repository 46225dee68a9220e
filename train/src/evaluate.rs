//! Running a learned policy on an episode dataset: every episode once, to its
//! end, several at a time so the networks see a batch. On a multi-robot
//! episode every robot runs the same policy independently (its own hidden
//! state and world-model context, no communication).
//!
//! Action sampling draws from a stream seeded per episode, so an episode's
//! result does not depend on which other episodes share its batch.

use std::sync::Arc;

use navthinker_env::render::RenderScratch;
use navthinker_env::sim::StepResult;
use navthinker_env::{Action, AssetCache, Dataset, Env, EpisodeRecord};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use navthinker_learner::acting::Acted;
use navthinker_learner::{ActingNets, ActionChoice, Context, Observation};

use crate::TrainError;

struct Slot {
    env: Option<Env>,
    episode: usize,
    rng: ChaCha8Rng,
    scratch: RenderScratch,
    out: Vec<StepResult>,
}

/// Run every episode of `data` with `nets`; records in dataset order.
/// `batch` episodes run at once.
pub fn run_episodes(
    nets: &ActingNets,
    assets: &AssetCache,
    data: &Dataset,
    batch: usize,
    choice: ActionChoice,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<EpisodeRecord>, TrainError> {
    let all: Vec<usize> = (0..data.episodes.len()).collect();
    Ok(run_episodes_at(nets, assets, data, &all, batch, choice, seed, progress)?
        .into_iter()
        .map(|(_, r)| r)
        .collect())
}

/// Run the episodes of `data` at `indices` (each episode's sampling stream
/// is seeded by its index in `data`, so a share of a file gives the same
/// records as the whole file); `(index, record)` in the order of `indices`.
#[allow(clippy::too_many_arguments)]
pub fn run_episodes_at(
    nets: &ActingNets,
    assets: &AssetCache,
    data: &Dataset,
    indices: &[usize],
    batch: usize,
    choice: ActionChoice,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<(usize, EpisodeRecord)>, TrainError> {
    run_episodes_observed(nets, assets, data, indices, batch, choice, seed, progress, None)
}

/// One acting step of every row of [`run_episodes_observed`], with the
/// privileged state the policy never sees.
#[derive(Debug)]
pub struct ObservedStep<'a> {
    /// `[rows, S·S]` normalized depth at `t`.
    pub depth: &'a [f32],
    /// `[rows]`: 0 where `t` starts an episode.
    pub keep: &'a [f32],
    /// `[rows]`: the row's robot is in a running episode.
    pub live: &'a [bool],
    /// What the networks did at `t` (the encoded frame, the actions).
    pub acted: &'a Acted,
    /// The world-model context after `t` was pushed (world-model methods).
    pub context: Option<&'a Context>,
    /// `[rows, N, T + 1, 2]`, `[rows, N]`, `[rows, N]`: humans now and along
    /// their plans (robot frame), real-human mask, seen by the camera.
    pub future: &'a [f32],
    pub mask: &'a [f32],
    pub visible: &'a [f32],
    /// `[rows, N, HUMAN_STATE_DIM]`: the humans' state-goal rows at `t`, by
    /// simulator slot, when the trajectory head is conditioned (else empty).
    pub state: &'a [f32],
    /// `[rows, 3]`: robot pose `[x, y, yaw]`.
    pub pose: &'a [f32],
    /// `[rows]`: the reward of the action taken at `t` (0 for rows not live).
    pub rewards: &'a [f32],
}

/// Something that follows every episode of [`run_episodes_watched`] step
/// by step (a replay writer). `episode` is the episode's index in the
/// dataset.
pub trait PolicyWatch {
    /// Before the step at `t`: the environment, its robots' normalized depth
    /// `[k, S·S]` (what the policy saw), and `acted`, whose rows `rows` are
    /// this environment's robots (with the per-action summary and the
    /// trajectory head's predictions on lookahead methods).
    fn before_step(
        &mut self,
        episode: usize,
        env: &Env,
        depth: &[f32],
        acted: &Acted,
        rows: std::ops::Range<usize>,
    ) -> Result<(), TrainError>;
    /// The episode ended: the environment at its end and its record.
    fn finished(
        &mut self,
        episode: usize,
        env: &Env,
        record: &EpisodeRecord,
    ) -> Result<(), TrainError>;
}

/// [`run_episodes_at`] with a [`PolicyWatch`] following every episode;
/// `presence_threshold` is the trajectory head's presence cut for the
/// per-action summary. The records are those of [`run_episodes_at`].
#[allow(clippy::too_many_arguments)]
pub fn run_episodes_watched(
    nets: &ActingNets,
    assets: &AssetCache,
    data: &Dataset,
    indices: &[usize],
    batch: usize,
    choice: ActionChoice,
    seed: u64,
    progress: &(dyn Fn() + Sync),
    watch: &mut dyn PolicyWatch,
    presence_threshold: f32,
) -> Result<Vec<(usize, EpisodeRecord)>, TrainError> {
    run_core(
        nets,
        assets,
        data,
        indices,
        batch,
        choice,
        seed,
        progress,
        None,
        Some((watch, presence_threshold)),
    )
}

/// [`run_episodes_at`], calling `observer` after every step (with what
/// was observed and done at `t`, and the rewards the step gave).
#[allow(clippy::too_many_arguments)]
pub fn run_episodes_observed(
    nets: &ActingNets,
    assets: &AssetCache,
    data: &Dataset,
    indices: &[usize],
    batch: usize,
    choice: ActionChoice,
    seed: u64,
    progress: &(dyn Fn() + Sync),
    observer: Option<&mut dyn FnMut(&ObservedStep<'_>)>,
) -> Result<Vec<(usize, EpisodeRecord)>, TrainError> {
    run_core(nets, assets, data, indices, batch, choice, seed, progress, observer, None)
}

#[allow(clippy::too_many_arguments)]
fn run_core(
    nets: &ActingNets,
    assets: &AssetCache,
    data: &Dataset,
    indices: &[usize],
    batch: usize,
    choice: ActionChoice,
    seed: u64,
    progress: &(dyn Fn() + Sync),
    mut observer: Option<&mut dyn FnMut(&ObservedStep<'_>)>,
    mut watch: Option<(&mut dyn PolicyWatch, f32)>,
) -> Result<Vec<(usize, EpisodeRecord)>, TrainError> {
    let Some(k) = robots_per_episode(data, indices)? else { return Ok(Vec::new()) };
    let cfg = Arc::new(assets.config().clone());
    let b = batch.clamp(1, indices.len());
    let mut eps = Episodes {
        data,
        assets,
        cfg: cfg.clone(),
        indices,
        seed,
        next: 0,
        slots: Vec::with_capacity(b),
        records: vec![None; indices.len()],
    };
    for i in 0..b {
        eps.start_next(i, k)?;
    }
    let watching = observer.is_some();
    let conditioned = nets.trajectory_conditioned() && (watching || watch.is_some());
    let mut rows = Rows::new(&cfg, nets.ac.policy.state_size(), b, k, conditioned);
    let mut ctx = nets.encoder.as_ref().map(|_| Context::new(b * k, nets.history, nets.frame));
    let mut seen = if watching { Privileged::new(&cfg, b * k) } else { Privileged::default() };
    let inv = 1.0 / cfg.depth.max_depth;
    while eps.running() {
        rows.observe(&mut eps.slots, inv);
        let obs = rows.observation();
        let acted = match &watch {
            // The same actions, with the imagination's summary for the watch.
            Some((_, threshold)) => {
                nets.act_summarized(&obs, &rows.hidden, ctx.as_mut(), choice, &rows.u, *threshold)
            }
            None => nets.act(&obs, &rows.hidden, ctx.as_mut(), choice, None, &rows.u),
        };
        if let Some((w, _)) = watch.as_mut() {
            rows.show(&eps, *w, &acted)?;
        }
        if watching {
            seen.take(&eps.slots, &rows, inv);
        }
        rows.hidden.copy_from_slice(&acted.hidden);
        rows.keep.iter_mut().for_each(|x| *x = 1.0);
        let restarted = step_all(&mut eps, &mut rows, &acted, &mut seen, &mut watch, progress)?;
        if let Some(f) = observer.as_mut() {
            f(&ObservedStep {
                depth: &rows.depth,
                keep: &seen.keep,
                live: &seen.live,
                acted: &acted,
                context: ctx.as_ref(),
                future: &seen.future,
                mask: &seen.mask,
                visible: &seen.visible,
                state: &rows.hstate,
                pose: &seen.pose,
                rewards: &seen.rewards,
            });
        }
        for i in restarted {
            rows.restart(i);
        }
    }
    Ok(indices.iter().copied().zip(eps.records).filter_map(|(i, r)| r.map(|r| (i, r))).collect())
}

/// The robots per episode of `data` (every episode must have as many), or
/// `None` when there is nothing to run; an index outside the file is an error.
fn robots_per_episode(data: &Dataset, indices: &[usize]) -> Result<Option<usize>, TrainError> {
    if let Some(&bad) = indices.iter().find(|&&i| i >= data.episodes.len()) {
        return Err(TrainError::field(
            "episodes",
            format!("episode index {bad} outside a file of {} episodes", data.episodes.len()),
        ));
    }
    let Some(first) = data.episodes.first() else { return Ok(None) };
    if indices.is_empty() {
        return Ok(None);
    }
    let k = first.robots.len();
    if let Some(e) = data.episodes.iter().find(|e| e.robots.len() != k) {
        return Err(TrainError::field(
            "episodes",
            format!("episode {} has {} robots, the first has {k}", e.episode_id, e.robots.len()),
        ));
    }
    Ok(Some(k))
}

/// Step every running environment with its rows' actions; an episode that
/// ends is recorded and its slot takes the next one. Returns the slots
/// that restarted.
fn step_all(
    eps: &mut Episodes<'_>,
    rows: &mut Rows,
    acted: &Acted,
    seen: &mut Privileged,
    watch: &mut Option<(&mut dyn PolicyWatch, f32)>,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<usize>, TrainError> {
    let k = rows.k;
    let mut restarted = Vec::new();
    for i in 0..eps.slots.len() {
        let s = &mut eps.slots[i];
        let Some(env) = s.env.as_mut() else { continue };
        let acts: Vec<Action> = (0..k)
            .map(|j| {
                if env.robots()[j].active {
                    Action::from_index(acted.actions[i * k + j] as usize).unwrap_or(Action::Stop)
                } else {
                    Action::Stop
                }
            })
            .collect();
        env.step(&acts, None, &mut s.out);
        for j in 0..k {
            rows.prev[i * k + j] = acted.actions[i * k + j];
            if !seen.rewards.is_empty() {
                seen.rewards[i * k + j] = s.out[j].reward;
            }
        }
        if !env.done() {
            continue;
        }
        let record = env.record();
        if let Some((w, _)) = watch.as_mut() {
            w.finished(eps.indices[s.episode], env, &record)?;
        }
        eps.records[s.episode] = Some(record);
        progress();
        eps.start_next(i, k)?;
        restarted.push(i);
    }
    Ok(restarted)
}

/// The episodes being run: one slot per batch place, each with its
/// environment (`None` once the file is exhausted) and sampling stream.
struct Episodes<'a> {
    data: &'a Dataset,
    assets: &'a AssetCache,
    cfg: Arc<navthinker_env::EnvConfig>,
    indices: &'a [usize],
    seed: u64,
    /// The next position in `indices` to start.
    next: usize,
    slots: Vec<Slot>,
    records: Vec<Option<EpisodeRecord>>,
}

impl Episodes<'_> {
    /// Start the episode at `indices[next]` in slot `slot` (a new slot
    /// when `slot` is the next one), or empty it when none is left.
    fn start_next(&mut self, slot: usize, k: usize) -> Result<(), TrainError> {
        if self.next >= self.indices.len() {
            if let Some(s) = self.slots.get_mut(slot) {
                s.env = None;
            }
            return Ok(());
        }
        let i = self.next;
        let ep = self.data.episodes[self.indices[i]].clone();
        let env = Env::new(self.cfg.clone(), self.assets.get(&ep.scene)?, ep)?;
        let rng = episode_rng(self.seed, self.indices[i]);
        match self.slots.get_mut(slot) {
            Some(s) => (s.env, s.episode, s.rng) = (Some(env), i, rng),
            None => self.slots.push(Slot {
                env: Some(env),
                episode: i,
                rng,
                scratch: RenderScratch::new(),
                out: vec![StepResult::default(); k],
            }),
        }
        self.next += 1;
        Ok(())
    }

    fn running(&self) -> bool {
        self.slots.iter().any(|s| s.env.is_some())
    }
}

/// The policy's inputs and state, one row per robot of each slot.
struct Rows {
    /// Robots per episode.
    k: usize,
    px: usize,
    hs: usize,
    /// Humans per row in `hstate`.
    nh: usize,
    hidden: Vec<f32>,
    prev: Vec<i64>,
    keep: Vec<f32>,
    depth: Vec<f32>,
    gps: Vec<f32>,
    /// One uniform draw per row and step, from the row's episode stream.
    u: Vec<f32>,
    /// The conditioned trajectory head's input, where its predictions are
    /// looked at (else empty).
    hstate: Vec<f32>,
}

impl Rows {
    fn new(cfg: &navthinker_env::EnvConfig, hs: usize, b: usize, k: usize, state: bool) -> Rows {
        let (rows, px, nh) = (b * k, cfg.depth.resolution.pow(2), cfg.humans.max_count);
        let sdim = navthinker_env::HUMAN_STATE_DIM;
        Rows {
            k,
            px,
            hs,
            nh,
            hidden: vec![0.0; rows * hs],
            prev: vec![Action::COUNT as i64; rows],
            keep: vec![0.0; rows],
            depth: vec![0.0; rows * px],
            gps: vec![0.0; rows * 2],
            u: vec![0.0; rows],
            hstate: if state { vec![0.0; rows * nh * sdim] } else { Vec::new() },
        }
    }

    /// What every robot sees now (depth scaled by `inv`, its goal), its
    /// draw for this step and, where wanted, the humans' state rows.
    fn observe(&mut self, slots: &mut [Slot], inv: f32) {
        let (k, px) = (self.k, self.px);
        slots
            .par_iter_mut()
            .zip(self.depth.par_chunks_mut(k * px))
            .zip(self.gps.par_chunks_mut(k * 2))
            .for_each(|((s, d), g)| {
                if let Some(env) = s.env.as_mut() {
                    for j in 0..k {
                        env.render_depth_scaled(
                            j,
                            &mut s.scratch,
                            &mut d[j * px..(j + 1) * px],
                            inv,
                        );
                        g[j * 2..j * 2 + 2].copy_from_slice(&env.gps_compass(j));
                    }
                }
            });
        let w = self.nh * navthinker_env::HUMAN_STATE_DIM;
        for (i, s) in slots.iter_mut().enumerate() {
            for j in 0..k {
                let r = i * k + j;
                self.u[r] = s.rng.random::<f32>();
                if !self.hstate.is_empty() {
                    let row = &mut self.hstate[r * w..(r + 1) * w];
                    match s.env.as_ref() {
                        Some(env) => env.human_state(j, row),
                        None => row.fill(0.0),
                    }
                }
            }
        }
    }

    fn observation(&self) -> Observation<'_> {
        Observation {
            depth: &self.depth,
            gps: &self.gps,
            prev_action: &self.prev,
            keep: &self.keep,
            human_state: (!self.hstate.is_empty()).then_some(self.hstate.as_slice()),
        }
    }

    /// Show the watch every running episode before its step.
    fn show(
        &self,
        eps: &Episodes<'_>,
        w: &mut dyn PolicyWatch,
        acted: &Acted,
    ) -> Result<(), TrainError> {
        let (k, px) = (self.k, self.px);
        for (i, s) in eps.slots.iter().enumerate() {
            if let Some(env) = s.env.as_ref() {
                let depth = &self.depth[i * k * px..(i + 1) * k * px];
                w.before_step(eps.indices[s.episode], env, depth, acted, i * k..(i + 1) * k)?;
            }
        }
        Ok(())
    }

    /// Slot `i` starts a new episode: its rows forget the last one.
    fn restart(&mut self, i: usize) {
        let (k, hs) = (self.k, self.hs);
        for j in i * k..(i + 1) * k {
            self.keep[j] = 0.0;
            self.prev[j] = Action::COUNT as i64;
            self.hidden[j * hs..(j + 1) * hs].iter_mut().for_each(|x| *x = 0.0);
        }
    }
}

/// What an observer is shown of each step besides what the policy sees
/// (empty buffers when there is no observer).
#[derive(Default)]
struct Privileged {
    future: Vec<f32>,
    mask: Vec<f32>,
    visible: Vec<f32>,
    pose: Vec<f32>,
    live: Vec<bool>,
    /// The rows' `keep` at `t` (before the step resets it).
    keep: Vec<f32>,
    rewards: Vec<f32>,
}

impl Privileged {
    fn new(cfg: &navthinker_env::EnvConfig, rows: usize) -> Privileged {
        let nh = cfg.humans.max_count;
        Privileged {
            future: vec![0.0; rows * nh * (cfg.humans.future_steps + 1) * 2],
            mask: vec![0.0; rows * nh],
            visible: vec![0.0; rows * nh],
            pose: vec![0.0; rows * 3],
            live: vec![false; rows],
            keep: vec![0.0; rows],
            rewards: vec![0.0; rows],
        }
    }

    /// The humans now and along their plans, which of them the camera
    /// sees, each robot's pose, before the step.
    fn take(&mut self, slots: &[Slot], rows: &Rows, inv: f32) {
        let (k, px, nh) = (rows.k, rows.px, rows.nh);
        let fut = self.future.len() / self.live.len();
        for (i, s) in slots.iter().enumerate() {
            for j in 0..k {
                let row = i * k + j;
                let Some(env) = s.env.as_ref() else {
                    self.live[row] = false;
                    continue;
                };
                env.privileged(
                    j,
                    &mut self.future[row * fut..(row + 1) * fut],
                    &mut self.mask[row * nh..(row + 1) * nh],
                );
                env.visible_humans(
                    j,
                    &rows.depth[row * px..(row + 1) * px],
                    inv,
                    &mut self.visible[row * nh..(row + 1) * nh],
                );
                let r = &env.robots()[j];
                self.pose[row * 3..row * 3 + 3].copy_from_slice(&[
                    r.position.x,
                    r.position.y,
                    r.yaw,
                ]);
                self.live[row] = r.active;
            }
        }
        self.keep.copy_from_slice(&rows.keep);
        self.rewards.fill(0.0);
    }
}

/// The sampling stream of episode `episode` (its index in the set).
pub(crate) fn episode_rng(seed: u64, episode: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ (episode as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15))
}
