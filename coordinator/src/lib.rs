//! The NavThinker coordinator: membership (register, heartbeat, death after
//! a timeout), generations (every membership change re-issues ranks, world
//! size, ring order and scene shards), the DD-PPO rollout counter pushed to
//! the workers, the merge of the workers' reports into `metrics.mcap`, the
//! checkpoint registry, and evaluation jobs. The protocol is
//! `proto/navthinker/coordinator/v1/coordinator.proto`; gradients never pass
//! through here (the workers' ring is peer to peer).

use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use navthinker_env::{EpisodeRecord, Summary};
use navthinker_learner::runfiles::{MetricsWriter, newest_checkpoint};
use serde_json::{Value, json};
use tokio::sync::{Notify, mpsc};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

/// The generated protocol types, client and server.
#[allow(missing_debug_implementations, clippy::all)]
pub mod pb {
    tonic::include_proto!("navthinker.coordinator.v1");
}

use pb::coordinator_server::{Coordinator, CoordinatorServer};

/// Version of the protocol in the `.proto`; a worker of another version is refused.
pub const PROTOCOL_VERSION: u32 = 1;
/// Upper bound on any message, both directions.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Errors of the coordinator's own inputs and files.
#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Learner(#[from] navthinker_learner::LearnerError),
    #[error("gRPC server: {0}")]
    Serve(String),
}

/// What the job is.
#[derive(Debug, Clone)]
pub enum Job {
    /// Train for `updates` updates; `val_episodes` is the size of the periodic evaluation.
    Train { updates: u64, val_episodes: usize },
    /// Run every episode of a file once with a checkpoint's networks.
    Eval { task: pb::EvalTask, episodes: usize },
}

/// Everything a coordinator needs.
#[derive(Debug, Clone)]
pub struct CoordinatorSpec {
    pub config_toml: String,
    pub run_dir: PathBuf,
    pub job: Job,
    /// The first generation starts when this many workers are connected.
    pub expected_workers: usize,
    pub heartbeat_timeout: Duration,
    pub heartbeat_interval: Duration,
    /// Training scenes and their episode counts (dealt into shards).
    pub scenes: Vec<(String, usize)>,
    /// Required on every call when set.
    pub token: Option<String>,
    /// A resumed job: the checkpoint every worker loads first, and its update.
    pub resume: Option<(PathBuf, u64)>,
    /// Give up when no worker is connected for this long after the first generation.
    pub idle_timeout: Duration,
}

/// How a job ended.
#[derive(Debug, Clone, Default)]
pub struct Outcome {
    pub updates: u64,
    pub env_steps: u64,
    pub interrupted: bool,
    pub generations: u64,
    pub last_checkpoint: Option<String>,
    pub last_eval: Option<Summary>,
    /// Eval jobs: every episode's record, in file order.
    pub records: Vec<EpisodeRecord>,
    pub failed: Option<String>,
    /// Stopped by SIGUSR1 (a Slurm pre-emption warning): the job wants to be requeued.
    pub requeue: bool,
    /// Wall-clock seconds between consecutive merged updates, in order.
    pub update_seconds: Vec<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Waiting,
    Running,
    Stopping,
    Done,
}

type EventTx = mpsc::Sender<Result<pb::Event, Status>>;

#[derive(Debug)]
struct Worker {
    name: String,
    ring_addr: String,
    last_seen: Instant,
    state_update: i64,
    tx: Option<EventTx>,
    alive: bool,
}

struct State {
    workers: BTreeMap<u64, Worker>,
    next_id: u64,
    generation: u64,
    members: Vec<u64>,
    num_done: HashMap<(u64, u64), u32>,
    /// Reports of updates not merged yet.
    reports: BTreeMap<u64, Pending>,
    update: u64,
    env_steps: u64,
    steps_at_start: u64,
    t_start: Option<Instant>,
    metrics: Option<MetricsWriter>,
    checkpoints: Vec<String>,
    phase: Phase,
    resume: Option<String>,
    join_pending: bool,
    last_eval: Option<Summary>,
    eval_results: BTreeMap<u32, String>,
    interrupted: bool,
    requeue: bool,
    /// Stopping: rank 0's final report (and checkpoint) arrived.
    final_report: bool,
    last_merge: Option<Instant>,
    update_seconds: Vec<f64>,
    stop_deadline: Option<Instant>,
    idle_since: Option<Instant>,
    failed: Option<String>,
}

/// The reports of one update: merged once every member of its generation
/// has reported or died.
struct Pending {
    generation: u64,
    world: usize,
    expected: Vec<u64>,
    reports: BTreeMap<u32, pb::UpdateReport>,
}

struct Shared {
    spec: CoordinatorSpec,
    state: Mutex<State>,
    done: Notify,
}

fn lock(s: &Shared) -> std::sync::MutexGuard<'_, State> {
    s.state.lock().unwrap_or_else(|p| p.into_inner())
}

