//! N environments × K robots stepped in parallel (rayon) into preallocated
//! buffers, with automatic reset.
//!
//! Each environment draws its episodes from its own seeded stream, renders
//! into its own slice of the buffers and shares only immutable scene
//! assets, so results do not depend on the number of threads.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::EnvError;
use crate::assets::AssetCache;
use crate::episode::Dataset;
use crate::metrics::EpisodeRecord;
use crate::render::RenderScratch;
use crate::sim::{Action, Env, StepResult};

#[derive(Debug)]
struct Slot {
    env: Env,
    rng: ChaCha8Rng,
    scratch: RenderScratch,
    finished: Vec<EpisodeRecord>,
    results: Vec<StepResult>,
}

/// Observation and step buffers, robot-major: row `e·K + k` is robot k of env e.
#[derive(Debug, Clone)]
pub struct Buffers {
    /// Normalised depth in [0, 1], `[N·K, res·res]`.
    pub depth: Vec<f32>,
    /// Goal as `[ρ, φ]`, `[N·K, 2]`.
    pub gps_compass: Vec<f32>,
    pub reward: Vec<f32>,
    /// The robot's episode ended on the last step.
    pub done: Vec<bool>,
    /// The robot is in a running episode (false for a robot that finished
    /// while others of its environment go on).
    pub active: Vec<bool>,
    /// The environment was reset on the last step (the row holds the new episode's first observation).
    pub reset: Vec<bool>,
}

/// The vectorized environment.
#[derive(Debug)]
pub struct VecEnv {
    assets: Arc<AssetCache>,
    cfg: Arc<crate::EnvConfig>,
    data: Arc<Dataset>,
    slots: Vec<Slot>,
    robots: usize,
    pub buffers: Buffers,
}

impl VecEnv {
    /// `num_envs` environments over the episodes of `data` (all with the
    /// same robot count), each seeded from `seed` and its index.
    pub fn new(assets: Arc<AssetCache>, data: Arc<Dataset>, num_envs: usize, seed: u64) -> Result<VecEnv, EnvError> {
        let first = data.episodes.first().ok_or_else(|| EnvError::config("episodes", "the dataset is empty"))?;
        let robots = first.robots.len();
        if let Some(e) = data.episodes.iter().find(|e| e.robots.len() != robots) {
            return Err(EnvError::config("episodes", format!("episode {} has {} robots, the first has {robots}", e.episode_id, e.robots.len())));
        }
        let cfg = Arc::new(assets.config().clone());
        cfg.validate()?;
        let res = cfg.depth.resolution;
        let mut slots = Vec::with_capacity(num_envs);
        for i in 0..num_envs {
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(0x9e37_79b9_7f4a_7c15u64.wrapping_mul(i as u64 + 1)));
            let ep = data.episodes[rng.random_range(0..data.episodes.len())].clone();
            let env = Env::new(cfg.clone(), assets.get(ep.scene), ep)?;
            slots.push(Slot { env, rng, scratch: RenderScratch::new(), finished: Vec::new(), results: vec![StepResult::default(); robots] });
        }
        let n = num_envs * robots;
        let buffers = Buffers {
            depth: vec![0.0; n * res * res],
            gps_compass: vec![0.0; n * 2],
            reward: vec![0.0; n],
            done: vec![false; n],
            active: vec![true; n],
            reset: vec![true; num_envs],
        };
        let mut v = VecEnv { assets, cfg, data, slots, robots, buffers };
        v.observe_all();
        Ok(v)
    }

    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }
    pub fn robots_per_env(&self) -> usize {
        self.robots
    }
    pub fn env(&self, i: usize) -> &Env {
        &self.slots[i].env
    }

    fn observe_all(&mut self) {
        let res = self.cfg.depth.resolution;
        let k = self.robots;
        let b = &mut self.buffers;
        self.slots
            .par_iter_mut()
            .zip(b.depth.par_chunks_mut(k * res * res))
            .zip(b.gps_compass.par_chunks_mut(k * 2))
            .for_each(|((s, depth), gps)| observe(s, depth, gps, res));
    }

    /// Steps every environment with `actions` (`[N·K]`, robot-major) and the
    /// optional extra reward per robot; environments whose episode ended are
    /// reset with a new episode of their own stream.
    pub fn step(&mut self, actions: &[Action], extra: Option<&[f32]>) -> Result<(), EnvError> {
        let (k, res) = (self.robots, self.cfg.depth.resolution);
        if actions.len() != self.slots.len() * k {
            return Err(EnvError::config("actions", format!("got {} actions for {} robots", actions.len(), self.slots.len() * k)));
        }
        let (data, assets, cfg) = (&self.data, &self.assets, &self.cfg);
        let b = &mut self.buffers;
        let errors: Vec<EnvError> = self
            .slots
            .par_iter_mut()
            .enumerate()
            .zip(b.depth.par_chunks_mut(k * res * res))
            .zip(b.gps_compass.par_chunks_mut(k * 2))
            .zip(b.reward.par_chunks_mut(k))
            .zip(b.done.par_chunks_mut(k))
            .zip(b.active.par_chunks_mut(k))
            .zip(b.reset.par_iter_mut())
            .filter_map(|((((((( e, s), depth), gps), reward), done), active), reset)| {
                let acts = &actions[e * k..(e + 1) * k];
                let ex = extra.map(|x| &x[e * k..(e + 1) * k]);
                s.env.step(acts, ex, &mut s.results);
                for j in 0..k {
                    reward[j] = s.results[j].reward;
                    done[j] = s.results[j].done;
                }
                *reset = false;
                if s.env.done() {
                    s.finished.push(s.env.record());
                    let ep = data.episodes[s.rng.random_range(0..data.episodes.len())].clone();
                    let r = if ep.scene == s.env.episode().scene {
                        s.env.reset(ep)
                    } else {
                        Env::new(cfg.clone(), assets.get(ep.scene), ep).map(|env| s.env = env)
                    };
                    if let Err(err) = r {
                        return Some(err);
                    }
                    *reset = true;
                }
                for (a, r) in active.iter_mut().zip(s.env.robots()) {
                    *a = r.active;
                }
                observe(s, depth, gps, res);
                None
            })
            .collect();
        errors.into_iter().next().map_or(Ok(()), Err)
    }

    /// Records of the episodes finished since the last call, in environment order.
    pub fn take_finished(&mut self) -> Vec<EpisodeRecord> {
        self.slots.iter_mut().flat_map(|s| std::mem::take(&mut s.finished)).collect()
    }
}

fn observe(s: &mut Slot, depth: &mut [f32], gps: &mut [f32], res: usize) {
    let inv = 1.0 / s.env.config().depth.max_depth;
    for j in 0..s.env.robots().len() {
        s.env.render_depth_scaled(j, &mut s.scratch, &mut depth[j * res * res..(j + 1) * res * res], inv);
        let g = s.env.gps_compass(j);
        gps[j * 2] = g[0];
        gps[j * 2 + 1] = g[1];
    }
}
