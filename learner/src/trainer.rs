//! `navthinker train` in one process: the NavThinker pipeline (encoder
//! pre-training, world model from replay, policy with lookahead and the
//! trajectory reward) and the baselines, with MCAP metrics, checkpoints and
//! exact resume.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, OptimizerRecord};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use navthinker_env::baselines::{Agent, Baseline};
use navthinker_env::episode::{DefaultSet, GenerateConfig};
use navthinker_env::{Action, AssetCache, Dataset, EnvConfig, EpisodeRecord, Summary, VecEnv};
use navthinker_model::grads::param_hash;
use navthinker_model::{NetworksConfig, PatchEncoder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::config::{Method, TrainConfig};
use crate::evaluate::run_episodes_at;
use crate::nets::{ActingNets, ActionChoice, ActorCritic, Context, EncoderPretrainer, Observation, goal_features};
use crate::ppo::PpoTrainer;
use crate::reducer::GradientReducer;
use crate::replay::{Replay, ReplayShape, ReplayStep};
use crate::rollout::RolloutStorage;
use crate::runfiles::{Checkpoint, MetricsWriter, newest_checkpoint, write_atomic, write_checkpoint};
use crate::world::{WorldTrainer, evaluate_world, freeze, pretrain_encoder};
use crate::LearnerError;

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct RunSpec {
    pub env: EnvConfig,
    pub episodes: GenerateConfig,
    pub train: TrainConfig,
    /// The resolved configuration as TOML (saved as `config.toml` and in every checkpoint).
    pub config_toml: String,
    pub run_dir: PathBuf,
    /// Continue from the newest readable checkpoint of `run_dir`.
    pub resume: bool,
}

/// What the progress display is told after each update.
#[derive(Debug, Clone, Copy, Default)]
pub struct Progress {
    pub update: u64,
    pub updates: u64,
    pub env_steps: u64,
    pub sps: f64,
    /// Success rate over the last 100 finished robot-episodes.
    pub recent_sr: f64,
    pub stage: &'static str,
}

/// How a run ended.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    pub updates: u64,
    pub env_steps: u64,
    pub interrupted: bool,
    pub last_checkpoint: Option<PathBuf>,
    /// The last held-out evaluation (if any ran).
    pub last_eval: Option<Summary>,
    pub warnings: Vec<String>,
}

/// FNV-1a of the config text.
pub fn config_hash(toml: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in toml.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// Load `default:NAME` (optionally with shorter episodes / fewer of them) or an episode file.
pub fn load_dataset(assets: &AssetCache, gcfg: &GenerateConfig, spec: &str, max_geodesic: f32, count: usize) -> Result<Dataset, LearnerError> {
    if let Some(name) = spec.strip_prefix("default:") {
        let mut set = DefaultSet::find(name)?;
        if count > 0 {
            set.count = count;
        }
        let mut g = gcfg.clone();
        if max_geodesic > 0.0 {
            g.max_geodesic = max_geodesic;
            g.min_geodesic = g.min_geodesic.min(max_geodesic * 0.5);
        }
        Ok(set.generate(assets, &g)?)
    } else {
        let mut d = Dataset::read(Path::new(spec))?;
        if count > 0 {
            d.episodes.truncate(count);
        }
        Ok(d)
    }
}

fn bytes_of(r: Result<Bytes, impl std::fmt::Display>, what: &str) -> Result<Vec<u8>, LearnerError> {
    r.map(|b| b.to_vec()).map_err(|e| LearnerError::config(what, format!("serializing the record: {e}")))
}

fn module_record(ck: &Checkpoint, name: &str, path: &Path) -> Result<ModuleRecord, LearnerError> {
    let b = ck.records.get(name).ok_or_else(|| LearnerError::file(path, format!("checkpoint has no `{name}`")))?;
    ModuleRecord::from_bytes(Bytes::from_bytes_vec(b.clone())).map_err(|e| LearnerError::file(path, format!("`{name}`: {e}")))
}

fn optim_record(ck: &Checkpoint, name: &str, path: &Path) -> Result<OptimizerRecord, LearnerError> {
    let b = ck.records.get(name).ok_or_else(|| LearnerError::file(path, format!("checkpoint has no `{name}`")))?;
    OptimizerRecord::from_bytes(Bytes::from_bytes_vec(b.clone())).map_err(|e| LearnerError::file(path, format!("`{name}`: {e}")))
}

fn meta<T: std::str::FromStr>(ck: &Checkpoint, key: &str, path: &Path) -> Result<T, LearnerError> {
    ck.resume.get(key).and_then(|v| v.parse().ok()).ok_or_else(|| LearnerError::file(path, format!("`resume` record: missing or bad `{key}`")))
}

/// The networks of a checkpoint, ready to act (for `navthinker eval --agent checkpoint:PATH`).
pub fn load_acting(ck: &Checkpoint, path: &Path, train: &TrainConfig, env: &EnvConfig) -> Result<(ActingNets, Method), LearnerError> {
    let method: Method = ck.resume.get("method").map(|m| m.parse()).transpose()?.unwrap_or(train.method);
    let net = train.model.networks(env.depth.resolution, env.humans.max_count, env.humans.future_steps)?;
    let device = train.backend()?.device().map_err(|e| LearnerError::config("train.backend", e.to_string()))?;
    let ac = ActorCritic::init(method, &net, &device).try_load_record(module_record(ck, "policy.bpk", path)?);
    let ac = ac.map_err(|e| LearnerError::file(path, format!("`policy.bpk` does not fit the configured networks: {e}")))?;
    let (encoder, world) = if method.uses_world_model() {
        let enc = net.encoder.init(&device).try_load_record(module_record(ck, "encoder.bpk", path)?);
        let wm = net.init_world_model(&device).try_load_record(module_record(ck, "world-model.bpk", path)?);
        let fit = |e| LearnerError::file(path, format!("world-model records do not fit the configured networks: {e}"));
        (Some(enc.map_err(fit)?), Some(wm.map_err(fit)?))
    } else {
        (None, None)
    };
    Ok((ActingNets { ac, encoder, world, history: net.transition.history, frame: net.transition.patches * net.transition.d_model, device }, method))
}

/// Robot-steps of warm-up data: depth frames and sequences for the replay.
struct Warmup {
    z_rows: usize,
    steps: Vec<WarmStep>,
}

struct WarmStep {
    depth: Vec<f32>,
    future: Vec<f32>,
    mask: Vec<f32>,
    keep: Vec<f32>,
    actions: Vec<i64>,
    rewards: Vec<f32>,
    active: Vec<bool>,
}

/// The warm-up behaviour over a VecEnv: random moves in odd environments,
/// A* with a random move at probability `noise` in even ones (STOP is never
/// drawn at random, so episodes end by success, contact or timeout).
fn collect_warmup(venv: &mut VecEnv, robot_steps: usize, noise: f32, rng: &mut ChaCha8Rng, humans: usize, horizon: usize) -> Result<Warmup, LearnerError> {
    let (envs, k) = (venv.num_envs(), venv.robots_per_env());
    let rows = envs * k;
    let mut agents: Vec<Box<dyn Agent>> = (0..envs).map(|_| Baseline::Astar.make()).collect();
    for (e, a) in agents.iter_mut().enumerate() {
        a.reset(venv.env(e));
    }
    let mut keep = vec![0.0f32; rows];
    let mut steps = Vec::new();
    let t_steps = robot_steps.div_ceil(rows.max(1));
    for _ in 0..t_steps {
        let mut actions = vec![Action::Stop; rows];
        for e in 0..envs {
            for j in 0..k {
                let env = venv.env(e);
                if !env.robots()[j].active {
                    continue;
                }
                // Odd environments move at random; even ones follow A* with a random move at probability `noise`.
                let p = if e % 2 == 1 { 1.0 } else { noise };
                actions[e * k + j] = if rng.random::<f32>() < p { Action::ALL[rng.random_range(1..4)] } else { agents[e].act(env, j) };
            }
        }
        let b = &venv.buffers;
        let step = WarmStep {
            depth: b.depth.clone(),
            future: future_after_now(&b.human_future, rows, humans, horizon),
            mask: b.human_mask.clone(),
            keep: keep.clone(),
            actions: actions.iter().map(|&a| a as i64).collect(),
            rewards: Vec::new(),
            active: b.active.clone(),
        };
        venv.step(&actions, None)?;
        let mut step = step;
        step.rewards = venv.buffers.reward.clone();
        steps.push(step);
        for e in 0..envs {
            let reset = venv.buffers.reset[e];
            for j in 0..k {
                keep[e * k + j] = if reset { 0.0 } else { 1.0 };
            }
            if reset {
                agents[e].reset(venv.env(e));
            }
        }
    }
    let _ = venv.take_finished();
    Ok(Warmup { z_rows: rows, steps })
}

/// `[rows, N, T+1, 2]` (now and T future positions) → `[rows, N, T, 2]` (the future only).
fn future_after_now(hf: &[f32], rows: usize, humans: usize, horizon: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * humans * horizon * 2);
    for rh in hf.chunks_exact((horizon + 1) * 2).take(rows * humans) {
        out.extend_from_slice(&rh[2..]);
    }
    out
}