/// Deal `scenes` (name, episode count) into `n` shards: every scene in at
/// least one shard; with at least as many scenes as shards each scene is in
/// exactly one, heaviest first onto the lightest shard; with fewer scenes
/// than shards, shard `i` gets scene `i mod S`.
pub fn deal_scenes(scenes: &[(String, usize)], n: usize) -> Vec<Vec<String>> {
    let mut out = vec![Vec::new(); n];
    if n == 0 || scenes.is_empty() {
        return out;
    }
    if scenes.len() < n {
        for (i, o) in out.iter_mut().enumerate() {
            o.push(scenes[i % scenes.len()].0.clone());
        }
        return out;
    }
    let mut order: Vec<&(String, usize)> = scenes.iter().collect();
    order.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut load = vec![0usize; n];
    for (name, count) in order {
        let i = (0..n).min_by_key(|&i| (load[i], out[i].len(), i)).unwrap_or(0);
        load[i] += count.max(&1);
        out[i].push(name.clone());
    }
    for o in &mut out {
        o.sort();
    }
    out
}

impl Shared {
    fn send(&self, st: &mut State, id: u64, ev: pb::event::Kind) {
        if let Some(w) = st.workers.get_mut(&id)
            && let Some(tx) = &w.tx
            && tx.try_send(Ok(pb::Event { kind: Some(ev) })).is_err()
        {
            tracing::warn!("worker {id} ({}) does not take events: dropping it", w.name);
            w.tx = None;
            w.alive = false;
        }
    }

    fn log(&self, st: &mut State, topic: &str, msg: &Value) {
        if let Some(m) = st.metrics.as_mut()
            && let Err(e) = m.json(topic, msg)
        {
            tracing::error!("metrics: {e}");
        }
    }

    /// Start a new generation over the connected workers (or wait for them).
    fn regenerate(&self, st: &mut State, why: &str) {
        if matches!(st.phase, Phase::Done | Phase::Stopping) {
            return;
        }
        st.join_pending = false;
        let mut alive: Vec<(i64, u64)> = st.workers.iter().filter(|(_, w)| w.alive && w.tx.is_some()).map(|(&id, w)| (w.state_update, id)).collect();
        let first = st.generation == 0;
        if alive.is_empty() || (first && alive.len() < self.spec.expected_workers) {
            if !first && !st.members.is_empty() {
                tracing::warn!("no workers left ({why}); waiting for workers to join");
                st.members.clear();
                st.idle_since = Some(Instant::now());
            }
            st.phase = Phase::Waiting;
            return;
        }
        st.idle_since = None;
        // Rank 0 is the member with the newest state (ties: the oldest member).
        alive.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        let members: Vec<u64> = alive.iter().map(|&(_, id)| id).collect();
        let world = members.len();
        st.generation += 1;
        st.members = members.clone();
        st.phase = Phase::Running;
        if st.t_start.is_none() {
            st.t_start = Some(Instant::now());
        }
        // A resumed job: every member loads the checkpoint (until an update is done).
        // Otherwise the members agree among themselves on the newest state (see the worker).
        let resume = st.resume.clone();
        let peers: Vec<String> = members.iter().map(|id| st.workers[id].ring_addr.clone()).collect();
        let shards = deal_scenes(&self.spec.scenes, world);
        let eval_shares: Vec<Option<pb::EvalTask>> = match &self.spec.job {
            Job::Train { .. } => vec![None; world],
            Job::Eval { task, episodes } => {
                let todo: Vec<u32> = (0..*episodes as u32).filter(|i| !st.eval_results.contains_key(i)).collect();
                (0..world)
                    .map(|r| {
                        let mut t = task.clone();
                        t.indices = todo.iter().copied().skip(r).step_by(world).collect();
                        Some(t)
                    })
                    .collect()
            }
        };
        let gen_msg = json!({
            "generation": st.generation,
            "update": st.update,
            "world": world,
            "why": why,
            "resume_checkpoint": resume,
            "members": members.iter().enumerate().map(|(r, id)| json!({"rank": r, "worker_id": id, "name": st.workers[id].name, "ring": st.workers[id].ring_addr, "scenes": shards[r].len(), "state_update": st.workers[id].state_update})).collect::<Vec<_>>(),
        });
        tracing::info!("generation {} ({why}): {world} workers, update {}", st.generation, st.update);
        self.log(st, "/cluster/generations", &gen_msg);
        for (rank, &id) in members.iter().enumerate() {
            let a = pb::Assignment {
                generation: st.generation,
                rank: rank as u32,
                world: world as u32,
                peers: peers.clone(),
                scenes: shards[rank].clone(),
                resume_checkpoint: resume.clone().unwrap_or_default(),
                eval: eval_shares[rank].clone(),
            };
            self.send(st, id, pb::event::Kind::Assignment(a));
        }
    }

    /// Merge every pending update whose members have all reported or died, oldest first.
    fn complete_pending(&self, st: &mut State) {
        loop {
            if st.phase == Phase::Stopping && st.final_report && st.reports.is_empty() {
                // Everything the members finished before the stop is merged.
                st.phase = Phase::Done;
                self.done.notify_one();
                return;
            }
            let ready = st.reports.iter().find(|(_, p)| p.expected.iter().all(|id| p.reports.values().any(|r| r.worker_id == *id) || !st.workers.get(id).is_some_and(|w| w.alive))).map(|(&u, _)| u);
            let Some(u) = ready else { return };
            let Some(p) = st.reports.remove(&u) else { return };
            if u > st.update && !p.reports.is_empty() {
                self.merge(st, u, p.world, p.reports);
            }
        }
    }

