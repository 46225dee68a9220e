//! `navthinker bench train`: the training step of one rank, timed. After the
//! warm-up, `updates` updates run in this process (the one-rank collective,
//! no evaluation, no files) and each one's wall time and the `time/*`
//! breakdown of its `/train/stats` are kept; the figures are medians over
//! the updates.
//!
//! By default every training episode's scene caches (goal fields, human
//! route legs) are filled before the warm-up, as a long run's are after its
//! first visit to each episode: a few timed updates would otherwise measure
//! the first visits (a cold reset costs tens of milliseconds) rather than
//! training. `cold_caches` keeps the first visits in the figures.
//!
//! The bound: after the timed updates, the same networks run alone at the
//! same shapes — one rollout's acting steps on a fixed observation, the PPO
//! epochs on the last rollout's minibatches gathered before each clock
//! starts, the world-model steps on pre-sampled windows — and
//! `bound_sps` = robot-steps per update / (simulator seconds + those).
//! `sps / bound_sps` is the share of an update that is the simulator and
//! the networks; the rest is overhead between the pieces (host copies,
//! rollout and replay bookkeeping, window sampling, GAE, statistics).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use navthinker_collective::Local;
use navthinker_env::AssetCache;
use navthinker_runfiles::BufferedSink;

use crate::TrainError;
use crate::collector::Control;
use crate::config::AppConfig;
use crate::dataset::load_splits;
use crate::rank::Rank;

/// What `bench train` measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainBench {
    /// Robot-steps per second over the timed updates (all of their wall time).
    pub sps: f64,
    /// What the update would reach with no overhead between the pieces.
    pub bound_sps: f64,
    /// Seconds per update of each piece alone: `env` (the median simulator
    /// time of the timed updates), `acting`, `ppo_update`, `world_model_update`.
    pub bound: BTreeMap<String, f64>,
    /// FNV-1a of the trainable state after the timed updates (hex): the same
    /// configuration and seed give the same hash, so a change that must not
    /// alter results can be checked against it.
    pub param_hash: String,
    /// Compute backend.
    pub backend: String,
    /// Whether the scene caches were filled first (see the module docs), and how long that took.
    pub warm_caches: bool,
    pub cache_warm_s: f64,
    /// Timed updates (after the warm-up).
    pub updates: u64,
    pub method: String,
    /// Robot-steps collected per update.
    pub robot_steps_per_update: f64,
    /// Median seconds per update: `update` (wall), `collect` (the rollout),
    /// `env` (simulator steps), `policy_acting`, `world_model_acting`,
    /// `ppo_update`, `world_model_update`, and `other` (the wall time of the
    /// update outside collecting and learning: GAE, stats, messages).
    pub breakdown: BTreeMap<String, f64>,
    /// rayon threads of this process.
    pub threads: usize,
    /// Trainable floats: `actor_critic`, `world_model`, `encoder` (frozen
    /// after its pre-training: never all-reduced during updates).
    pub params: BTreeMap<String, usize>,
    /// Gradient all-reduces per update: PPO optimizer steps (epochs ×
    /// minibatches) of the actor-critic, world-model steps.
    pub allreduces_per_update: BTreeMap<String, usize>,
    /// Seconds the warm-up took (not in the figures above).
    pub warmup_s: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// Run the warm-up, then `updates` timed updates of `cfg`'s method, in this process.