/// Where a run's metrics messages go: the run's `metrics.mcap` in one
/// process, the coordinator in the cluster.
pub trait MetricsSink {
    fn json(&mut self, topic: &str, msg: &Value) -> Result<(), LearnerError>;
}

impl MetricsSink for MetricsWriter {
    fn json(&mut self, topic: &str, msg: &Value) -> Result<(), LearnerError> {
        MetricsWriter::json(self, topic, msg)
    }
}

/// Messages kept in memory (a worker's share of an update, sent to the coordinator).
#[derive(Debug, Default)]
pub struct BufferedSink {
    pub messages: Vec<(String, Value)>,
}

impl MetricsSink for BufferedSink {
    fn json(&mut self, topic: &str, msg: &Value) -> Result<(), LearnerError> {
        self.messages.push((topic.to_string(), msg.clone()));
        Ok(())
    }
}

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
pub struct Collected {
    /// Steps taken (rows × steps robot-steps).
    pub steps: usize,
    /// Robot-steps taken.
    pub robot_steps: u64,
    pub aborted: bool,
    pub preempted: bool,
    pub episodes: Vec<EpisodeRecord>,
    pub seconds: f64,
    t_env: f64,
    t_world: f64,
    t_policy: f64,
    social_sum: f64,
}

/// The state of one learner: networks and optimizers, counters, the RNG,
/// this process's environments, replay and recurrent state. The single
/// process trainer ([`train`]) and the cluster's workers drive it.
pub struct Learner {
    spec: RunSpec,
    net: NetworksConfig,
    method: Method,
    device: Device,
    inner: Device,
    ppo: PpoTrainer,
    world: Option<WorldTrainer>,
    encoder: Option<PatchEncoder>,
    /// Updates finished.
    pub update: u64,
    /// Robot-steps learned from, over all workers.
    pub env_steps: u64,
    rng: ChaCha8Rng,
    assets: Arc<AssetCache>,
    train_data: Arc<Dataset>,
    val_data: Arc<Dataset>,
    venv: VecEnv,
    salt: u64,
    rows: usize,
    k: usize,
    frame: usize,
    n_hold: usize,
    replay: Option<Replay>,
    holdout: Option<Replay>,
    st: RolloutStorage,
    hidden: Vec<f32>,
    prev: Vec<i64>,
    keep: Vec<f32>,
    ctx: Option<Context>,
    u: Vec<f32>,
    recent: VecDeque<bool>,
    t_run: Instant,
    steps_at_start: u64,
}

impl std::fmt::Debug for Learner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Learner").field("method", &self.method).field("update", &self.update).field("env_steps", &self.env_steps).finish_non_exhaustive()
    }
}