    fn merge(&self, st: &mut State, update: u64, world: usize, reps: BTreeMap<u32, pb::UpdateReport>) {
        let partial = reps.len() < world;
        let Job::Train { updates, val_episodes } = self.spec.job else { return };
        let parsed: Vec<(u32, Value)> = reps.iter().filter_map(|(&r, p)| serde_json::from_str::<Value>(&p.stats_json).ok().map(|v| (r, v))).collect();
        let Some((_, base)) = parsed.first().cloned() else { return };
        let mut stats = base.clone();
        if let Value::Object(o) = &mut stats {
            for (k, v) in o.iter_mut() {
                if k == "update" || k == "env_step" || !v.is_number() {
                    continue;
                }
                let xs: Vec<f64> = parsed.iter().filter_map(|(_, p)| p.get(k).and_then(Value::as_f64)).collect();
                if !xs.is_empty() {
                    *v = json!(xs.iter().sum::<f64>() / xs.len() as f64);
                }
            }
            let env_steps = reps.values().map(|r| r.env_steps).max().unwrap_or(0);
            st.env_steps = env_steps;
            // SPS counts from the first update this coordinator merged (warm-up excluded).
            let elapsed = st.t_start.map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0).max(1e-9);
            let hashes: Vec<String> = reps.values().map(|r| format!("{:016x}", r.param_hash)).collect();
            let identical = hashes.windows(2).all(|w| w[0] == w[1]);
            let preempted: f64 = parsed.iter().filter_map(|(_, p)| p.get("charts/preempted").and_then(Value::as_f64)).sum();
            let steps: Vec<f64> = parsed.iter().filter_map(|(_, p)| p.get("charts/rollout_steps").and_then(Value::as_f64)).collect();
            o.insert("env_step".into(), json!(env_steps));
            o.insert("charts/sps".into(), if st.update_seconds.is_empty() && st.last_merge.is_none() { Value::Null } else { json!((env_steps - st.steps_at_start) as f64 / elapsed) });
            o.insert("charts/preempted".into(), json!(preempted));
            o.insert("charts/rollout_steps_min".into(), json!(steps.iter().copied().fold(f64::INFINITY, f64::min)));
            o.insert("charts/rollout_steps_max".into(), json!(steps.iter().copied().fold(0.0, f64::max)));
            let now = Instant::now();
            if let Some(t) = st.last_merge {
                let dt = now.duration_since(t).as_secs_f64();
                st.update_seconds.push(dt);
                o.insert("time/update_wall_s".into(), json!(dt));
            }
            if st.last_merge.is_none() {
                st.t_start = Some(now);
                st.steps_at_start = env_steps;
            }
            st.last_merge = Some(now);
            o.insert("cluster/generation".into(), json!(st.generation));
            o.insert("cluster/world".into(), json!(world));
            o.insert("cluster/reports".into(), json!(reps.len()));
            o.insert("cluster/param_hashes".into(), json!(hashes));
            o.insert("cluster/params_identical".into(), json!(identical));
            if !identical {
                tracing::error!("update {update}: parameter hashes differ across ranks: {hashes:?}");
            }
        }
        for r in reps.values() {
            for m in &r.messages {
                match serde_json::from_str::<Value>(&m.json) {
                    Ok(v) => self.log(st, &m.topic, &v),
                    Err(e) => tracing::warn!("worker {} sent a bad {} message: {e}", r.worker_id, m.topic),
                }
            }
        }
        self.log(st, "/train/stats", &stats);
        let evals: Vec<&pb::EpisodeResult> = reps.values().flat_map(|r| &r.eval).collect();
        if !evals.is_empty() {
            let mut recs: Vec<(u32, EpisodeRecord)> = Vec::new();
            for e in &evals {
                match serde_json::from_str(&e.json) {
                    Ok(r) => recs.push((e.index, r)),
                    Err(err) => tracing::error!("update {update}: evaluation record of episode {} does not parse: {err}", e.index),
                }
            }
            recs.sort_by_key(|(i, _)| *i);
            recs.dedup_by_key(|(i, _)| *i);
            if recs.len() == val_episodes {
                let recs: Vec<EpisodeRecord> = recs.into_iter().map(|(_, r)| r).collect();
                let s = Summary::of(&recs);
                let m = json!({"update": update, "env_step": st.env_steps, "sr": s.sr, "spl": s.spl, "psc": s.psc, "h_coll": s.h_coll, "t_sr": s.t_sr, "t_spl": s.t_spl, "episodes": s.episodes});
                self.log(st, "/eval/val", &m);
                st.last_eval = Some(s);
            } else {
                tracing::warn!("update {update}: evaluation incomplete ({} of {val_episodes} episodes): not logged", recs.len());
            }
        }
        for r in reps.values() {
            if !r.checkpoint.is_empty() {
                st.checkpoints.push(r.checkpoint.clone());
            }
        }
        if let Some(m) = st.metrics.as_mut()
            && let Err(e) = m.flush()
        {
            tracing::error!("metrics: {e}");
        }
        st.update = st.update.max(update);
        st.resume = None;
        let sr = stats.get("charts/recent_sr").and_then(Value::as_f64).unwrap_or(0.0);
        let sps = stats.get("charts/sps").and_then(Value::as_f64).unwrap_or(0.0);
        tracing::info!("update {update}/{updates}: {} env steps, {sps:.1} SPS, recent SR {sr:.2}, {world} workers{}", st.env_steps, if partial { format!(" ({} reported)", reps.len()) } else { String::new() });
        if update >= updates {
            self.finish(st, "finished", false);
        }
    }

    fn finish(&self, st: &mut State, reason: &str, checkpoint: bool) {
        let ids: Vec<u64> = st.workers.keys().copied().collect();
        for id in ids {
            self.send(st, id, pb::event::Kind::Stop(pb::Stop { reason: reason.to_string(), checkpoint }));
        }
        if checkpoint && !st.members.is_empty() && matches!(self.spec.job, Job::Train { .. }) {
            st.phase = Phase::Stopping;
            st.stop_deadline = Some(Instant::now() + Duration::from_secs(120));
        } else {
            st.phase = Phase::Done;
            self.done.notify_one();
        }
    }

    /// Stop the job: workers abandon their rollouts and rank 0 checkpoints.
    fn stop(&self, st: &mut State, reason: &str) {
        if matches!(st.phase, Phase::Done | Phase::Stopping) {
            return;
        }
        tracing::info!("stopping: {reason}");
        st.interrupted = true;
        st.requeue |= reason.contains("requeue");
        self.finish(st, reason, true);
    }

    fn mark_dead(&self, id: u64, why: &str) {
        let mut st = lock(self);
        let Some(w) = st.workers.get_mut(&id) else { return };
        if !w.alive {
            return;
        }
        w.alive = false;
        w.tx = None;
        tracing::warn!("worker {id} ({}) left: {why}", w.name);
        let member = st.members.contains(&id);
        if st.phase == Phase::Stopping && st.workers.values().all(|w| !w.alive) {
            st.phase = Phase::Done;
            self.done.notify_one();
            return;
        }
        self.complete_pending(&mut st);
        if member {
            self.regenerate(&mut st, &format!("worker {id} left: {why}"));
        }
    }

    fn check(&self, metadata: &tonic::metadata::MetadataMap) -> Result<(), Status> {
        let Some(token) = &self.spec.token else { return Ok(()) };
        let got = metadata.get("authorization").and_then(|v| v.to_str().ok()).and_then(|v| v.strip_prefix("Bearer "));
        if got == Some(token.as_str()) { Ok(()) } else { Err(Status::unauthenticated("missing or wrong token")) }
    }
}

