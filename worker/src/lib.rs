//! The NavThinker worker process: registers with the coordinator, receives
//! its rank, world, peers and scene shard, builds its environments over the
//! shard, collects rollouts with world-model lookahead, ends them early by
//! DD-PPO's preemption rule, all-reduces gradients with its peers over the
//! ring, steps the same optimizer, and reports each update. Rank 0 writes
//! checkpoints. Every membership change (a new generation) abandons the
//! rollout or all-reduce in flight and starts again from the newest state a
//! member holds, or from the newest checkpoint when none holds a usable one.
//!
//! The training step is the `train` crate's, the same the single-process
//! driver calls; this crate adds the processes around it: the session
//! with the coordinator ([`session`]), the ring and the state sync of a
//! generation ([`generation`]), the train and eval loops, and (feature
//! `faults`) the fault tests' knobs.

mod error;
mod eval_loop;
#[cfg(feature = "faults")]
mod faults;
mod generation;
mod progress;
mod session;
mod train_loop;

use error::Result;
pub use error::WorkerError;

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

use navthinker_collective::RingAbort;
use navthinker_proto::{Client, JobKind, pb, request};
use navthinker_train::{AppConfig, ClusterConfig, Rank};

use session::{Inbox, Shared, session};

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
    /// How long to keep trying to reach a lost coordinator before the job's
    /// configuration (its `train.cluster.reconnect_s`) is known.
    pub reconnect: Duration,
    /// Check the coordinator's certificate and talk TLS (the coordinator serves TLS).
    pub tls: Option<navthinker_proto::ClientTls>,
    /// Fault injection for the tests (acted on only with the `faults` feature).
    pub faults: Faults,
    /// The build this worker runs (recorded in the checkpoints it writes).
    pub build: navthinker_runfiles::BuildInfo,
    /// This machine's paths over the job's configuration (`--scene-dir`).
    pub local: navthinker_train::ConfigLayers,
}

/// Test knobs: what a fault test does to a worker.
#[derive(Debug, Clone, Default)]
pub struct Faults {
    /// Every environment step takes this many times as long (1 or less: normal).
    pub slowdown: f32,
    /// SIGKILL this process at update `.0`, in the middle of the rollout or
    /// in the middle of the gradient all-reduce.
    pub die_at: Option<(u64, DieAt)>,
    /// From this update on, this worker's every gradient goes into the
    /// all-reduce as NaN (one rank's diverged loss).
    pub nan_from: Option<u64>,
    /// Never join a ring (while heartbeating: a worker whose training is stuck).
    pub no_ring: bool,
}

/// Whether this build acts on [`Faults`] (the `faults` feature).
pub const FAULTS: bool = cfg!(feature = "faults");

/// Where the `die_at` test knob strikes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DieAt {
    Rollout,
    AllReduce,
}

/// How a worker ended.
#[derive(Debug, Clone, Default)]
pub struct WorkerOutcome {
    pub update: u64,
    pub env_steps: u64,
    pub reason: String,
}

/// Run a worker until its job ends. `signals` is set when the process got
/// SIGINT/SIGTERM/SIGUSR1: the worker then asks the coordinator to stop the
/// job (for a requeue when `usr1` is set too).
pub fn run(
    opts: WorkerOptions,
    signals: Arc<AtomicBool>,
    usr1: Arc<AtomicBool>,
) -> Result<WorkerOutcome> {
    let bind = |e| WorkerError::io(format!("binding the ring listener on {}", opts.ring_bind), e);
    let listener = TcpListener::bind(&opts.ring_bind).map_err(bind)?;
    let ring_port = listener.local_addr().map_err(bind)?.port();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| WorkerError::io("starting the async runtime", e))?;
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
        reconnect_ms: AtomicU64::new(opts.reconnect.as_millis() as u64),
        // Until the job's configuration is known: the default train.cluster.heartbeat_timeout_s.
        heartbeat_timeout_ms: AtomicU64::new(
            (ClusterConfig::default().heartbeat_timeout_s * 1000.0) as u64,
        ),
    });
    let session_task = rt.spawn(session(shared.clone(), opts.clone(), ring_port));
    let mut client = rt
        .block_on(navthinker_proto::connect_with(
            &opts.coordinator,
            opts.token.clone(),
            opts.tls.as_ref(),
        ))
        .map_err(|source| WorkerError::Connect { addr: opts.coordinator.clone(), source })?;
    // Wait for the registration.
    let reply = {
        let mut ib = shared.inbox();
        loop {
            if let Some(r) = ib.reply.clone() {
                break r;
            }
            if let Some(f) = ib.fatal.clone() {
                return Err(WorkerError::Ended(f));
            }
            ib = shared
                .cv
                .wait_timeout(ib, Duration::from_millis(200))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    };
    let run_dir = PathBuf::from(&reply.run_dir);
    let cfg = opts.local.stored(&reply.config_toml, "the coordinator's configuration")?;
    shared.reconnect_ms.store((cfg.train.cluster.reconnect_s * 1000.0) as u64, Ordering::SeqCst);
    let mut w = WorkerJob {
        shared: shared.clone(),
        opts: opts.clone(),
        cfg: Arc::new(cfg),
        config_toml: reply.config_toml.as_str().into(),
        run_dir,
        listener,
        rt: &rt,
        client: &mut client,
        rank_state: None,
        usable: false,
        stop_sent: false,
    };
    let out = if reply.job() == JobKind::Eval { w.eval_loop() } else { w.train_loop() };
    shared.stopping.store(true, Ordering::SeqCst);
    session_task.abort();
    rt.shutdown_timeout(Duration::from_secs(1));
    out
}

