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
use navthinker_model::{NetworksConfig, PatchEncoder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::config::{Method, TrainConfig};
use crate::evaluate::run_episodes;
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

/// The single-process trainer.
pub fn train(spec: &RunSpec, reducer: &mut dyn GradientReducer, stop: &AtomicBool, on_progress: &mut dyn FnMut(&Progress)) -> Result<RunOutcome, LearnerError> {
    let tc = &spec.train;
    tc.validate()?;
    spec.env.validate()?;
    let method = tc.method;
    let backend = tc.backend()?;
    let device = backend.train_device().map_err(|e| LearnerError::config("train.backend", e.to_string()))?;
    let inner = device.clone().inner();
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

    let net = tc.model.networks(spec.env.depth.resolution, spec.env.humans.max_count, spec.env.humans.future_steps)?;
    let (humans, horizon) = (spec.env.humans.max_count, spec.env.humans.future_steps);
    let side = spec.env.depth.resolution;
    let assets = Arc::new(AssetCache::new(spec.env.clone()));
    let train_data = Arc::new(load_dataset(&assets, &spec.episodes, &tc.episodes.train, tc.episodes.max_geodesic, tc.episodes.train_count)?);
    let mut val_data = load_dataset(&assets, &spec.episodes, &tc.episodes.val, tc.episodes.max_geodesic, tc.episodes.val_count)?;
    if tc.eval.episodes > 0 {
        val_data.episodes.truncate(tc.eval.episodes);
    }
    if train_data.episodes.is_empty() {
        return Err(LearnerError::config("train.episodes.train", "no training episodes"));
    }

    device.seed(tc.seed);
    inner.seed(tc.seed);
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed);
    let mut ppo = PpoTrainer::new(ActorCritic::init(method, &net, &device), &tc.ppo, tc.falcon.aux_coef, &device);
    let mut world = method.uses_world_model().then(|| WorldTrainer::new(net.init_world_model(&device), &net, &tc.world_model, &device));
    let mut encoder: Option<PatchEncoder> = None;
    let (mut update, mut env_steps) = (0u64, 0u64);

    let metrics_path = dir.join("metrics.mcap");
    if let Some((p, ck)) = &resumed {
        update = meta(ck, "update", p)?;
        env_steps = meta(ck, "env_steps", p)?;
        let ac = ppo.model().clone().try_load_record(module_record(ck, "policy.bpk", p)?).map_err(|e| LearnerError::file(p, format!("policy.bpk: {e}")))?;
        let optim = AdamConfig::new().with_epsilon(tc.ppo.eps).init().load_record(optim_record(ck, "policy-optim.bpk", p)?);
        ppo.restore(ac, optim);
        if let Some(w) = world.as_mut() {
            let wm = w.model().clone().try_load_record(module_record(ck, "world-model.bpk", p)?).map_err(|e| LearnerError::file(p, format!("world-model.bpk: {e}")))?;
            let optim = AdamConfig::new().with_epsilon(1e-8).init().load_record(optim_record(ck, "world-model-optim.bpk", p)?);
            w.restore(wm, optim, meta(ck, "wm_updates", p)?);
            let enc = net.encoder.init(&inner).try_load_record(module_record(ck, "encoder.bpk", p)?).map_err(|e| LearnerError::file(p, format!("encoder.bpk: {e}")))?;
            encoder = Some(enc);
        }
        let seed: String = meta(ck, "rng_seed", p)?;
        let mut s = [0u8; 32];
        for (i, b) in s.iter_mut().enumerate() {
            *b = u8::from_str_radix(seed.get(i * 2..i * 2 + 2).unwrap_or("zz"), 16).map_err(|_| LearnerError::file(p, "`resume` record: bad `rng_seed`"))?;
        }
        rng = ChaCha8Rng::from_seed(s);
        rng.set_stream(meta(ck, "rng_stream", p)?);
        rng.set_word_pos(meta(ck, "rng_word_pos", p)?);
        tracing::info!("resuming {} at update {update}, {env_steps} env steps", p.display());
    }
    let mut metrics = MetricsWriter::create(&metrics_path, resumed.as_ref().map(|_| update))?;

    // The VecEnv's episode streams restart from a seed that depends on where the run is.
    let env_seed = tc.seed ^ update.wrapping_mul(0x2545_f491_4f6c_dd1d);
    let mut venv = VecEnv::new(assets.clone(), train_data.clone(), tc.num_envs, env_seed)?;
    let (envs, k) = (venv.num_envs(), venv.robots_per_env());
    let rows = envs * k;
    let frame = net.transition.patches * net.transition.d_model;
    let n_hold = if world.is_some() && rows >= 2 { ((tc.world_model.holdout_fraction * rows as f32).round() as usize).clamp(0, rows - 1) } else { 0 };
    let shape = |r: usize| ReplayShape { rows: r, history: net.transition.history, frame, pixels: side * side, humans, horizon };
    let mut replay = world.as_ref().map(|_| Replay::new(shape(rows - n_hold), tc.world_model.replay_capacity));
    let mut holdout = (n_hold > 0).then(|| Replay::new(shape(n_hold), (tc.world_model.replay_capacity / 8).max(64)));

    // Steps 1–2 of the pipeline: warm-up data, the encoder, the first world-model updates.
    if let (Some(w), None) = (world.as_mut(), &resumed) {
        let t0 = Instant::now();
        on_progress(&Progress { updates: tc.updates, stage: "warm-up", ..Default::default() });
        let want = tc.world_model.warmup_steps.max(if tc.encoder.file.is_empty() { tc.encoder.frames } else { 0 });
        let warm = collect_warmup(&mut venv, want, tc.encoder.astar_noise, &mut rng, humans, horizon)?;
        let enc = if tc.encoder.file.is_empty() {
            on_progress(&Progress { updates: tc.updates, stage: "encoder", ..Default::default() });
            let frames: Vec<f32> = warm.steps.iter().flat_map(|s| s.depth.iter().copied()).take(tc.encoder.frames * side * side).collect();
            let pre = EncoderPretrainer { encoder: net.encoder.init(&device), decoder: net.depth.init(&device) };
            let (pre, loss) = pretrain_encoder(pre, &frames, side, net.encoder.num_patches(), &tc.encoder, &device, &mut rng, |_, _| {})?;
            tracing::info!("encoder pre-trained: depth L1 {loss:.4}");
            metrics.json("/worldmodel/eval", &json!({"update": 0, "env_step": 0, "stage": "encoder_pretrain", "depth_l1": loss, "frames": frames.len() / (side * side)}))?;
            let enc = freeze(&pre.encoder);
            // The world model's depth decoder starts from the pre-training decoder.
            let mut wm = w.model().clone();
            wm.depth = pre.decoder;
            w.restore(wm, AdamConfig::new().with_epsilon(1e-8).init(), 0);
            enc
        } else {
            let p = Path::new(&tc.encoder.file);
            let rec = ModuleRecord::load(p).map_err(|e| LearnerError::file(p, format!("encoder record: {e}")))?;
            net.encoder.init(&inner).try_load_record(rec).map_err(|e| LearnerError::file(p, format!("encoder record does not fit train.model: {e}")))?
        };
        enc.clone().save_file(dir.join("encoder.bpk")).map_err(|e| LearnerError::file(dir.join("encoder.bpk"), e.to_string()))?;
        // Encode the warm-up sequences into the replay buffers.
        for s in &warm.steps {
            let z = crate::nets::to_vec(enc.forward(crate::nets::tensor(s.depth.clone(), [warm.z_rows, 1, side, side], &inner)));
            push_replay(replay.as_mut(), holdout.as_mut(), n_hold, &z, frame, s, side * side, humans * horizon * 2, humans);
        }
        encoder = Some(enc);
        if let Some(rp) = replay.as_ref() {
            for i in 0..tc.world_model.warmup_updates {
                if let Some(b) = rp.sample(tc.world_model.batch, &mut rng) {
                    let s = w.step(&b, &rp.shape, reducer)?;
                    if i + 1 == tc.world_model.warmup_updates {
                        metrics.json("/worldmodel/eval", &json!({"update": 0, "env_step": 0, "stage": "warmup_train", "latent": s.latent, "depth": s.depth, "trajectory": s.trajectory}))?;
                    }
                }
            }
        }
        tracing::info!("warm-up and encoder: {:.1} s", t0.elapsed().as_secs_f64());
        venv = VecEnv::new(assets.clone(), train_data.clone(), tc.num_envs, env_seed)?;
    }

    // Step 3: policy training.
    let look_dim = if method.uses_world_model() { net.policy.num_actions * net.transition.d_model } else { 0 };
    let hs = net.policy.hidden;
    let mut st = RolloutStorage::new(tc.ppo.num_steps, rows, side, look_dim, humans, horizon, hs);
    let mut hidden = vec![0.0f32; rows * hs];
    let mut prev = vec![Action::COUNT as i64; rows];
    let mut keep = vec![0.0f32; rows];
    let mut ctx = world.as_ref().map(|_| Context::new(rows, net.transition.history, frame));
    let mut recent: VecDeque<bool> = VecDeque::new();
    let mut last_ckpt = None;
    let mut last_eval = None;
    let mut interrupted = false;
    let t_run = Instant::now();
    let steps_at_start = env_steps;
    let traj_cfg = method.uses_traj_reward().then_some(&tc.traj_reward);
    let mut u = vec![0.0f32; rows];

    while update < tc.updates {
        let t_update = Instant::now();
        let nets = acting_nets(&ppo, world.as_ref(), encoder.as_ref(), &net, &inner);
        let (mut t_env, mut t_world, mut t_policy) = (0.0f64, 0.0f64, 0.0f64);
        let mut social_sum = 0.0f64;
        st.clear();
        st.hidden[..rows * hs].copy_from_slice(&hidden);
        let mut episodes: Vec<EpisodeRecord> = Vec::new();
        let at = |t: usize, per: usize| t * rows * per..(t + 1) * rows * per;
        while !st.is_full() {
            if stop.load(Ordering::Relaxed) {
                interrupted = true;
                break;
            }
            let t = st.len;
            let b = &venv.buffers;
            u.iter_mut().for_each(|x| *x = rng.random::<f32>());
            let obs = Observation { depth: &b.depth, gps: &b.gps_compass, prev_action: &prev, keep: &keep };
            let a = nets.act(&obs, &hidden, ctx.as_mut(), ActionChoice::Sample, traj_cfg, &u);
            t_world += a.world_seconds;
            t_policy += a.policy_seconds;
            // Store the observation side of step t.
            let px = side * side;
            st.depth[at(t, px)].copy_from_slice(&b.depth);
            st.goal[at(t, 3)].copy_from_slice(&goal_features(&b.gps_compass));
            st.prev_action[at(t, 1)].copy_from_slice(&prev);
            st.keep[at(t, 1)].copy_from_slice(&keep);
            if t > 0 {
                st.hidden[at(t, hs)].copy_from_slice(&hidden);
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
            social_sum += extra.iter().map(|&x| f64::from(x)).sum::<f64>();
            let te = Instant::now();
            venv.step(&actions, traj_cfg.map(|_| extra.as_slice()))?;
            t_env += te.elapsed().as_secs_f64();
            let b = &venv.buffers;
            st.rewards[at(t, 1)].copy_from_slice(&b.reward);
            st.dones[at(t, 1)].copy_from_slice(&b.done);
            st.len += 1;
            if let Some(rp) = replay.as_mut() {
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
                push_replay(Some(rp), holdout.as_mut(), n_hold, &a.z, frame, &step, px, humans * horizon * 2, humans);
            }
            hidden.copy_from_slice(&a.hidden);
            prev.copy_from_slice(&a.actions);
            for e in 0..envs {
                let reset = b.reset[e];
                for j in e * k..(e + 1) * k {
                    keep[j] = if reset { 0.0 } else { 1.0 };
                    if reset {
                        prev[j] = Action::COUNT as i64;
                    }
                }
            }
            env_steps += rows as u64;
            for rec in venv.take_finished() {
                for r in &rec.robots {
                    recent.push_back(r.success);
                    if recent.len() > 100 {
                        recent.pop_front();
                    }
                }
                episodes.push(rec);
            }
        }
        for rec in &episodes {
            let mut m = serde_json::to_value(rec).unwrap_or(Value::Null);
            if let Value::Object(o) = &mut m {
                o.insert("env_step".into(), json!(env_steps));
                o.insert("update".into(), json!(update + 1));
            }
            metrics.json("/train/episodes", &m)?;
        }
        if interrupted {
            break;
        }
        // Bootstrap values of the observation after the rollout.
        let b = &venv.buffers;
        let mut ctx_peek = ctx.clone();
        let obs = Observation { depth: &b.depth, gps: &b.gps_compass, prev_action: &prev, keep: &keep };
        let last = nets.act(&obs, &hidden, ctx_peek.as_mut(), ActionChoice::Greedy, None, &u);
        st.last_values.copy_from_slice(&last.values);
        let collect_s = t_update.elapsed().as_secs_f64();

        let tp = Instant::now();
        let lr = ppo.lr(update, tc.updates);
        let ps = ppo.update(&mut st, k, lr, reducer, &mut rng)?;
        let ppo_s = tp.elapsed().as_secs_f64();
        let tw = Instant::now();
        let mut wstats = None;
        if let (Some(w), Some(rp)) = (world.as_mut(), replay.as_ref()) {
            for _ in 0..tc.world_model.updates_per_ppo_update {
                if let Some(bt) = rp.sample(tc.world_model.batch, &mut rng) {
                    wstats = Some(w.step(&bt, &rp.shape, reducer)?);
                }
            }
        }
        let wm_s = tw.elapsed().as_secs_f64();
        update += 1;
        let sps = (env_steps - steps_at_start) as f64 / t_run.elapsed().as_secs_f64().max(1e-9);
        let mut stats = json!({
            "update": update,
            "env_step": env_steps,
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
            "charts/recent_sr": mean_bool(&recent),
            "charts/episodes": episodes.len(),
            "charts/reward_mean": st.rewards[..st.len * rows].iter().map(|&x| f64::from(x)).sum::<f64>() / (st.len * rows).max(1) as f64,
            "charts/social_reward_mean": social_sum / (st.len * rows).max(1) as f64,
            "time/collect_s": collect_s,
            "time/env_s": t_env,
            "time/world_model_acting_s": t_world,
            "time/policy_acting_s": t_policy,
            "time/ppo_update_s": ppo_s,
            "time/wm_update_s": wm_s,
        });
        if let (Value::Object(o), true) = (&mut stats, method.uses_falcon_heads()) {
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
        metrics.json("/train/stats", &stats)?;
        tracing::info!("update {update} done: {env_steps} env steps, {sps:.1} SPS, recent SR {:.2}, collect {collect_s:.2} s, PPO {ppo_s:.2} s, world model {wm_s:.2} s", mean_bool(&recent));

        // Held-out world-model metrics and pictures.
        if let Some(w) = world.as_ref() {
            let every = tc.world_model.eval_every.max(1);
            if update % every == 0 || update == tc.updates {
                let src = holdout.as_ref().or(replay.as_ref());
                if let Some(rp) = src {
                    let picks = rp.all_targets(tc.world_model.eval_windows);
                    if !picks.is_empty() {
                        let wb = rp.windows(&picks);
                        let (ev, first) = evaluate_world(&w.inference(), &wb, &rp.shape, &net, &inner);
                        let mut m = serde_json::to_value(ev).unwrap_or(Value::Null);
                        if let Value::Object(o) = &mut m {
                            o.insert("update".into(), json!(update));
                            o.insert("env_step".into(), json!(env_steps));
                            o.insert("held_out".into(), json!(holdout.is_some()));
                        }
                        metrics.json("/worldmodel/eval", &m)?;
                        if tc.log.image_every > 0 && update % tc.log.image_every == 0 {
                            let tag = json!({"update": update, "env_step": env_steps});
                            metrics.image("/images/depth", "robot", side, &wb.target_depth[..side * side], tag.clone())?;
                            metrics.image("/images/predicted_depth", "robot", side, &first, tag)?;
                        }
                    }
                }
            }
        } else if tc.log.image_every > 0 && update % tc.log.image_every == 0 {
            let tag = json!({"update": update, "env_step": env_steps});
            metrics.image("/images/depth", "robot", side, &venv.buffers.depth[..side * side], tag)?;
        }

        // Periodic evaluation on the held-out episodes.
        let do_eval = !val_data.episodes.is_empty() && ((tc.eval.every > 0 && update % tc.eval.every == 0) || update == tc.updates);
        if do_eval {
            on_progress(&Progress { update, updates: tc.updates, env_steps, sps, recent_sr: mean_bool(&recent), stage: "eval" });
            let en = acting_nets(&ppo, world.as_ref(), encoder.as_ref(), &net, &inner);
            let choice = if tc.eval.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
            let recs = run_episodes(&en, &assets, &val_data, tc.num_envs.max(8), choice, tc.seed, &|| {})?;
            let s = Summary::of(&recs);
            metrics.json("/eval/val", &json!({"update": update, "env_step": env_steps, "sr": s.sr, "spl": s.spl, "psc": s.psc, "h_coll": s.h_coll, "t_sr": s.t_sr, "t_spl": s.t_spl, "episodes": s.episodes}))?;
            last_eval = Some(s);
        }

        if update % tc.checkpoint.every == 0 || update == tc.updates {
            last_ckpt = Some(save(&ck_dir, spec, method, update, env_steps, &ppo, world.as_ref(), encoder.as_ref(), &rng, tc.checkpoint.keep)?);
        }
        metrics.flush()?;
        on_progress(&Progress { update, updates: tc.updates, env_steps, sps, recent_sr: mean_bool(&recent), stage: "train" });
    }
    if interrupted && update > 0 {
        last_ckpt = Some(save(&ck_dir, spec, method, update, env_steps, &ppo, world.as_ref(), encoder.as_ref(), &rng, tc.checkpoint.keep)?);
    }
    metrics.finish()?;
    Ok(RunOutcome { updates: update, env_steps, interrupted, last_checkpoint: last_ckpt, last_eval, warnings })
}

/// Inference copies of the current networks, for acting.
fn acting_nets(ppo: &PpoTrainer, world: Option<&WorldTrainer>, encoder: Option<&PatchEncoder>, net: &NetworksConfig, device: &Device) -> ActingNets {
    ActingNets {
        ac: ppo.inference(),
        encoder: encoder.cloned(),
        world: world.map(|w| w.inference()),
        history: net.transition.history,
        frame: net.transition.patches * net.transition.d_model,
        device: device.clone(),
    }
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

#[allow(clippy::too_many_arguments)]
fn save(
    ck_dir: &Path,
    spec: &RunSpec,
    method: Method,
    update: u64,
    env_steps: u64,
    ppo: &PpoTrainer,
    world: Option<&WorldTrainer>,
    encoder: Option<&PatchEncoder>,
    rng: &ChaCha8Rng,
    keep: usize,
) -> Result<PathBuf, LearnerError> {
    let mut records = BTreeMap::new();
    records.insert("policy.bpk".to_string(), bytes_of(ppo.model().clone().into_record().into_bytes(), "policy")?);
    records.insert("policy-optim.bpk".to_string(), bytes_of(ppo.optimizer().to_record().into_bytes(), "policy optimizer")?);
    if let Some(w) = world {
        records.insert("world-model.bpk".to_string(), bytes_of(w.model().clone().into_record().into_bytes(), "world model")?);
        records.insert("world-model-optim.bpk".to_string(), bytes_of(w.optimizer().to_record().into_bytes(), "world-model optimizer")?);
    }
    if let Some(e) = encoder {
        records.insert("encoder.bpk".to_string(), bytes_of(e.clone().into_record().into_bytes(), "encoder")?);
    }
    let seed: String = rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
    let resume = BTreeMap::from([
        ("update".to_string(), update.to_string()),
        ("env_steps".to_string(), env_steps.to_string()),
        ("wm_updates".to_string(), world.map(|w| w.updates).unwrap_or(0).to_string()),
        ("method".to_string(), method.name().to_string()),
        ("rng_seed".to_string(), seed),
        ("rng_stream".to_string(), rng.get_stream().to_string()),
        ("rng_word_pos".to_string(), rng.get_word_pos().to_string()),
        ("config".to_string(), spec.config_toml.clone()),
        ("config_hash".to_string(), config_hash(&spec.config_toml)),
    ]);
    write_checkpoint(ck_dir, update, &Checkpoint { resume, records }, keep)
}