struct Service(Arc<Shared>);

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::Event, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for Service {
    async fn register(&self, req: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterReply>, Status> {
        self.0.check(req.metadata())?;
        let remote = req.remote_addr();
        let r = req.into_inner();
        if r.protocol_version != PROTOCOL_VERSION {
            return Err(Status::failed_precondition(format!("worker speaks protocol {}, this coordinator speaks protocol {PROTOCOL_VERSION}", r.protocol_version)));
        }
        if r.ring_port == 0 {
            return Err(Status::invalid_argument("ring_port must be set"));
        }
        let host = if r.ring_host.is_empty() { remote.map(|a| a.ip().to_string()).ok_or_else(|| Status::invalid_argument("ring_host is empty and the caller's address is unknown"))? } else { r.ring_host.clone() };
        let host = if host.contains(':') && !host.starts_with('[') { format!("[{host}]") } else { host };
        let spec = &self.0.spec;
        let mut st = lock(&self.0);
        if st.phase == Phase::Done {
            return Err(Status::unavailable("the job is over"));
        }
        let id = st.next_id;
        st.next_id += 1;
        let name = if r.name.is_empty() { format!("worker-{id}") } else { r.name.clone() };
        tracing::info!("worker {id} ({name}) registered, ring at {host}:{}, state at update {}", r.ring_port, r.state_update);
        st.workers.insert(id, Worker { name, ring_addr: format!("{host}:{}", r.ring_port), last_seen: Instant::now(), state_update: r.state_update, tx: None, alive: true });
        Ok(Response::new(pb::RegisterReply {
            worker_id: id,
            config_toml: spec.config_toml.clone(),
            run_dir: spec.run_dir.display().to_string(),
            heartbeat_interval_ms: spec.heartbeat_interval.as_millis() as u32,
            job: match spec.job {
                Job::Train { .. } => "train".into(),
                Job::Eval { .. } => "eval".into(),
            },
            protocol_version: PROTOCOL_VERSION,
        }))
    }

    async fn heartbeat(&self, req: Request<pb::HeartbeatRequest>) -> Result<Response<pb::HeartbeatReply>, Status> {
        self.0.check(req.metadata())?;
        let id = req.into_inner().worker_id;
        let mut st = lock(&self.0);
        let generation = st.generation;
        let known = match st.workers.get_mut(&id) {
            Some(w) if w.alive => {
                w.last_seen = Instant::now();
                true
            }
            _ => false,
        };
        Ok(Response::new(pb::HeartbeatReply { generation, known }))
    }

    type EventsStream = EventStream;

    async fn events(&self, req: Request<pb::EventsRequest>) -> Result<Response<Self::EventsStream>, Status> {
        self.0.check(req.metadata())?;
        let id = req.into_inner().worker_id;
        let (tx, rx) = mpsc::channel(4096);
        {
            let mut st = lock(&self.0);
            let Some(w) = st.workers.get_mut(&id) else { return Err(Status::not_found(format!("no worker {id}: register first"))) };
            if !w.alive {
                return Err(Status::not_found(format!("worker {id} was dropped: register again")));
            }
            w.tx = Some(tx.clone());
            w.last_seen = Instant::now();
            let first_ready = st.generation == 0 && st.workers.values().filter(|w| w.alive && w.tx.is_some()).count() >= self.0.spec.expected_workers;
            if first_ready || (st.generation > 0 && st.members.is_empty()) {
                self.0.regenerate(&mut st, "workers ready");
            } else if st.generation > 0 {
                // Joins wait for the end of the current update.
                st.join_pending = true;
                if st.phase == Phase::Stopping {
                    self.0.send(&mut st, id, pb::event::Kind::Stop(pb::Stop { reason: "the job is stopping".into(), checkpoint: false }));
                }
            }
        }
        let shared = self.0.clone();
        tokio::spawn(async move {
            tx.closed().await;
            shared.mark_dead(id, "event stream closed");
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx)) as EventStream))
    }

    async fn rollout_done(&self, req: Request<pb::RolloutDoneRequest>) -> Result<Response<pb::Ack>, Status> {
        self.0.check(req.metadata())?;
        let r = req.into_inner();
        let mut st = lock(&self.0);
        if r.generation != st.generation {
            return Ok(Response::new(pb::Ack {}));
        }
        let c = st.num_done.entry((r.generation, r.update)).or_insert(0);
        *c += 1;
        let count = *c;
        st.num_done.retain(|&(g, u), _| g == r.generation && u + 2 > r.update);
        let members = st.members.clone();
        for id in members {
            self.0.send(&mut st, id, pb::event::Kind::NumDone(pb::NumDone { generation: r.generation, update: r.update, count }));
        }
        Ok(Response::new(pb::Ack {}))
    }

    async fn report_update(&self, req: Request<pb::UpdateReport>) -> Result<Response<pb::Ack>, Status> {
        self.0.check(req.metadata())?;
        let r = req.into_inner();
        let mut st = lock(&self.0);
        if let Some(w) = st.workers.get_mut(&r.worker_id) {
            w.state_update = r.update as i64;
            w.last_seen = Instant::now();
        }
        if r.stats_json.is_empty() {
            // Not an update: warm-up messages, or the final checkpoint of a stopped job.
            for m in &r.messages {
                if let Ok(v) = serde_json::from_str::<Value>(&m.json) {
                    self.0.log(&mut st, &m.topic, &v);
                }
            }
            if !r.checkpoint.is_empty() {
                tracing::info!("checkpoint {} (update {})", r.checkpoint, r.update);
                st.checkpoints.push(r.checkpoint.clone());
            }
            if st.phase == Phase::Running && r.generation == st.generation && r.rank == 0 {
                // Rank 0 after the state sync of a generation: where the members now are
                // (behind the last merged update when they went back to a checkpoint).
                if r.update < st.update {
                    tracing::warn!("generation {}: the members went back to update {} (from {})", r.generation, r.update, st.update);
                    st.reports.retain(|&u, _| u <= r.update);
                }
                st.update = r.update;
                st.env_steps = r.env_steps;
            }
            if st.phase == Phase::Stopping && r.rank == 0 {
                st.final_report = true;
                self.0.complete_pending(&mut st);
            }
            return Ok(Response::new(pb::Ack {}));
        }
        if r.update <= st.update {
            tracing::warn!("late report of update {} from generation {} (now at update {}): dropped", r.update, r.generation, st.update);
            return Ok(Response::new(pb::Ack {}));
        }
        let u = r.update;
        let members = if r.generation == st.generation { st.members.clone() } else { Vec::new() };
        let stale = st.reports.get(&u).is_some_and(|p| p.generation < r.generation);
        if stale {
            tracing::warn!("update {u} is being redone in generation {}: the reports of generation {} are dropped", r.generation, st.reports[&u].generation);
            st.reports.remove(&u);
        }
        let p = st.reports.entry(u).or_insert_with(|| Pending { generation: r.generation, world: members.len(), expected: members, reports: BTreeMap::new() });
        if p.generation != r.generation {
            tracing::warn!("report of update {u} from generation {} while generation {} is collecting it: dropped", r.generation, p.generation);
            return Ok(Response::new(pb::Ack {}));
        }
        p.reports.insert(r.rank, r);
        let before = st.update;
        self.0.complete_pending(&mut st);
        if st.update > before && st.join_pending && st.phase == Phase::Running {
            self.0.regenerate(&mut st, "a worker joined");
        }
        Ok(Response::new(pb::Ack {}))
    }

    async fn report_fault(&self, req: Request<pb::FaultReport>) -> Result<Response<pb::Ack>, Status> {
        self.0.check(req.metadata())?;
        let r = req.into_inner();
        let generation = {
            let mut st = lock(&self.0);
            if let Some(w) = st.workers.get_mut(&r.worker_id) {
                w.state_update = r.state_update;
                tracing::warn!("worker {} ({}) reports a fault in generation {}: {}", r.worker_id, w.name, r.generation, r.error);
            }
            st.generation
        };
        if r.generation == generation {
            // Give death detection a moment, then re-form the ring over whoever is left.
            let shared = self.0.clone();
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(1500)).await;
                let mut st = lock(&shared);
                if st.generation == generation && st.phase == Phase::Running {
                    shared.regenerate(&mut st, "ring fault");
                }
            });
        }
        Ok(Response::new(pb::Ack {}))
    }

    async fn request_stop(&self, req: Request<pb::StopRequest>) -> Result<Response<pb::Ack>, Status> {
        self.0.check(req.metadata())?;
        let r = req.into_inner();
        let mut st = lock(&self.0);
        self.0.stop(&mut st, &format!("worker {} asked: {}", r.worker_id, r.reason));
        Ok(Response::new(pb::Ack {}))
    }

    async fn report_eval(&self, req: Request<pb::EvalReport>) -> Result<Response<pb::Ack>, Status> {
        self.0.check(req.metadata())?;
        let r = req.into_inner();
        let mut st = lock(&self.0);
        let Job::Eval { episodes, .. } = self.0.spec.job else { return Err(Status::failed_precondition("not an eval job")) };
        if !r.error.is_empty() {
            tracing::error!("worker {} failed its evaluation share: {}", r.worker_id, r.error);
            st.failed = Some(r.error.clone());
            self.0.finish(&mut st, "evaluation failed", false);
            return Ok(Response::new(pb::Ack {}));
        }
        for e in r.results {
            if let Err(err) = serde_json::from_str::<EpisodeRecord>(&e.json) {
                st.failed = Some(format!("worker {} sent an unreadable record of episode {}: {err}", r.worker_id, e.index));
                self.0.finish(&mut st, "evaluation failed", false);
                return Ok(Response::new(pb::Ack {}));
            }
            if (e.index as usize) < episodes {
                st.eval_results.insert(e.index, e.json);
            }
        }
        tracing::info!("{} of {episodes} episodes evaluated", st.eval_results.len());
        if st.eval_results.len() == episodes {
            self.0.finish(&mut st, "finished", false);
        }
        Ok(Response::new(pb::Ack {}))
    }

    async fn status(&self, req: Request<pb::StatusRequest>) -> Result<Response<pb::StatusReply>, Status> {
        self.0.check(req.metadata())?;
        let st = lock(&self.0);
        let (job, updates) = match self.0.spec.job {
            Job::Train { updates, .. } => ("train", updates),
            Job::Eval { episodes, .. } => ("eval", episodes as u64),
        };
        let state = match st.phase {
            Phase::Waiting => "waiting",
            Phase::Running => "running",
            Phase::Stopping => "stopping",
            Phase::Done if st.failed.is_some() => "failed",
            Phase::Done => "finished",
        };
        Ok(Response::new(pb::StatusReply {
            job: job.into(),
            generation: st.generation,
            world: st.members.len() as u32,
            update: st.update,
            updates,
            env_steps: st.env_steps,
            state: state.into(),
            checkpoint: st.checkpoints.last().cloned().unwrap_or_default(),
        }))
    }
}

