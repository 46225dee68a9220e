//! The NavThinker worker process: registers with the coordinator, receives
//! its rank, world, peers and scene shard, builds its environments over the
//! shard, collects rollouts with world-model lookahead, ends them early by
//! DD-PPO's preemption rule, all-reduces gradients with its peers over the
//! ring, steps the same optimizer, and reports each update. Rank 0 writes
//! checkpoints. Every membership change (a new generation) abandons the
//! rollout or all-reduce in flight and starts again from rank 0's state, or
//! from the newest checkpoint when no member holds a usable state.

use std::collections::BTreeSet;
use std::net::{SocketAddr, TcpListener, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use navthinker_coordinator::pb;
use navthinker_env::{AssetCache, Dataset};
use navthinker_learner::evaluate::run_episodes_at;
use navthinker_learner::nets::ActionChoice;
use navthinker_learner::ring::{Ring, RingAbort, RingOptions, RingPlace};
use navthinker_learner::runfiles::{checkpoint_bytes, newest_checkpoint, parse_checkpoint, read_checkpoint};
use navthinker_learner::trainer::{load_acting, load_dataset, load_splits};
use navthinker_learner::{BufferedSink, Control, GradientReducer, Learner, RunSpec, StragglerPolicy};
use serde_json::{Value, json};

/// How a worker is started.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// The coordinator's address (`host:port`).
    pub coordinator: String,
    pub token: Option<String>,
    /// A name for logs.
    pub name: String,
    /// Where the ring listener binds (`127.0.0.1:0`, `0.0.0.0:0`, …).
    pub ring_bind: String,
    /// The host peers reach this worker at (empty: the address the coordinator sees).
    pub ring_host: String,
    /// Test knob: every environment step takes this many times as long (1 = normal).
    pub slowdown: f32,
    /// How long to keep trying to reach a lost coordinator.
    pub reconnect: Duration,
    /// Test knob: SIGKILL this process at update `.0`, in the middle of the
    /// rollout or in the middle of the gradient all-reduce.
    pub die_at: Option<(u64, DieAt)>,
}

/// Where the `die_at` test knob strikes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DieAt {
    Rollout,
    AllReduce,
}

/// SIGKILL this process (the fault tests' "the machine died").
fn die() -> ! {
    tracing::warn!("test knob: killing this worker");
    let _ = std::process::Command::new("kill").arg("-KILL").arg(std::process::id().to_string()).status();
    loop {
        std::thread::sleep(Duration::from_secs(1));
    }
}

/// Passes reductions to the ring, and dies in the second one (after the first went through).
struct DyingReducer<'a> {
    ring: &'a mut Ring,
    calls: usize,
}

impl GradientReducer for DyingReducer<'_> {
    fn world_size(&self) -> usize {
        self.ring.world()
    }
    fn all_reduce_mean(&mut self, flat: &mut [f32], weight: f32) -> Result<f32, navthinker_learner::LearnerError> {
        self.calls += 1;
        if self.calls == 2 {
            die();
        }
        self.ring.all_reduce_mean(flat, weight)
    }
}

/// How a worker ended.
#[derive(Debug, Clone, Default)]
pub struct WorkerOutcome {
    pub update: u64,
    pub env_steps: u64,
    pub reason: String,
}

/// Builds the run from the job's configuration text and run directory.
pub type ParseSpec = dyn Fn(&str, &Path) -> Result<RunSpec> + Send + Sync;

type Client = pb::coordinator_client::CoordinatorClient<tonic::service::interceptor::InterceptedService<tonic::transport::Channel, navthinker_coordinator::Auth>>;

#[derive(Default)]
struct Inbox {
    reply: Option<pb::RegisterReply>,
    /// The newest assignment and its key (see [`Shared::generation`]).
    assignment: Option<(u64, pb::Assignment)>,
    stop: Option<pb::Stop>,
    num_done: (u64, u64, u32),
    fatal: Option<String>,
}