/// The episodes of `spec`'s training and validation splits.
pub fn load_splits(spec: &RunSpec, assets: &AssetCache) -> Result<(Dataset, Dataset), LearnerError> {
    let tc = &spec.train;
    let train_data = load_dataset(assets, &spec.episodes, &tc.episodes.train, tc.episodes.max_geodesic, tc.episodes.train_count)?;
    let mut val_data = load_dataset(assets, &spec.episodes, &tc.episodes.val, tc.episodes.max_geodesic, tc.episodes.val_count)?;
    if tc.eval.episodes > 0 {
        val_data.episodes.truncate(tc.eval.episodes);
    }
    if train_data.episodes.is_empty() {
        return Err(LearnerError::config("train.episodes.train", "no training episodes"));
    }
    Ok((train_data, val_data))
}

impl Learner {
    /// Fresh networks from `train.seed` (the same on every rank), environments
    /// over `train_data` (this process's shard); `salt` (the rank) separates
    /// the episode streams and the sampling RNG of ranks.
    pub fn new(spec: &RunSpec, assets: Arc<AssetCache>, train_data: Arc<Dataset>, val_data: Arc<Dataset>, salt: u64) -> Result<Learner, LearnerError> {
        let tc = &spec.train;
        tc.validate()?;
        spec.env.validate()?;
        if train_data.episodes.is_empty() {
            return Err(LearnerError::config("train.episodes.train", "no training episodes in this shard"));
        }
        let method = tc.method;
        let device = tc.backend()?.train_device().map_err(|e| LearnerError::config("train.backend", e.to_string()))?;
        let inner = device.clone().inner();
        let net = tc.model.networks(spec.env.depth.resolution, spec.env.humans.max_count, spec.env.humans.future_steps)?;
        let (humans, horizon, side) = (spec.env.humans.max_count, spec.env.humans.future_steps, spec.env.depth.resolution);
        device.seed(tc.seed);
        inner.seed(tc.seed);
        let mut rng = ChaCha8Rng::seed_from_u64(tc.seed);
        rng.set_stream(salt);
        let ppo = PpoTrainer::new(ActorCritic::init(method, &net, &device), &tc.ppo, tc.falcon.aux_coef, &device);
        let world = method.uses_world_model().then(|| WorldTrainer::new(net.init_world_model(&device), &net, &tc.world_model, &device));
        let venv = VecEnv::new(assets.clone(), train_data.clone(), tc.num_envs, env_seed(tc.seed, 0, salt))?;
        let (envs, k) = (venv.num_envs(), venv.robots_per_env());
        let rows = envs * k;
        let frame = net.transition.patches * net.transition.d_model;
        let n_hold = if world.is_some() && rows >= 2 { ((tc.world_model.holdout_fraction * rows as f32).round() as usize).clamp(0, rows - 1) } else { 0 };
        let shape = |r: usize| ReplayShape { rows: r, history: net.transition.history, frame, pixels: side * side, humans, horizon };
        let replay = world.as_ref().map(|_| Replay::new(shape(rows - n_hold), tc.world_model.replay_capacity));
        let holdout = (n_hold > 0).then(|| Replay::new(shape(n_hold), (tc.world_model.replay_capacity / 8).max(64)));
        let look_dim = if method.uses_world_model() { net.policy.num_actions * net.transition.d_model } else { 0 };
        let hs = net.policy.hidden;
        let st = RolloutStorage::new(tc.ppo.num_steps, rows, side, look_dim, humans, horizon, hs);
        let ctx = world.as_ref().map(|_| Context::new(rows, net.transition.history, frame));
        Ok(Learner {
            spec: spec.clone(),
            net,
            method,
            device,
            inner,
            ppo,
            world,
            encoder: None,
            update: 0,
            env_steps: 0,
            rng,
            assets,
            train_data,
            val_data,
            venv,
            salt,
            rows,
            k,
            frame,
            n_hold,
            replay,
            holdout,
            st,
            hidden: vec![0.0; rows * hs],
            prev: vec![Action::COUNT as i64; rows],
            keep: vec![0.0; rows],
            ctx,
            u: vec![0.0; rows],
            recent: VecDeque::new(),
            t_run: Instant::now(),
            steps_at_start: 0,
        })
    }

    pub fn method(&self) -> Method {
        self.method
    }

    /// Whether the warm-up (encoder pre-training, first world-model updates) is still to run.
    pub fn needs_warmup(&self) -> bool {
        self.world.is_some() && self.encoder.is_none()
    }

    /// Success rate over the last 100 finished robot-episodes of this process.
    pub fn recent_sr(&self) -> f64 {
        mean_bool(&self.recent)
    }

    /// FNV-1a over the trainable state (policy, world model, encoder), bit by bit.
    pub fn param_hash(&self) -> u64 {
        let mut h = param_hash(self.ppo.model());
        if let Some(w) = &self.world {
            h = h.rotate_left(17) ^ param_hash(w.model());
        }
        if let Some(e) = &self.encoder {
            h = h.rotate_left(17) ^ param_hash(e);
        }
        h
    }

    /// Start new environments over `train_data` (a new shard or a restored
    /// state), with fresh recurrent state. The replay is kept.
    pub fn reset_envs(&mut self, train_data: Option<Arc<Dataset>>, salt: u64) -> Result<(), LearnerError> {
        if let Some(d) = train_data {
            if d.episodes.is_empty() {
                return Err(LearnerError::config("train.episodes.train", "no training episodes in this shard"));
            }
            self.train_data = d;
        }
        self.salt = salt;
        let venv = VecEnv::new(self.assets.clone(), self.train_data.clone(), self.spec.train.num_envs, env_seed(self.spec.train.seed, self.update, salt))?;
        if venv.num_envs() * venv.robots_per_env() != self.rows {
            return Err(LearnerError::config("train.episodes.train", "this shard has a different number of robots per episode"));
        }
        self.venv = venv;
        self.hidden.iter_mut().for_each(|x| *x = 0.0);
        self.prev.iter_mut().for_each(|x| *x = Action::COUNT as i64);
        self.keep.iter_mut().for_each(|x| *x = 0.0);
        self.ctx = self.world.as_ref().map(|_| Context::new(self.rows, self.net.transition.history, self.frame));
        Ok(())
    }