/// Whether `addr` only accepts connections from this machine.
pub fn is_loopback(addr: &SocketAddr) -> bool {
    addr.ip().is_loopback()
}

/// Run a job on `listener` until it is finished, failed, or `stop` fires
/// (then the workers are told to checkpoint and stop first; `requeue` set
/// at that moment marks the stop as one for a requeue).
pub async fn serve(spec: CoordinatorSpec, listener: tokio::net::TcpListener, stop: Arc<Notify>, requeue: Arc<std::sync::atomic::AtomicBool>) -> Result<Outcome, CoordinatorError> {
    let addr = listener.local_addr().map_err(|e| CoordinatorError::Serve(e.to_string()))?;
    if spec.token.is_none() && !is_loopback(&addr) {
        return Err(CoordinatorError::Config(format!("listening on {addr} (not loopback) needs a token: --token-file FILE or NAVTHINKER_TOKEN")));
    }
    if spec.expected_workers == 0 {
        return Err(CoordinatorError::Config("the job needs at least one worker".into()));
    }
    let metrics = match &spec.job {
        Job::Train { .. } => {
            std::fs::create_dir_all(&spec.run_dir).map_err(|e| CoordinatorError::Config(format!("{}: {e}", spec.run_dir.display())))?;
            Some(MetricsWriter::create(&spec.run_dir.join("metrics.mcap"), spec.resume.as_ref().map(|(_, u)| *u))?)
        }
        Job::Eval { .. } => None,
    };
    let (update, env_steps) = match &spec.resume {
        Some((p, u)) => {
            let ck = navthinker_learner::runfiles::read_checkpoint(p)?;
            (*u, ck.resume.get("env_steps").and_then(|s| s.parse().ok()).unwrap_or(0))
        }
        None => (0, 0),
    };
    let shared = Arc::new(Shared {
        state: Mutex::new(State {
            workers: BTreeMap::new(),
            next_id: 1,
            generation: 0,
            members: Vec::new(),
            num_done: HashMap::new(),
            reports: BTreeMap::new(),
            update,
            env_steps,
            steps_at_start: env_steps,
            t_start: None,
            metrics,
            checkpoints: spec.resume.iter().map(|(p, _)| p.display().to_string()).collect(),
            phase: Phase::Waiting,
            resume: spec.resume.as_ref().map(|(p, _)| p.display().to_string()),
            join_pending: false,
            last_eval: None,
            eval_results: BTreeMap::new(),
            interrupted: false,
            requeue: false,
            final_report: false,
            last_merge: None,
            update_seconds: Vec::new(),
            stop_deadline: None,
            idle_since: None,
            failed: None,
        }),
        spec,
        done: Notify::new(),
    });
    if let Job::Train { updates, .. } = shared.spec.job
        && update >= updates
    {
        return Err(CoordinatorError::Config(format!("the run is already at update {update} of {updates}: raise --updates to continue it")));
    }
    let svc = CoordinatorServer::new(Service(shared.clone())).max_decoding_message_size(MAX_MESSAGE_BYTES).max_encoding_message_size(MAX_MESSAGE_BYTES);
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
    let done = Arc::new(Notify::new());
    let d2 = done.clone();
    let server = tokio::spawn(async move {
        tonic::transport::Server::builder()
            .initial_stream_window_size(Some(4 << 20))
            .initial_connection_window_size(Some(8 << 20))
            .add_service(svc)
            .serve_with_incoming_shutdown(incoming, async move { d2.notified().await })
            .await
    });
    // The watchdog: heartbeat deaths, the stop deadline, idleness.
    let sh = shared.clone();
    let watchdog = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(250)).await;
            let dead: Vec<u64> = {
                let mut st = lock(&sh);
                if st.phase == Phase::Done {
                    break;
                }
                if st.stop_deadline.is_some_and(|d| Instant::now() > d) {
                    tracing::error!("no checkpoint arrived after the stop: giving up waiting");
                    st.phase = Phase::Done;
                    sh.done.notify_one();
                    break;
                }
                if st.idle_since.is_some_and(|t| t.elapsed() > sh.spec.idle_timeout) {
                    st.failed = Some(format!("no workers for {:?}", sh.spec.idle_timeout));
                    st.phase = Phase::Done;
                    sh.done.notify_one();
                    break;
                }
                st.workers.iter().filter(|(_, w)| w.alive && w.last_seen.elapsed() > sh.spec.heartbeat_timeout).map(|(&id, _)| id).collect()
            };
            for id in dead {
                sh.mark_dead(id, "no heartbeat within the timeout");
            }
        }
    });
    tokio::select! {
        _ = shared.done.notified() => {}
        _ = stop.notified() => {
            let wait = {
                let mut st = lock(&shared);
                let why = if requeue.load(std::sync::atomic::Ordering::SeqCst) { "signal (requeue)" } else { "signal" };
                shared.stop(&mut st, why);
                st.phase != Phase::Done
            };
            if wait {
                // notify_one keeps a permit, so a Done set in between is not missed.
                shared.done.notified().await;
            }
        }
    }
    // Let the workers read their Stop before the server goes.
    tokio::time::sleep(Duration::from_millis(300)).await;
    done.notify_one();
    watchdog.abort();
    let _ = server.await;
    let mut st = lock(&shared);
    if let Some(m) = st.metrics.take() {
        m.finish()?;
    }
    let records = st.eval_results.values().filter_map(|j| serde_json::from_str(j).ok()).collect();
    Ok(Outcome {
        updates: st.update,
        env_steps: st.env_steps,
        interrupted: st.interrupted,
        generations: st.generation,
        last_checkpoint: st.checkpoints.last().cloned(),
        last_eval: st.last_eval,
        records,
        failed: st.failed.clone(),
        requeue: st.requeue,
        update_seconds: st.update_seconds.clone(),
    })
}