/// What the event task and the training thread share.
struct Shared {
    inbox: Mutex<Inbox>,
    cv: Condvar,
    /// Key of the newest assignment: the registration session in the high
    /// bits, the coordinator's generation in the low 40 (a restarted
    /// coordinator counts generations from 1 again).
    generation: AtomicU64,
    /// Registrations so far.
    session: AtomicU64,
    stopping: AtomicBool,
    abort: Mutex<RingAbort>,
    worker_id: AtomicU64,
    state_update: AtomicI64,
    /// Signals received by the process.
    signals: Arc<AtomicBool>,
    /// The signal was SIGUSR1 (ask for a requeue).
    usr1: Arc<AtomicBool>,
}

impl Shared {
    fn inbox(&self) -> std::sync::MutexGuard<'_, Inbox> {
        self.inbox.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn abort_ring(&self) {
        self.abort.lock().unwrap_or_else(|p| p.into_inner()).abort();
    }
    /// Members done collecting `update` in the generation of assignment `key`.
    fn num_done(&self, key: u64, update: u64) -> u32 {
        let (k, u, c) = self.inbox().num_done;
        if k == key && u == update { c } else { 0 }
    }
}

async fn session(shared: Arc<Shared>, opts: WorkerOptions, ring_port: u16) {
    let mut lost_since: Option<Instant> = None;
    loop {
        match run_session(&shared, &opts, ring_port).await {
            Ok(()) => return,
            Err(e) => {
                let t = *lost_since.get_or_insert_with(Instant::now);
                if shared.stopping.load(Ordering::SeqCst) {
                    return;
                }
                if let Some(fatal) = e.downcast_ref::<Fatal>() {
                    let mut ib = shared.inbox();
                    ib.fatal = Some(fatal.0.clone());
                    shared.cv.notify_all();
                    return;
                }
                if t.elapsed() > opts.reconnect {
                    let mut ib = shared.inbox();
                    ib.fatal = Some(format!("lost the coordinator at {} for {:?}: {e:#}", opts.coordinator, opts.reconnect));
                    shared.cv.notify_all();
                    return;
                }
                // Whatever ring was in flight belongs to a coordinator that is gone.
                shared.abort_ring();
                tracing::warn!("coordinator: {e:#}; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        }
        lost_since = None;
    }
}

#[derive(Debug)]
struct Fatal(String);
impl std::fmt::Display for Fatal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for Fatal {}

async fn run_session(shared: &Arc<Shared>, opts: &WorkerOptions, ring_port: u16) -> Result<()> {
    let mut client = navthinker_coordinator::connect(&opts.coordinator, opts.token.clone()).await.with_context(|| format!("connecting to {}", opts.coordinator))?;
    let req = pb::RegisterRequest {
        protocol_version: navthinker_coordinator::PROTOCOL_VERSION,
        name: opts.name.clone(),
        ring_port: u32::from(ring_port),
        ring_host: opts.ring_host.clone(),
        state_update: shared.state_update.load(Ordering::SeqCst),
    };
    let reply = match client.register(req).await {
        Ok(r) => r.into_inner(),
        Err(s) if matches!(s.code(), tonic::Code::FailedPrecondition | tonic::Code::Unauthenticated | tonic::Code::InvalidArgument) => {
            return Err(Fatal(format!("the coordinator refused to register this worker: {}", s.message())).into());
        }
        Err(s) if s.code() == tonic::Code::Unavailable && s.message().contains("over") => return Err(Fatal("the job is over".into()).into()),
        Err(s) => return Err(anyhow!("register: {}", s.message())),
    };
    let id = reply.worker_id;
    shared.worker_id.store(id, Ordering::SeqCst);
    let session = shared.session.fetch_add(1, Ordering::SeqCst) + 1;
    let hb = Duration::from_millis(u64::from(reply.heartbeat_interval_ms.max(50)));
    {
        let mut ib = shared.inbox();
        ib.reply = Some(reply);
        shared.cv.notify_all();
    }
    let mut stream = client.events(pb::EventsRequest { worker_id: id }).await.map_err(|s| anyhow!("events: {}", s.message()))?.into_inner();
    let mut hb_client = client.clone();
    let heart = tokio::spawn(async move {
        loop {
            tokio::time::sleep(hb).await;
            match hb_client.heartbeat(pb::HeartbeatRequest { worker_id: id }).await {
                Ok(r) if !r.get_ref().known => return,
                Ok(_) => {}
                Err(_) => return,
            }
        }
    });
    let res = loop {
        match stream.message().await {
            Ok(Some(ev)) => match ev.kind {
                Some(pb::event::Kind::Assignment(a)) => {
                    tracing::info!("generation {}: rank {} of {}, {} scenes", a.generation, a.rank, a.world, a.scenes.len());
                    let key = (session << 40) | a.generation;
                    shared.generation.store(key, Ordering::SeqCst);
                    shared.abort_ring();
                    let mut ib = shared.inbox();
                    ib.assignment = Some((key, a));
                    shared.cv.notify_all();
                }
                Some(pb::event::Kind::NumDone(n)) => {
                    let mut ib = shared.inbox();
                    ib.num_done = ((session << 40) | n.generation, n.update, n.count);
                }
                Some(pb::event::Kind::Stop(s)) => {
                    tracing::info!("stop: {}", s.reason);
                    shared.stopping.store(true, Ordering::SeqCst);
                    let mut ib = shared.inbox();
                    ib.stop = Some(s);
                    shared.cv.notify_all();
                    // Keep the stream open: it closing tells the coordinator this worker is gone,
                    // and the training thread still has to report what it finished.
                }
                None => {}
            },
            Ok(None) => break Err(anyhow!("the coordinator closed the event stream")),
            Err(s) => break Err(anyhow!("event stream: {}", s.message())),
        }
    };
    heart.abort();
    res
}

/// Run a worker until its job ends. `signals` is set when the process got
/// SIGINT/SIGTERM/SIGUSR1: the worker then asks the coordinator to stop the
/// job (for a requeue when `usr1` is set too).
pub fn run(opts: WorkerOptions, parse: &ParseSpec, signals: Arc<AtomicBool>, usr1: Arc<AtomicBool>) -> Result<WorkerOutcome> {
    let listener = TcpListener::bind(&opts.ring_bind).with_context(|| format!("binding the ring listener on {}", opts.ring_bind))?;
    let ring_port = listener.local_addr()?.port();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("starting the async runtime")?;
    let shared = Arc::new(Shared {
        inbox: Mutex::new(Inbox::default()),
        cv: Condvar::new(),
        generation: AtomicU64::new(0),
        session: AtomicU64::new(0),
        stopping: AtomicBool::new(false),
        abort: Mutex::new(RingAbort::default()),
        worker_id: AtomicU64::new(0),
        state_update: AtomicI64::new(-1),
        signals,
        usr1,
    });
    let session_task = rt.spawn(session(shared.clone(), opts.clone(), ring_port));
    let mut client = rt.block_on(navthinker_coordinator::connect(&opts.coordinator, opts.token.clone())).with_context(|| format!("connecting to the coordinator at {}", opts.coordinator))?;
    // Wait for the registration.
    let reply = {
        let mut ib = shared.inbox();
        loop {
            if let Some(r) = ib.reply.clone() {
                break r;
            }
            if let Some(f) = ib.fatal.clone() {
                bail!("{f}");
            }
            ib = shared.cv.wait_timeout(ib, Duration::from_millis(200)).unwrap_or_else(|p| p.into_inner()).0;
        }
    };
    let run_dir = PathBuf::from(&reply.run_dir);
    let spec = parse(&reply.config_toml, &run_dir).context("the job's configuration")?;
    let mut w = Work { shared: shared.clone(), opts: opts.clone(), spec, listener, rt: &rt, client: &mut client, learner: None, usable: false, stop_sent: false };
    let out = if reply.job == "eval" { w.eval_loop() } else { w.train_loop() };
    shared.stopping.store(true, Ordering::SeqCst);
    session_task.abort();
    rt.shutdown_timeout(Duration::from_secs(1));
    out
}

struct Work<'a> {
    shared: Arc<Shared>,
    opts: WorkerOptions,
    spec: RunSpec,
    listener: TcpListener,
    rt: &'a tokio::runtime::Runtime,
    client: &'a mut Client,
    learner: Option<Learner>,
    /// Whether `learner` holds a state the run can continue from (not a fresh
    /// one, not one a fault hit inside an optimizer step).
    usable: bool,
    stop_sent: bool,
}

enum Next {
    Assignment(u64, pb::Assignment),
    Stop(pb::Stop),
}

impl Work<'_> {
    fn id(&self) -> u64 {
        self.shared.worker_id.load(Ordering::SeqCst)
    }

    /// Forward a signal to the coordinator once.
    fn forward_signal(&mut self) {
        if !self.stop_sent && self.shared.signals.load(Ordering::SeqCst) {
            self.stop_sent = true;
            let id = self.id();
            let reason = if self.shared.usr1.load(Ordering::SeqCst) { "SIGUSR1 (requeue)" } else { "signal" };
            let _ = self.rt.block_on(self.client.request_stop(pb::StopRequest { worker_id: id, reason: reason.into() }));
        }
    }

    /// Block until an assignment with a key above `seen`, or a stop.
    fn next(&mut self, seen: u64) -> Result<Next> {
        loop {
            self.forward_signal();
            let mut ib = self.shared.inbox();
            if let Some(s) = ib.stop.clone() {
                return Ok(Next::Stop(s));
            }
            if let Some(f) = ib.fatal.clone() {
                bail!("{f}");
            }
            if let Some((k, a)) = ib.assignment.as_ref().filter(|(k, _)| *k > seen) {
                return Ok(Next::Assignment(*k, a.clone()));
            }
            ib = self.shared.cv.wait_timeout(ib, Duration::from_millis(200)).unwrap_or_else(|p| p.into_inner()).0;
            drop(ib);
        }
    }

    fn fault(&mut self, key: u64, generation: u64, error: &str, usable: bool) {
        if !usable {
            // Half an optimizer step: this state must come from a peer or a checkpoint.
            self.learner = None;
            self.usable = false;
        }
        let state_update = if self.usable { self.learner.as_ref().map(|l| l.update as i64).unwrap_or(-1) } else { -1 };
        self.shared.state_update.store(state_update, Ordering::SeqCst);
        if self.shared.stopping.load(Ordering::SeqCst) || self.shared.generation.load(Ordering::SeqCst) != key {
            return;
        }
        tracing::warn!("generation {generation}: {error}");
        let id = self.id();
        let _ = self.rt.block_on(self.client.report_fault(pb::FaultReport { worker_id: id, generation, error: error.to_string(), state_update }));
    }

    fn form_ring(&mut self, key: u64, a: &pb::Assignment) -> Result<Ring> {
        let world = a.world as usize;
        let rank = a.rank as usize;
        let next = if world > 1 {
            let p = a.peers.get((rank + 1) % world).ok_or_else(|| anyhow!("assignment without peer addresses"))?;
            Some(p.to_socket_addrs().with_context(|| format!("peer address {p}"))?.next().ok_or_else(|| anyhow!("peer address {p} resolves to nothing"))?)
        } else {
            None
        };
        let c = &self.spec.train.cluster;
        let opts = RingOptions { connect_timeout: Duration::from_secs_f32(c.connect_timeout_s), io_timeout: Duration::from_secs_f32(c.ring_timeout_s), ..RingOptions::default() };
        let abort = RingAbort::default();
        *self.shared.abort.lock().unwrap_or_else(|p| p.into_inner()) = abort.clone();
        if self.shared.generation.load(Ordering::SeqCst) != key {
            abort.abort();
        }
        let place = RingPlace { rank, world, generation: a.generation, next: next.map(|n: SocketAddr| n), token: self.opts.token.clone().unwrap_or_default() };
        Ok(Ring::form(&self.listener, &place, &opts, abort)?)
    }

    fn train_loop(&mut self) -> Result<WorkerOutcome> {
        let spec = self.spec.clone();
        let assets = Arc::new(AssetCache::new(spec.env.clone()));
        let (train_all, val) = load_splits(&spec, &assets)?;
        let val = Arc::new(val);
        let mut seen = 0u64;
        loop {
            let (key, a) = match self.next(seen)? {
                Next::Stop(s) => return self.stopped(&s),
                Next::Assignment(k, a) => (k, a),
            };
            seen = key;
            let rank = a.rank as usize;
            let world = a.world as usize;
            let scenes: BTreeSet<&str> = a.scenes.iter().map(String::as_str).collect();
            let shard = Arc::new(Dataset { episodes: train_all.episodes.iter().filter(|e| scenes.contains(e.scene.to_string().as_str())).cloned().collect() });
            if shard.episodes.is_empty() {
                bail!("generation {}: the shard of {} scenes has no training episodes", a.generation, a.scenes.len());
            }
            if self.learner.is_none() {
                self.learner = Some(Learner::new(&spec, assets.clone(), shard.clone(), val.clone(), rank as u64)?);
                self.usable = false;
            }
            let mut ring = match self.form_ring(key, &a) {
                Ok(r) => r,
                Err(e) => {
                    self.fault(key, a.generation, &format!("forming the ring: {e:#}"), true);
                    continue;
                }
            };
            // State: the checkpoint everyone loads, or rank 0's state down the ring.
            let source = match self.sync_state(&a, &mut ring, shard.clone()) {
                Ok(s) => s,
                Err(e) => {
                    self.fault(key, a.generation, &format!("state sync: {e:#}"), false);
                    continue;
                }
            };
            let Some(l) = self.learner.as_ref() else { continue };
            let (at, hash) = (l.update, l.param_hash());
            self.shared.state_update.store(at as i64, Ordering::SeqCst);
            tracing::info!("generation {}: at update {at} ({} env steps, from {source}), parameter hash {hash:016x}", a.generation, l.env_steps);
            if rank == 0 {
                let mut sink = BufferedSink::default();
                sink.messages.push(("/cluster/generations".into(), json!({"generation": a.generation, "world": world, "synced_update": at, "env_steps": l.env_steps, "source": source, "param_hash": format!("{hash:016x}")})));
                self.report(&a, at, Value::Null, sink, Vec::new(), String::new(), hash)?;
            }
            let Some(l) = self.learner.as_mut() else { continue };
            if l.needs_warmup() {
                let mut sink = BufferedSink::default();
                if let Err(e) = l.warmup(&mut ring, &mut sink, rank == 0, &mut |stage| tracing::info!("{stage}")) {
                    self.fault(key, a.generation, &format!("warm-up: {e}"), false);
                    continue;
                }
                if rank == 0 {
                    self.report(&a, 0, Value::Null, sink, Vec::new(), String::new(), 0)?;
                }
            }
            match self.updates(key, &a, &mut ring, world, rank) {
                Ok(Some(out)) => return Ok(out),
                Ok(None) => {}
                Err(e) => return Err(e),
            }
        }
    }

    /// Make every rank's state identical at the start of a generation: the
    /// checkpoint of a resumed job; else the newest state any member holds
    /// (ranks compare their updates, the newest one sends its state down the
    /// ring); else, when no member holds a usable state (all new, or all hit
    /// by a fault inside an optimizer step), the run's newest checkpoint.
    fn sync_state(&mut self, a: &pb::Assignment, ring: &mut Ring, shard: Arc<Dataset>) -> Result<String> {
        let rank = a.rank as u64;
        let usable = self.usable;
        let l = self.learner.as_mut().ok_or_else(|| anyhow!("no learner"))?;
        let source;
        if !a.resume_checkpoint.is_empty() {
            let p = Path::new(&a.resume_checkpoint);
            let ck = read_checkpoint(p)?;
            l.restore(&ck, p, rank)?;
            source = format!("checkpoint {}", p.display());
        } else {
            let mine = if usable { l.update as f64 } else { -1.0 };
            let all = ring.all_gather(&[mine])?;
            let at: Vec<f64> = all.iter().map(|v| v.first().copied().unwrap_or(-1.0)).collect();
            let best = (0..at.len()).fold(0, |b, r| if at[r] > at[b] { r } else { b });
            let newest = if at[best] < 0.0 { newest_checkpoint(&self.spec.run_dir.join("checkpoints"))? } else { None };
            if let Some((p, ck, _)) = newest {
                tracing::warn!("no member holds a usable state: loading {}", p.display());
                l.restore(&ck, &p, rank)?;
                source = format!("checkpoint {}", p.display());
            } else {
                let t = Instant::now();
                let data = if rank as usize == best { Some(checkpoint_bytes(&l.snapshot()?)?) } else { None };
                let bytes = ring.broadcast(best, data)?;
                if rank as usize != best {
                    let what = format!("rank {best}'s state");
                    let ck = parse_checkpoint(&bytes, Path::new(&what))?;
                    l.restore(&ck, Path::new(&what), rank)?;
                }
                tracing::debug!("state sync from rank {best}: {} bytes in {:.3} s", bytes.len(), t.elapsed().as_secs_f64());
                source = if at[best] < 0.0 { "fresh".to_string() } else { format!("rank {best}") };
            }
        }
        l.reset_envs(Some(shard), rank)?;
        self.usable = true;
        Ok(source)
    }

    /// The update loop of one generation: `Some` when the job ended, `None` for a new generation.
    fn updates(&mut self, key: u64, a: &pb::Assignment, ring: &mut Ring, world: usize, rank: usize) -> Result<Option<WorkerOutcome>> {
        let tc = self.spec.train.clone();
        let policy = StragglerPolicy { sync_frac: tc.ppo.sync_frac, min_fraction: tc.ppo.min_fraction };
        let num_steps = tc.ppo.num_steps;
        let generation = a.generation;
        loop {
            let Some(at) = self.learner.as_ref().map(|l| l.update) else { return Ok(None) };
            if at >= tc.updates {
                // Done: wait for the coordinator's stop.
                return match self.next(u64::MAX)? {
                    Next::Stop(s) => self.stopped(&s).map(Some),
                    Next::Assignment(..) => Ok(None),
                };
            }
            self.forward_signal();
            if self.shared.signals.load(Ordering::SeqCst) {
                // Asked the coordinator to stop: wait for its Stop.
                return match self.next(u64::MAX)? {
                    Next::Stop(s) => self.stopped(&s).map(Some),
                    Next::Assignment(..) => Ok(None),
                };
            }
            let shared = self.shared.clone();
            if shared.stopping.load(Ordering::SeqCst) || shared.generation.load(Ordering::SeqCst) != key {
                return Ok(None);
            }
            let Some(l) = self.learner.as_mut() else { return Ok(None) };
            let target = l.update + 1;
            let slow = self.opts.slowdown;
            let die_at = self.opts.die_at.filter(|&(u, _)| u == target).map(|(_, d)| d);
            let mut last = Instant::now();
            let c = l.collect(&mut |done| {
                if slow > 1.0 {
                    // The test knob: stretch the step just taken.
                    let d = last.elapsed().mul_f32(slow - 1.0);
                    std::thread::sleep(d);
                }
                last = Instant::now();
                if die_at == Some(DieAt::Rollout) && done == num_steps / 2 {
                    die();
                }
                if shared.stopping.load(Ordering::SeqCst) || shared.generation.load(Ordering::SeqCst) != key || shared.signals.load(Ordering::SeqCst) {
                    return Control::Abort;
                }
                if done < num_steps && policy.should_stop(done, num_steps, shared.num_done(key, target) as usize, world) {
                    return Control::Preempt;
                }
                Control::Continue
            })?;
            if c.aborted {
                continue;
            }
            let id = self.id();
            let _ = self.rt.block_on(self.client.rollout_done(pb::RolloutDoneRequest { worker_id: id, generation, update: target, steps: c.steps as u32, preempted: c.preempted }));
            // Everyone's robot-steps (also the first sign of a dead peer, before any weight moves).
            let counts = match ring.all_gather(&[c.robot_steps as f64]) {
                Ok(v) => v,
                Err(e) => {
                    self.fault(key, generation, &e.to_string(), true);
                    return Ok(None);
                }
            };
            let global: u64 = counts.iter().map(|v| v.first().copied().unwrap_or(0.0) as u64).sum();
            let Some(l) = self.learner.as_mut() else { return Ok(None) };
            let learned = if die_at == Some(DieAt::AllReduce) { l.learn(&c, global, &mut DyingReducer { ring, calls: 0 }) } else { l.learn(&c, global, ring) };
            let mut stats = match learned {
                Ok(s) => s,
                Err(e) => {
                    self.fault(key, generation, &e.to_string(), false);
                    return Ok(None);
                }
            };
            let mut sink = BufferedSink::default();
            l.episode_messages(&c, &mut sink)?;
            if rank == 0 {
                l.world_messages(&mut sink)?;
            }
            let mut eval = Vec::new();
            if l.eval_due() {
                let mine: Vec<usize> = (rank..l.val_data().episodes.len()).step_by(world).collect();
                for (i, r) in l.evaluate_val(&mine)? {
                    eval.push(pb::EpisodeResult { index: i as u32, json: serde_json::to_string(&r)? });
                }
            }
            let ckpt = if rank == 0 && l.checkpoint_due() { l.save_checkpoint()?.display().to_string() } else { String::new() };
            let hash = l.param_hash();
            let update = l.update;
            if let Value::Object(o) = &mut stats {
                o.insert("charts/preempted".into(), json!(u8::from(c.preempted)));
                o.insert("cluster/rank".into(), json!(rank));
            }
            tracing::info!("update {update}: parameter hash {hash:016x}");
            self.shared.state_update.store(update as i64, Ordering::SeqCst);
            self.report(a, update, stats, sink, eval, ckpt, hash)?;
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn report(&mut self, a: &pb::Assignment, update: u64, stats: Value, sink: BufferedSink, eval: Vec<pb::EpisodeResult>, checkpoint: String, hash: u64) -> Result<()> {
        let env_steps = self.learner.as_ref().map(|l| l.env_steps).unwrap_or(0);
        let r = pb::UpdateReport {
            worker_id: self.id(),
            generation: a.generation,
            rank: a.rank,
            update,
            stats_json: if stats.is_null() { String::new() } else { stats.to_string() },
            messages: sink.messages.into_iter().map(|(topic, v)| pb::MetricsMessage { topic, json: v.to_string() }).collect(),
            eval,
            checkpoint,
            param_hash: hash,
            env_steps,
        };
        if let Err(s) = self.rt.block_on(self.client.report_update(r)) {
            tracing::warn!("report of update {update}: {}", s.message());
        }
        Ok(())
    }

    /// The job is stopping: rank 0 of the last generation checkpoints.
    fn stopped(&mut self, s: &pb::Stop) -> Result<WorkerOutcome> {
        let a = self.shared.inbox().assignment.clone().map(|(_, a)| a);
        let (update, env_steps) = self.learner.as_ref().map(|l| (l.update, l.env_steps)).unwrap_or((0, 0));
        if let (true, Some(a)) = (s.checkpoint, a.as_ref())
            && a.rank == 0
        {
            let ckpt = match self.learner.as_ref() {
                Some(l) if l.update > 0 => l.save_checkpoint()?.display().to_string(),
                _ => String::new(),
            };
            let r = pb::UpdateReport { worker_id: self.id(), generation: a.generation, rank: 0, update, checkpoint: ckpt, env_steps, ..Default::default() };
            let _ = self.rt.block_on(self.client.report_update(r));
        }
        Ok(WorkerOutcome { update, env_steps, reason: s.reason.clone() })
    }

    fn eval_loop(&mut self) -> Result<WorkerOutcome> {
        let assets = AssetCache::new(self.spec.env.clone());
        let mut seen = 0;
        loop {
            let a = match self.next(seen)? {
                Next::Stop(s) => return Ok(WorkerOutcome { reason: s.reason, ..Default::default() }),
                Next::Assignment(k, a) => {
                    seen = k;
                    a
                }
            };
            let Some(t) = a.eval.clone() else { continue };
            let res = (|| -> Result<Vec<pb::EpisodeResult>> {
                let p = Path::new(&t.checkpoint);
                let ck = read_checkpoint(p)?;
                let (nets, _) = load_acting(&ck, p, &self.spec.train, &self.spec.env)?;
                let data = load_dataset(&assets, &self.spec.episodes, &t.episodes, 0.0, t.count as usize)?;
                let idx: Vec<usize> = t.indices.iter().map(|&i| i as usize).collect();
                let choice = if t.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
                let recs = run_episodes_at(&nets, &assets, &data, &idx, t.batch.max(1) as usize, choice, t.seed, &|| {})?;
                recs.into_iter().map(|(i, r)| Ok(pb::EpisodeResult { index: i as u32, json: serde_json::to_string(&r)? })).collect()
            })();
            let id = self.id();
            let report = match res {
                Ok(results) => pb::EvalReport { worker_id: id, generation: a.generation, results, error: String::new() },
                Err(e) => pb::EvalReport { worker_id: id, generation: a.generation, results: Vec::new(), error: format!("{e:#}") },
            };
            let _ = self.rt.block_on(self.client.report_eval(report));
        }
    }
}