    /// Restore weights, optimizer states, counters and the RNG from a
    /// checkpoint; `salt` picks this rank's RNG stream (0 continues the
    /// checkpoint's own stream exactly). Environments restart (see [`Learner::reset_envs`]).
    pub fn restore(&mut self, ck: &Checkpoint, p: &Path, salt: u64) -> Result<(), LearnerError> {
        let tc = &self.spec.train;
        let net = &self.net;
        let update: u64 = meta(ck, "update", p)?;
        let env_steps: u64 = meta(ck, "env_steps", p)?;
        if let Some(m) = ck.resume.get("method")
            && m != self.method.name()
        {
            return Err(LearnerError::file(p, format!("checkpoint of method `{m}`, the run is `{}`", self.method.name())));
        }
        let ac = self.ppo.model().clone().try_load_record(module_record(ck, "policy.bpk", p)?).map_err(|e| LearnerError::file(p, format!("policy.bpk: {e}")))?;
        let optim = AdamConfig::new().with_epsilon(tc.ppo.eps).init().load_record(optim_record(ck, "policy-optim.bpk", p)?);
        self.ppo.restore(ac, optim);
        self.encoder = None;
        if let Some(w) = self.world.as_mut() {
            let wm = w.model().clone().try_load_record(module_record(ck, "world-model.bpk", p)?).map_err(|e| LearnerError::file(p, format!("world-model.bpk: {e}")))?;
            let optim = AdamConfig::new().with_epsilon(1e-8).init().load_record(optim_record(ck, "world-model-optim.bpk", p)?);
            w.restore(wm, optim, meta(ck, "wm_updates", p)?);
            if ck.records.contains_key("encoder.bpk") {
                let enc = net.encoder.init(&self.inner).try_load_record(module_record(ck, "encoder.bpk", p)?).map_err(|e| LearnerError::file(p, format!("encoder.bpk: {e}")))?;
                self.encoder = Some(enc);
            }
        }
        let seed: String = meta(ck, "rng_seed", p)?;
        let mut s = [0u8; 32];
        for (i, b) in s.iter_mut().enumerate() {
            *b = u8::from_str_radix(seed.get(i * 2..i * 2 + 2).unwrap_or("zz"), 16).map_err(|_| LearnerError::file(p, "`resume` record: bad `rng_seed`"))?;
        }
        let mut rng = ChaCha8Rng::from_seed(s);
        rng.set_stream(meta::<u64>(ck, "rng_stream", p)?.wrapping_add(salt));
        rng.set_word_pos(meta(ck, "rng_word_pos", p)?);
        self.rng = rng;
        self.update = update;
        self.env_steps = env_steps;
        self.steps_at_start = env_steps;
        self.t_run = Instant::now();
        self.reset_envs(None, salt)
    }

    /// The whole learner state as a checkpoint (what [`Learner::restore`] reads).
    pub fn snapshot(&self) -> Result<Checkpoint, LearnerError> {
        let mut records = BTreeMap::new();
        records.insert("policy.bpk".to_string(), bytes_of(self.ppo.model().clone().into_record().into_bytes(), "policy")?);
        records.insert("policy-optim.bpk".to_string(), bytes_of(self.ppo.optimizer().to_record().into_bytes(), "policy optimizer")?);
        if let Some(w) = &self.world {
            records.insert("world-model.bpk".to_string(), bytes_of(w.model().clone().into_record().into_bytes(), "world model")?);
            records.insert("world-model-optim.bpk".to_string(), bytes_of(w.optimizer().to_record().into_bytes(), "world-model optimizer")?);
        }
        if let Some(e) = &self.encoder {
            records.insert("encoder.bpk".to_string(), bytes_of(e.clone().into_record().into_bytes(), "encoder")?);
        }
        let rng = &self.rng;
        let seed: String = rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
        let resume = BTreeMap::from([
            ("update".to_string(), self.update.to_string()),
            ("env_steps".to_string(), self.env_steps.to_string()),
            ("wm_updates".to_string(), self.world.as_ref().map(|w| w.updates).unwrap_or(0).to_string()),
            ("method".to_string(), self.method.name().to_string()),
            ("rng_seed".to_string(), seed),
            ("rng_stream".to_string(), rng.get_stream().wrapping_sub(self.salt).to_string()),
            ("rng_word_pos".to_string(), rng.get_word_pos().to_string()),
            ("config".to_string(), self.spec.config_toml.clone()),
            ("config_hash".to_string(), config_hash(&self.spec.config_toml)),
            ("param_hash".to_string(), format!("{:016x}", self.param_hash())),
        ]);
        Ok(Checkpoint { resume, records })
    }

    /// Write `checkpoints/ckpt-<update>.mcap` (keeping the newest `train.checkpoint.keep`).
    pub fn save_checkpoint(&self) -> Result<PathBuf, LearnerError> {
        let ck_dir = self.spec.run_dir.join("checkpoints");
        write_checkpoint(&ck_dir, self.update, &self.snapshot()?, self.spec.train.checkpoint.keep)
    }