/// A client with the message limits and the token attached.
pub async fn connect(addr: &str, token: Option<String>) -> Result<pb::coordinator_client::CoordinatorClient<tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Auth>>, tonic::transport::Error> {
    let uri = if addr.starts_with("http") { addr.to_string() } else { format!("http://{addr}") };
    let ch = tonic::transport::Endpoint::from_shared(uri)?
        .connect_timeout(Duration::from_secs(5))
        .initial_stream_window_size(Some(4 << 20))
        .initial_connection_window_size(Some(8 << 20))
        .tcp_nodelay(true)
        .connect()
        .await?;
    Ok(pb::coordinator_client::CoordinatorClient::with_interceptor(ch, Auth(token)).max_decoding_message_size(MAX_MESSAGE_BYTES).max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Debug, Clone)]
pub struct Auth(pub Option<String>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(t) = &self.0 {
            let v = format!("Bearer {t}").parse().map_err(|_| Status::invalid_argument("the token is not valid in a header"))?;
            req.metadata_mut().insert("authorization", v);
        }
        Ok(req)
    }
}

/// The newest checkpoint of a run directory, as the coordinator resumes it.
pub fn resume_point(run_dir: &Path) -> Result<Option<(PathBuf, u64)>, CoordinatorError> {
    match newest_checkpoint(&run_dir.join("checkpoints"))? {
        Some((p, ck, _)) => {
            let u = ck.resume.get("update").and_then(|s| s.parse().ok()).ok_or_else(|| CoordinatorError::Config(format!("{}: no update in its resume record", p.display())))?;
            Ok(Some((p, u)))
        }
        None => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A running eval-job coordinator on a free loopback port (eval jobs write no files).
    fn serve_eval(rt: &tokio::runtime::Runtime, token: Option<&str>) -> (String, Arc<Notify>) {
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).expect("bind");
        let addr = listener.local_addr().expect("addr").to_string();
        let spec = CoordinatorSpec {
            config_toml: String::new(),
            run_dir: std::env::temp_dir(),
            job: Job::Eval { task: pb::EvalTask::default(), episodes: 1 },
            expected_workers: 1,
            heartbeat_timeout: Duration::from_secs(10),
            heartbeat_interval: Duration::from_secs(1),
            scenes: Vec::new(),
            token: token.map(str::to_string),
            resume: None,
            idle_timeout: Duration::from_secs(60),
        };
        let stop = Arc::new(Notify::new());
        let s2 = stop.clone();
        rt.spawn(async move { serve(spec, listener, s2, Arc::new(std::sync::atomic::AtomicBool::new(false))).await });
        (addr, stop)
    }

    fn register(version: u32) -> pb::RegisterRequest {
        pb::RegisterRequest { protocol_version: version, name: "t".into(), ring_port: 1, ring_host: "127.0.0.1".into(), state_update: -1 }
    }

    #[test]
    fn another_protocol_version_or_token_is_refused_by_name() {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
        let (addr, _stop) = serve_eval(&rt, Some("sesame"));
        rt.block_on(async {
            let mut ok = connect(&addr, Some("sesame".into())).await.expect("connect");
            let e = ok.register(register(PROTOCOL_VERSION + 1)).await.expect_err("other version");
            assert_eq!(e.code(), tonic::Code::FailedPrecondition);
            assert!(e.message().contains(&format!("protocol {}", PROTOCOL_VERSION + 1)) && e.message().contains(&format!("protocol {PROTOCOL_VERSION}")), "{}", e.message());
            let r = ok.register(register(PROTOCOL_VERSION)).await.expect("same version").into_inner();
            assert_eq!((r.job.as_str(), r.protocol_version), ("eval", PROTOCOL_VERSION));
            for bad in [None, Some("open".to_string())] {
                let mut c = connect(&addr, bad).await.expect("connect");
                let e = c.status(pb::StatusRequest {}).await.expect_err("no or wrong token");
                assert_eq!(e.code(), tonic::Code::Unauthenticated);
            }
            let s = ok.status(pb::StatusRequest {}).await.expect("status").into_inner();
            assert_eq!((s.job.as_str(), s.state.as_str()), ("eval", "waiting"));
        });
    }

    #[test]
    fn shards_cover_every_scene_and_balance() {
        let scenes: Vec<(String, usize)> = (0..7).map(|i| (format!("s{i}"), 10 + i)).collect();
        let sh = deal_scenes(&scenes, 3);
        let mut all: Vec<&String> = sh.iter().flatten().collect();
        all.sort();
        assert_eq!(all.len(), 7, "each scene exactly once");
        let loads: Vec<usize> = sh.iter().map(|s| s.iter().map(|n| scenes.iter().find(|x| &x.0 == n).map(|x| x.1).unwrap_or(0)).sum()).collect();
        let (lo, hi) = (loads.iter().min().copied().unwrap_or(0), loads.iter().max().copied().unwrap_or(0));
        assert!(hi - lo <= 16, "balanced: {loads:?}");
        // Fewer scenes than workers: every worker gets one, every scene is used.
        let sh = deal_scenes(&scenes[..2], 5);
        assert!(sh.iter().all(|s| s.len() == 1));
        assert!(sh.iter().any(|s| s[0] == "s0") && sh.iter().any(|s| s[0] == "s1"));
        // A dead worker's shard is re-dealt: 2 shards over the same scenes still cover all.
        let sh = deal_scenes(&scenes, 2);
        assert_eq!(sh.iter().map(Vec::len).sum::<usize>(), 7);
    }
}