pub fn bench_train(
    cfg: &AppConfig,
    updates: u64,
    warm_caches: bool,
) -> Result<TrainBench, TrainError> {
    if updates == 0 {
        return Err(TrainError::field("--updates", "must be >= 1"));
    }
    let mut cfg = cfg.clone();
    // Enough updates in the schedule for the learning-rate decay to stay where a run is.
    cfg.train.updates = cfg.train.updates.max(updates);
    cfg.validate()?;
    let (mut t, cache_warm_s) = bench_trainer(&cfg, warm_caches)?;
    let mut collective = Local::single();
    let tw = Instant::now();
    // Nothing asks it to stop: it runs to its end.
    if let navthinker_learner::Ran::Stopped(during) =
        t.warmup(&mut collective, &mut BufferedSink::default(), false, &mut |_| {}, &|| false)?
    {
        return Err(TrainError::field("bench train", format!("stopped during {during}")));
    }
    let warmup_s = tw.elapsed().as_secs_f64();
    let Timed { rows, steps, total } = timed_updates(&mut t, &mut collective, updates)?;
    let param_hash = format!("{:016x}", t.learner.param_hash());
    let (ac, wm, enc) = t.learner.param_counts();
    let bound = time_pieces(&mut t, &mut collective, &rows)?;
    let bound_s: f64 = bound.values().sum();
    let tc = &cfg.train;
    let envs = tc.num_envs;
    let ppo_steps = tc.ppo.epochs * tc.ppo.minibatches.min(envs).max(1);
    let wm_steps = if wm > 0 { tc.world_model.updates_per_ppo_update } else { 0 };
    Ok(TrainBench {
        params: [
            ("actor_critic".to_string(), ac),
            ("world_model".to_string(), wm),
            ("encoder".to_string(), enc),
        ]
        .into_iter()
        .collect(),
        allreduces_per_update: [
            ("actor_critic".to_string(), ppo_steps),
            ("world_model".to_string(), wm_steps),
        ]
        .into_iter()
        .collect(),
        sps: steps / total,
        bound_sps: steps / updates as f64 / bound_s.max(1e-9),
        bound,
        param_hash,
        backend: cfg.train.backend.clone(),
        warm_caches,
        cache_warm_s,
        updates,
        method: cfg.train.method.name().to_string(),
        robot_steps_per_update: steps / updates as f64,
        breakdown: rows.into_iter().map(|(k, v)| (k.to_string(), median(v))).collect(),
        threads: rayon::current_num_threads(),
        warmup_s,
    })
}

/// The one-rank trainer of the validated `cfg`, with the seconds spent
/// filling its scene caches first (`warm_caches`).
fn bench_trainer(cfg: &AppConfig, warm_caches: bool) -> Result<(Rank, f64), TrainError> {
    let assets = Arc::new(AssetCache::new(cfg.env.clone()));
    let (train_data, val) = load_splits(cfg, &assets)?;
    let tc0 = Instant::now();
    if warm_caches {
        assets.warm(&train_data)?;
    }
    let cache_warm_s = tc0.elapsed().as_secs_f64();
    let toml = cfg.to_toml()?;
    let dir = std::env::temp_dir();
    let t = Rank::new(
        Arc::new(cfg.clone()),
        toml.as_str().into(),
        &dir,
        assets,
        Arc::new(train_data),
        Arc::new(val),
        0,
    )?;
    Ok((t, cache_warm_s))
}

/// What the timed updates measured.
struct Timed {
    /// Each update's wall time and `time/*` pieces, by name.
    rows: BTreeMap<&'static str, Vec<f64>>,
    /// Robot-steps collected.
    steps: f64,
    /// Seconds they all took.
    total: f64,
}

/// Runs `updates` timed updates.
fn timed_updates(t: &mut Rank, collective: &mut Local, updates: u64) -> Result<Timed, TrainError> {
    let mut rows: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    let (mut steps, t0) = (0.0f64, Instant::now());
    for _ in 0..updates {
        let tu = Instant::now();
        let done = t
            .step(collective, &mut |_| Control::Continue, &mut |_| {})?
            .ok_or_else(|| TrainError::field("bench train", "the rollout was aborted"))?;
        let wall = tu.elapsed().as_secs_f64();
        let s = &done.stats;
        steps += done.collected.robot_steps as f64;
        for (k, v) in [
            ("update", wall),
            ("collect", s.collect_s),
            ("env", s.env_s),
            ("policy_acting", s.policy_acting_s),
            ("world_model_acting", s.world_model_acting_s),
            ("ppo_update", s.ppo_update_s),
            ("world_model_update", s.wm_update_s),
            ("other", (wall - s.collect_s - s.ppo_update_s - s.wm_update_s).max(0.0)),
        ] {
            rows.entry(k).or_default().push(v);
        }
    }
    let total = t0.elapsed().as_secs_f64().max(1e-9);
    Ok(Timed { rows, steps, total })
}

/// The bound's pieces, each alone: the median simulator time of the timed
/// `rows`, and the medians of three runs of acting and of learning.
fn time_pieces(
    t: &mut Rank,
    collective: &mut Local,
    rows: &BTreeMap<&'static str, Vec<f64>>,
) -> Result<BTreeMap<String, f64>, TrainError> {
    // The bound: each piece alone (this changes the weights; the run is over).
    let robots = t.collector.robots();
    let (mut acting, mut ppo, mut world) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..3 {
        acting.push(t.collector.time_acting(&t.learner));
        let (p, w) = t.learner.time_learn(&t.collector.storage, robots, collective)?;
        ppo.push(p);
        world.push(w);
    }
    let env_s = median(rows.get("env").cloned().unwrap_or_default());
    Ok([
        ("env", env_s),
        ("acting", median(acting)),
        ("ppo_update", median(ppo)),
        ("world_model_update", median(world)),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect())
}