    /// Steps 1–2 of the pipeline: warm-up data (this process's share of
    /// `train.world_model.warmup_steps` / `train.encoder.frames`), encoder
    /// pre-training and the first world-model updates, all through `reducer`.
    /// `write_files`: save `encoder.bpk` in the run directory.
    pub fn warmup(&mut self, reducer: &mut dyn GradientReducer, sink: &mut dyn MetricsSink, write_files: bool, on_stage: &mut dyn FnMut(&'static str)) -> Result<(), LearnerError> {
        if !self.needs_warmup() {
            return Ok(());
        }
        let t0 = Instant::now();
        let tc = self.spec.train.clone();
        let net = self.net.clone();
        let (humans, horizon, side) = (self.spec.env.humans.max_count, self.spec.env.humans.future_steps, self.spec.env.depth.resolution);
        let ranks = reducer.world_size().max(1);
        // The pre-training networks start from the same weights on every rank, whatever
        // this process drew before (burn initializes parameters lazily, on first use).
        self.device.seed(tc.seed ^ 0x5eed_0fe4_c0de);
        self.inner.seed(tc.seed ^ 0x5eed_0fe4_c0de);
        on_stage("warm-up");
        let want = tc.world_model.warmup_steps.max(if tc.encoder.file.is_empty() { tc.encoder.frames } else { 0 });
        let warm = collect_warmup(&mut self.venv, want.div_ceil(ranks), tc.encoder.astar_noise, &mut self.rng, humans, horizon)?;
        let enc = if tc.encoder.file.is_empty() {
            on_stage("encoder");
            let frames: Vec<f32> = warm.steps.iter().flat_map(|s| s.depth.iter().copied()).take(tc.encoder.frames.div_ceil(ranks) * side * side).collect();
            let pre = EncoderPretrainer { encoder: net.encoder.init(&self.device), decoder: net.depth.init(&self.device) };
            // The warm-up is a fixed budget: each of the ranks takes its share of every batch.
            let mut ecfg = tc.encoder.clone();
            ecfg.batch = ecfg.batch.div_ceil(ranks).max(1);
            let (pre, loss) = pretrain_encoder(pre, &frames, side, net.encoder.num_patches(), &ecfg, &self.device, &mut self.rng, reducer, |_, _| {})?;
            tracing::info!("encoder pre-trained: depth L1 {loss:.4}");
            sink.json("/worldmodel/eval", &json!({"update": 0, "env_step": 0, "stage": "encoder_pretrain", "depth_l1": loss, "frames": frames.len() / (side * side)}))?;
            let enc = freeze(&pre.encoder);
            // The world model's depth decoder starts from the pre-training decoder.
            if let Some(w) = self.world.as_mut() {
                let mut wm = w.model().clone();
                wm.depth = pre.decoder;
                w.restore(wm, AdamConfig::new().with_epsilon(1e-8).init(), 0);
            }
            enc
        } else {
            let p = Path::new(&tc.encoder.file);
            let rec = ModuleRecord::load(p).map_err(|e| LearnerError::file(p, format!("encoder record: {e}")))?;
            net.encoder.init(&self.inner).try_load_record(rec).map_err(|e| LearnerError::file(p, format!("encoder record does not fit train.model: {e}")))?
        };
        if write_files {
            let dir = &self.spec.run_dir;
            enc.clone().save_file(dir.join("encoder.bpk")).map_err(|e| LearnerError::file(dir.join("encoder.bpk"), e.to_string()))?;
        }
        // Encode the warm-up sequences into the replay buffers.
        for s in &warm.steps {
            let z = crate::nets::to_vec(enc.forward(crate::nets::tensor(s.depth.clone(), [warm.z_rows, 1, side, side], &self.inner)));
            push_replay(self.replay.as_mut(), self.holdout.as_mut(), self.n_hold, &z, self.frame, s, side * side, humans * horizon * 2, humans);
        }
        self.encoder = Some(enc);
        if let (Some(w), Some(rp)) = (self.world.as_mut(), self.replay.as_ref()) {
            let batch = tc.world_model.batch.div_ceil(ranks).max(1);
            for i in 0..tc.world_model.warmup_updates {
                match rp.sample(batch, &mut self.rng) {
                    Some(b) => {
                        let s = w.step(&b, &rp.shape, reducer)?;
                        if i + 1 == tc.world_model.warmup_updates {
                            sink.json("/worldmodel/eval", &json!({"update": 0, "env_step": 0, "stage": "warmup_train", "latent": s.latent, "depth": s.depth, "trajectory": s.trajectory}))?;
                        }
                    }
                    None if reducer.world_size() > 1 => w.step_empty(reducer)?,
                    None => {}
                }
            }
        }
        tracing::info!("warm-up and encoder: {:.1} s", t0.elapsed().as_secs_f64());
        self.t_run = Instant::now();
        self.steps_at_start = self.env_steps;
        self.reset_envs(None, self.salt)
    }

    /// Inference copies of the current networks, for acting.
    pub fn acting_nets(&self) -> ActingNets {
        ActingNets {
            ac: self.ppo.inference(),
            encoder: self.encoder.clone(),
            world: self.world.as_ref().map(|w| w.inference()),
            history: self.net.transition.history,
            frame: self.frame,
            device: self.inner.clone(),
        }
    }

    /// One rollout of up to `train.ppo.num_steps` steps; `control(steps_done)`
    /// is asked before each step.
    pub fn collect(&mut self, control: &mut dyn FnMut(usize) -> Control) -> Result<Collected, LearnerError> {
        let t_update = Instant::now();
        let (rows, k) = (self.rows, self.k);
        let envs = rows / k.max(1);
        let (humans, horizon, side) = (self.spec.env.humans.max_count, self.spec.env.humans.future_steps, self.spec.env.depth.resolution);
        let hs = self.net.policy.hidden;
        let look_dim = self.st.lookahead_dim;
        let traj_cfg = self.method.uses_traj_reward().then_some(self.spec.train.traj_reward.clone());
        let nets = self.acting_nets();
        let mut out = Collected::default();
        let st = &mut self.st;
        st.clear();
        st.hidden[..rows * hs].copy_from_slice(&self.hidden);
        let at = |t: usize, per: usize| t * rows * per..(t + 1) * rows * per;
        while !st.is_full() {
            match control(st.len) {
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
            let t = st.len;
            let b = &self.venv.buffers;
            for x in self.u.iter_mut() {
                *x = self.rng.random::<f32>();
            }
            let obs = Observation { depth: &b.depth, gps: &b.gps_compass, prev_action: &self.prev, keep: &self.keep };
            let a = nets.act(&obs, &self.hidden, self.ctx.as_mut(), ActionChoice::Sample, traj_cfg.as_ref(), &self.u);
            out.t_world += a.world_seconds;
            out.t_policy += a.policy_seconds;
            // Store the observation side of step t.
            let px = side * side;
            st.depth[at(t, px)].copy_from_slice(&b.depth);
            st.goal[at(t, 3)].copy_from_slice(&goal_features(&b.gps_compass));
            st.prev_action[at(t, 1)].copy_from_slice(&self.prev);
            st.keep[at(t, 1)].copy_from_slice(&self.keep);
            if t > 0 {
                st.hidden[at(t, hs)].copy_from_slice(&self.hidden);
            }
            if look_dim > 0 {
                st.lookahead[at(t, look_dim)].copy_from_slice(&a.pooled);
            }
            let hfp = humans * (horizon + 1) * 2;
            st.human_future[at(t, hfp)].copy_from_slice(&b.human_future);
            st.human_mask[at(t, humans)].copy_from_slice(&b.human_mask);
            st.active[at(t, 1)].copy_from_slice(&b.active);
            st.actions[at(t, 1)].copy_from_slice(&a.actions);
            st.log_probs[at(t, 1)].copy_from_slice(&a.log_probs);
            st.values[at(t, 1)].copy_from_slice(&a.values);
            let actions: Vec<Action> = a
                .actions
                .iter()
                .zip(&b.active)
                .map(|(&x, &act)| if act { Action::from_index(x as usize).unwrap_or(Action::Stop) } else { Action::Stop })
                .collect();
            let extra: Vec<f32> = a.social.iter().zip(&b.active).map(|(&s, &act)| if act { s } else { 0.0 }).collect();
            out.social_sum += extra.iter().map(|&x| f64::from(x)).sum::<f64>();
            let te = Instant::now();
            self.venv.step(&actions, traj_cfg.as_ref().map(|_| extra.as_slice()))?;
            out.t_env += te.elapsed().as_secs_f64();
            let b = &self.venv.buffers;
            st.rewards[at(t, 1)].copy_from_slice(&b.reward);
            st.dones[at(t, 1)].copy_from_slice(&b.done);
            st.len += 1;
            if let Some(rp) = self.replay.as_mut() {
                let j = at(t, 1);
                let hf = &st.human_future[at(t, humans * (horizon + 1) * 2)];
                let step = WarmStep {
                    depth: st.depth[at(t, px)].to_vec(),
                    future: future_after_now(hf, rows, humans, horizon),
                    mask: st.human_mask[at(t, humans)].to_vec(),
                    keep: st.keep[j.clone()].to_vec(),
                    actions: st.actions[j.clone()].to_vec(),
                    rewards: st.rewards[j.clone()].to_vec(),
                    active: st.active[j].to_vec(),
                };
                push_replay(Some(rp), self.holdout.as_mut(), self.n_hold, &a.z, self.frame, &step, px, humans * horizon * 2, humans);
            }
            self.hidden.copy_from_slice(&a.hidden);
            self.prev.copy_from_slice(&a.actions);
            for e in 0..envs {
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
        out.steps = st.len;
        out.robot_steps = (st.len * rows) as u64;
        if !out.aborted && st.len > 0 {
            // Bootstrap values of the observation after the rollout.
            let b = &self.venv.buffers;
            let mut ctx_peek = self.ctx.clone();
            let obs = Observation { depth: &b.depth, gps: &b.gps_compass, prev_action: &self.prev, keep: &self.keep };
            let last = nets.act(&obs, &self.hidden, ctx_peek.as_mut(), ActionChoice::Greedy, None, &self.u);
            st.last_values.copy_from_slice(&last.values);
        }
        out.seconds = t_update.elapsed().as_secs_f64();
        Ok(out)
    }

    /// Learn from the rollout just collected: PPO, then the world-model
    /// updates, every gradient through `reducer`. `global_robot_steps` is the
    /// rollout's robot-steps summed over all ranks (added to `env_steps`).
    /// Returns the `/train/stats` message of this rank.
    pub fn learn(&mut self, c: &Collected, global_robot_steps: u64, reducer: &mut dyn GradientReducer) -> Result<Value, LearnerError> {
        let tc = self.spec.train.clone();
        let rows = self.rows;
        let tp = Instant::now();
        let lr = self.ppo.lr(self.update, tc.updates);
        let ps = self.ppo.update(&mut self.st, self.k, lr, reducer, &mut self.rng)?;
        let ppo_s = tp.elapsed().as_secs_f64();
        let tw = Instant::now();
        let mut wstats = None;
        if let (Some(w), Some(rp)) = (self.world.as_mut(), self.replay.as_ref()) {
            for _ in 0..tc.world_model.updates_per_ppo_update {
                match rp.sample(tc.world_model.batch, &mut self.rng) {
                    Some(bt) => wstats = Some(w.step(&bt, &rp.shape, reducer)?),
                    None if reducer.world_size() > 1 => w.step_empty(reducer)?,
                    None => {}
                }
            }
        }
        let wm_s = tw.elapsed().as_secs_f64();
        self.update += 1;
        self.env_steps += global_robot_steps;
        let sps = (self.env_steps - self.steps_at_start) as f64 / self.t_run.elapsed().as_secs_f64().max(1e-9);
        let st = &self.st;
        let n = (st.len * rows).max(1) as f64;
        let mut stats = json!({
            "update": self.update,
            "env_step": self.env_steps,
            "losses/policy": ps.policy,
            "losses/value": ps.value,
            "losses/entropy": ps.entropy,
            "losses/approx_kl": ps.approx_kl,
            "losses/clipfrac": ps.clipfrac,
            "losses/explained_variance": ps.explained_variance,
            "losses/grad_norm": ps.grad_norm,
            "charts/sps": sps,
            "charts/lr": lr,
            "charts/rollout_steps": st.len,
            "charts/recent_sr": mean_bool(&self.recent),
            "charts/episodes": c.episodes.len(),
            "charts/reward_mean": st.rewards[..st.len * rows].iter().map(|&x| f64::from(x)).sum::<f64>() / n,
            "charts/social_reward_mean": c.social_sum / n,
            "time/collect_s": c.seconds,
            "time/env_s": c.t_env,
            "time/world_model_acting_s": c.t_world,
            "time/policy_acting_s": c.t_policy,
            "time/ppo_update_s": ppo_s,
            "time/wm_update_s": wm_s,
        });
        if let (Value::Object(o), true) = (&mut stats, self.method.uses_falcon_heads()) {
            o.insert("losses/aux_count".into(), json!(ps.aux_count));
            o.insert("losses/aux_position".into(), json!(ps.aux_position));
            o.insert("losses/aux_future".into(), json!(ps.aux_future));
        }
        if let (Value::Object(o), Some(s)) = (&mut stats, wstats) {
            o.insert("worldmodel/latent".into(), json!(s.latent));
            o.insert("worldmodel/depth_l1".into(), json!(s.depth));
            o.insert("worldmodel/trajectory".into(), json!(s.trajectory));
            o.insert("worldmodel/presence".into(), json!(s.presence));
            o.insert("worldmodel/reward".into(), json!(s.reward));
            o.insert("worldmodel/grad_norm".into(), json!(s.grad_norm));
        }
        tracing::info!(
            "update {} done: {} env steps, {sps:.1} SPS, recent SR {:.2}, collect {:.2} s, PPO {ppo_s:.2} s, world model {wm_s:.2} s",
            self.update,
            self.env_steps,
            mean_bool(&self.recent),
            c.seconds
        );
        Ok(stats)
    }

    /// `/train/episodes` messages of a rollout.
    pub fn episode_messages(&self, c: &Collected, sink: &mut dyn MetricsSink) -> Result<(), LearnerError> {
        for rec in &c.episodes {
            let mut m = serde_json::to_value(rec).unwrap_or(Value::Null);
            if let Value::Object(o) = &mut m {
                o.insert("env_step".into(), json!(self.env_steps));
                o.insert("update".into(), json!(self.update));
            }
            sink.json("/train/episodes", &m)?;
        }
        Ok(())
    }

    /// Held-out world-model metrics and pictures, when due after this update.
    pub fn world_messages(&self, sink: &mut dyn MetricsSink) -> Result<(), LearnerError> {
        let tc = &self.spec.train;
        let (update, env_steps, side) = (self.update, self.env_steps, self.spec.env.depth.resolution);
        if let Some(w) = self.world.as_ref() {
            let every = tc.world_model.eval_every.max(1);
            if update % every == 0 || update == tc.updates {
                let src = self.holdout.as_ref().or(self.replay.as_ref());
                if let Some(rp) = src {
                    let picks = rp.all_targets(tc.world_model.eval_windows);
                    if !picks.is_empty() {
                        let wb = rp.windows(&picks);
                        let (ev, first) = evaluate_world(&w.inference(), &wb, &rp.shape, &self.net, &self.inner);
                        let mut m = serde_json::to_value(ev).unwrap_or(Value::Null);
                        if let Value::Object(o) = &mut m {
                            o.insert("update".into(), json!(update));
                            o.insert("env_step".into(), json!(env_steps));
                            o.insert("held_out".into(), json!(self.holdout.is_some()));
                        }
                        sink.json("/worldmodel/eval", &m)?;
                        if tc.log.image_every > 0 && update % tc.log.image_every == 0 {
                            let tag = json!({"update": update, "env_step": env_steps});
                            sink.json("/images/depth", &raw_image("robot", side, &wb.target_depth[..side * side], tag.clone()))?;
                            sink.json("/images/predicted_depth", &raw_image("robot", side, &first, tag))?;
                        }
                    }
                }
            }
        } else if tc.log.image_every > 0 && update % tc.log.image_every == 0 {
            let tag = json!({"update": update, "env_step": env_steps});
            sink.json("/images/depth", &raw_image("robot", side, &self.venv.buffers.depth[..side * side], tag))?;
        }
        Ok(())
    }

    /// Whether the held-out evaluation is due after this update.
    pub fn eval_due(&self) -> bool {
        let tc = &self.spec.train;
        !self.val_data.episodes.is_empty() && ((tc.eval.every > 0 && self.update.is_multiple_of(tc.eval.every)) || self.update == tc.updates)
    }

    /// Whether a checkpoint is due after this update.
    pub fn checkpoint_due(&self) -> bool {
        let tc = &self.spec.train;
        self.update.is_multiple_of(tc.checkpoint.every) || self.update == tc.updates
    }

    /// The validation episodes.
    pub fn val_data(&self) -> &Dataset {
        &self.val_data
    }

    /// Run the validation episodes at `indices` (all of them: `0..len`).
    pub fn evaluate_val(&self, indices: &[usize]) -> Result<Vec<(usize, EpisodeRecord)>, LearnerError> {
        let tc = &self.spec.train;
        let choice = if tc.eval.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
        run_episodes_at(&self.acting_nets(), &self.assets, &self.val_data, indices, tc.num_envs.max(8), choice, tc.seed, &|| {})
    }

    /// The `/eval/val` message of a set of records.
    pub fn eval_message(update: u64, env_steps: u64, recs: &[EpisodeRecord]) -> (Value, Summary) {
        let s = Summary::of(recs);
        (json!({"update": update, "env_step": env_steps, "sr": s.sr, "spl": s.spl, "psc": s.psc, "h_coll": s.h_coll, "t_sr": s.t_sr, "t_spl": s.t_spl, "episodes": s.episodes}), s)
    }
}

/// The VecEnv's episode streams restart from a seed that depends on where the run is and on the rank.
fn env_seed(seed: u64, update: u64, salt: u64) -> u64 {
    seed ^ update.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ salt.wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

/// The single-process trainer.
pub fn train(spec: &RunSpec, reducer: &mut dyn GradientReducer, stop: &AtomicBool, on_progress: &mut dyn FnMut(&Progress)) -> Result<RunOutcome, LearnerError> {
    let tc = &spec.train;
    tc.validate()?;
    spec.env.validate()?;
    let dir = &spec.run_dir;
    let ck_dir = dir.join("checkpoints");
    std::fs::create_dir_all(&ck_dir).map_err(|e| LearnerError::io(&ck_dir, e))?;
    let mut warnings = Vec::new();

    // Resume state first: it decides what the run directory's files become.
    let resumed = if spec.resume {
        match newest_checkpoint(&ck_dir)? {
            Some((p, ck, w)) => {
                warnings.extend(w);
                Some((p, ck))
            }
            None => return Err(LearnerError::file(&ck_dir, "no readable checkpoint to resume from")),
        }
    } else {
        if !crate::runfiles::list_checkpoints(&ck_dir)?.is_empty() {
            return Err(LearnerError::file(dir, "the run directory already has checkpoints: use --resume to continue it, or another --run-dir"));
        }
        None
    };
    write_atomic(&dir.join("config.toml"), spec.config_toml.as_bytes())?;
    let assets = Arc::new(AssetCache::new(spec.env.clone()));
    let (train_data, val_data) = load_splits(spec, &assets)?;
    let mut lr = Learner::new(spec, assets, Arc::new(train_data), Arc::new(val_data), 0)?;
    if let Some((p, ck)) = &resumed {
        lr.restore(ck, p, 0)?;
        tracing::info!("resuming {} at update {}, {} env steps", p.display(), lr.update, lr.env_steps);
    }
    let mut metrics = MetricsWriter::create(&dir.join("metrics.mcap"), resumed.as_ref().map(|_| lr.update))?;
    let updates = tc.updates;
    lr.warmup(reducer, &mut metrics, true, &mut |stage| on_progress(&Progress { updates, stage, ..Default::default() }))?;

    let mut last_ckpt = None;
    let mut last_eval = None;
    let mut interrupted = false;
    while lr.update < tc.updates {
        let c = lr.collect(&mut |_| if stop.load(Ordering::Relaxed) { Control::Abort } else { Control::Continue })?;
        if c.aborted {
            interrupted = true;
            break;
        }
        let stats = lr.learn(&c, c.robot_steps, reducer)?;
        lr.episode_messages(&c, &mut metrics)?;
        metrics.json("/train/stats", &stats)?;
        lr.world_messages(&mut metrics)?;
        let sps = stats["charts/sps"].as_f64().unwrap_or(0.0);
        let prog = |stage| Progress { update: lr.update, updates, env_steps: lr.env_steps, sps, recent_sr: lr.recent_sr(), stage };
        if lr.eval_due() {
            on_progress(&prog("eval"));
            let all: Vec<usize> = (0..lr.val_data().episodes.len()).collect();
            let recs: Vec<EpisodeRecord> = lr.evaluate_val(&all)?.into_iter().map(|(_, r)| r).collect();
            let (m, s) = Learner::eval_message(lr.update, lr.env_steps, &recs);
            metrics.json("/eval/val", &m)?;
            last_eval = Some(s);
        }
        if lr.checkpoint_due() {
            last_ckpt = Some(lr.save_checkpoint()?);
        }
        metrics.flush()?;
        on_progress(&prog("train"));
    }
    if interrupted && lr.update > 0 {
        last_ckpt = Some(lr.save_checkpoint()?);
    }
    metrics.finish()?;
    Ok(RunOutcome { updates: lr.update, env_steps: lr.env_steps, interrupted, last_checkpoint: last_ckpt, last_eval, warnings })
}

/// A depth frame in [0, 1] as a `foxglove.RawImage` JSON message (`32FC1`, row 0 = top).
pub fn raw_image(frame_id: &str, side: usize, depth: &[f32], extra: Value) -> Value {
    let t = crate::runfiles::now_ns();
    let bytes: Vec<u8> = depth.iter().flat_map(|x| x.to_le_bytes()).collect();
    let mut msg = json!({
        "timestamp": {"sec": t / 1_000_000_000, "nsec": t % 1_000_000_000},
        "frame_id": frame_id,
        "width": side, "height": side, "encoding": "32FC1", "step": side * 4,
        "data": crate::runfiles::base64(&bytes),
    });
    if let (Value::Object(m), Value::Object(x)) = (&mut msg, extra) {
        m.extend(x);
    }
    msg
}

fn mean_bool(v: &VecDeque<bool>) -> f64 {
    if v.is_empty() { 0.0 } else { v.iter().filter(|&&b| b).count() as f64 / v.len() as f64 }
}

#[allow(clippy::too_many_arguments)]
fn push_replay(replay: Option<&mut Replay>, holdout: Option<&mut Replay>, n_hold: usize, z: &[f32], frame: usize, s: &WarmStep, px: usize, fut: usize, humans: usize) {
    let cut = |v: &[f32], per: usize| (v[..n_hold * per].to_vec(), v[n_hold * per..].to_vec());
    let (z_h, z_t) = cut(z, frame);
    let (d_h, d_t) = cut(&s.depth, px);
    let (f_h, f_t) = cut(&s.future, fut);
    let (m_h, m_t) = cut(&s.mask, humans);
    let (k_h, k_t) = cut(&s.keep, 1);
    let (r_h, r_t) = cut(&s.rewards, 1);
    let (a_h, a_t) = (s.actions[..n_hold].to_vec(), s.actions[n_hold..].to_vec());
    let (v_h, v_t) = (s.active[..n_hold].to_vec(), s.active[n_hold..].to_vec());
    if let Some(rp) = replay {
        rp.push(&ReplayStep { z: &z_t, depth: &d_t, future: &f_t, mask: &m_t, keep: &k_t, actions: &a_t, rewards: &r_t, active: &v_t });
    }
    if let Some(h) = holdout {
        h.push(&ReplayStep { z: &z_h, depth: &d_h, future: &f_h, mask: &m_h, keep: &k_h, actions: &a_h, rewards: &r_h, active: &v_h });
    }
}