/// A worker's part in one job: its session with the coordinator, its ring
/// listener, and the training state (`Rank`) it holds across generations.
pub(crate) struct WorkerJob<'a> {
    shared: Arc<Shared>,
    opts: WorkerOptions,
    cfg: Arc<AppConfig>,
    config_toml: Arc<str>,
    run_dir: PathBuf,
    listener: TcpListener,
    rt: &'a tokio::runtime::Runtime,
    client: &'a mut Client,
    rank_state: Option<Rank>,
    /// Whether `rank_state` holds a state the run can continue from (not a fresh
    /// one, not one a fault hit inside an optimizer step).
    usable: bool,
    stop_sent: bool,
}

/// What the coordinator tells the training thread next.
pub(crate) enum Order {
    Assignment(u64, pb::Assignment),
    Stop(pb::Stop),
}

impl WorkerJob<'_> {
    pub(crate) fn id(&self) -> u64 {
        self.shared.worker_id.load(Ordering::SeqCst)
    }

    /// Forward a signal to the coordinator once.
    pub(crate) fn forward_signal(&mut self) {
        if !self.stop_sent && self.shared.signals.load(Ordering::SeqCst) {
            self.stop_sent = true;
            let id = self.id();
            let requeue = self.shared.usr1.load(Ordering::SeqCst);
            let reason = if requeue { "SIGUSR1" } else { "signal" };
            let _ = self.rt.block_on(self.client.request_stop(request(
                pb::StopRequest { worker_id: id, reason: reason.into(), requeue, failed: false },
                self.shared.call_deadline(),
            )));
        }
    }

    /// Block until an assignment with a key above `seen`, or a stop.
    pub(crate) fn next(&mut self, seen: u64) -> Result<Order> {
        loop {
            self.forward_signal();
            let mut ib = self.shared.inbox();
            if let Some(s) = ib.stop.clone() {
                return Ok(Order::Stop(s));
            }
            if let Some(f) = ib.fatal.clone() {
                return Err(WorkerError::Ended(f));
            }
            if let Some((k, a)) = ib.assignment.as_ref().filter(|(k, _)| *k > seen) {
                return Ok(Order::Assignment(*k, a.clone()));
            }
            ib = self
                .shared
                .cv
                .wait_timeout(ib, Duration::from_millis(200))
                .unwrap_or_else(|p| p.into_inner())
                .0;
            drop(ib);
        }
    }

    pub(crate) fn fault(
        &mut self,
        key: u64,
        generation: u64,
        error: &str,
        usable: bool,
        suspect_rank: Option<u32>,
    ) {
        if !usable {
            // Half an optimizer step: this state must come from a peer or a checkpoint.
            self.rank_state = None;
            self.usable = false;
        }
        let state_update = if self.usable {
            self.rank_state.as_ref().map(|t| t.learner.update as i64).unwrap_or(-1)
        } else {
            -1
        };
        self.shared.state_update.store(state_update, Ordering::SeqCst);
        if self.shared.stopping.load(Ordering::SeqCst)
            || self.shared.generation.load(Ordering::SeqCst) != key
        {
            return;
        }
        tracing::warn!("generation {generation}: {error}");
        let id = self.id();
        let _ = self.rt.block_on(self.client.report_fault(request(
            pb::FaultReport {
                worker_id: id,
                generation,
                error: error.to_string(),
                state_update,
                suspect_rank,
            },
            self.shared.call_deadline(),
        )));
    }
}
