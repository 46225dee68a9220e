//! The NavThinker coordinator: membership (register, heartbeat, death after
//! a timeout), generations (every membership change re-issues ranks, world
//! size, ring order and scene shards), the DD-PPO rollout counter pushed to
//! the workers, the merge of the workers' reports into `metrics.mcap`, the
//! checkpoint registry, and evaluation jobs. The protocol is the `proto`
//! crate's; gradients never pass through here (the workers' ring is peer to
//! peer). It compiles no ML code: its inputs are the protocol, the run
//! files (`runfiles`) and the simulator's episode records (`env`).

mod generations;
mod lifecycle;
mod merge;
mod reports;
mod service;
mod shards;
mod spec;
mod state;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use navthinker_env::{EpisodeRecord, Summary};
use navthinker_proto::pb::coordinator_server::CoordinatorServer;
use navthinker_proto::{JobKind, MAX_MESSAGE_BYTES, TokenCheck, pb};
use navthinker_runfiles::{MetricsWriter, ResumeRecord, read_checkpoint};
use tokio::sync::Notify;
use tonic::service::interceptor::InterceptedService;

use service::Service;
pub use shards::deal_scenes;
pub use spec::{CoordinatorSpec, EvalRequest, Timing, resume_point, start_point};
use state::{Phase, Shared, State, lock};

/// Errors of the coordinator's own inputs and files.
#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    #[error("listening on {0} (not loopback) needs a token: --token-file FILE or NAVTHINKER_TOKEN")]
    TokenNeeded(SocketAddr),
    #[error("the job needs at least one worker")]
    NoWorkers,
    #[error("the run is already at update {update} of {updates}: raise --updates to continue it")]
    AlreadyDone { update: u64, updates: u64 },
    #[error("{}: no readable checkpoint to resume from", .0.display())]
    NothingToResume(PathBuf),
    #[error(
        "{}: the run directory already has checkpoints: use --resume to continue it, or another --run-dir",
        .0.display()
    )]
    HasCheckpoints(PathBuf),
    #[error("the TLS certificate or key: {0}")]
    Tls(#[source] tonic::transport::Error),
    #[error(transparent)]
    Runs(#[from] navthinker_runfiles::RunsError),
    #[error("gRPC server: {0}")]
    Serve(#[source] std::io::Error),
}

/// What the job is.
#[derive(Debug, Clone)]
pub enum Job {
    /// Train for `updates` updates; `val_episodes` is the size of the periodic evaluation.
    Train { updates: u64, val_episodes: usize },
    /// Run every episode of a file once with a checkpoint's networks.
    Eval { task: pb::EvalTask, episodes: usize },
}

impl Job {
    pub fn kind(&self) -> JobKind {
        match self {
            Job::Train { .. } => JobKind::Train,
            Job::Eval { .. } => JobKind::Eval,
        }
    }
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
    /// Updates this coordinator merged, and those whose trajectory reward (TrajR) was not 0.
    pub merged_updates: u64,
    pub traj_reward_nonzero: u64,
}

/// Whether `addr` only accepts connections from this machine.
pub fn is_loopback(addr: &SocketAddr) -> bool {
    addr.ip().is_loopback()
}

/// Run a job on `listener` until it is finished, failed, or `stop` fires
/// (then the workers are told to checkpoint and stop first; `requeue` set
/// at that moment marks the stop as one for a requeue).
pub async fn serve(
    spec: CoordinatorSpec,
    listener: tokio::net::TcpListener,
    stop: Arc<Notify>,
    requeue: Arc<std::sync::atomic::AtomicBool>,
) -> Result<Outcome, CoordinatorError> {
    let addr = listener.local_addr().map_err(CoordinatorError::Serve)?;
    let state = initial_state(&spec, &addr)?;
    let shared = Arc::new(Shared { state: Mutex::new(state), spec, done: Notify::new() });
    let (server, server_done) = start_server(&shared, listener)?;
    let watchdog = tokio::spawn(watchdog(shared.clone()));
    tokio::select! {
        _ = shared.done.notified() => {}
        _ = stop.notified() => {
            let wait = {
                let mut st = lock(&shared);
                let requeue = requeue.load(std::sync::atomic::Ordering::SeqCst);
                shared.stop(&mut st, if requeue { "signal (SIGUSR1: requeue)" } else { "signal" }, requeue);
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
    server_done.notify_one();
    watchdog.abort();
    let _ = server.await;
    let mut st = lock(&shared);
    if let Some(m) = st.metrics.take() {
        m.finish()?;
    }
    Ok(st.outcome())
}

/// The job's state before any worker came: its metrics file (training),
/// where a resumed job is. A spec that cannot run is refused here.
fn initial_state(spec: &CoordinatorSpec, addr: &SocketAddr) -> Result<State, CoordinatorError> {
    if spec.token.is_none() && !is_loopback(addr) {
        return Err(CoordinatorError::TokenNeeded(*addr));
    }
    if spec.expected_workers == 0 {
        return Err(CoordinatorError::NoWorkers);
    }
    let (update, env_steps) = match &spec.resume {
        Some((p, u)) => (*u, ResumeRecord::of(&read_checkpoint(p)?, p)?.env_steps),
        None => (0, 0),
    };
    if let Job::Train { updates, .. } = spec.job
        && update >= updates
    {
        return Err(CoordinatorError::AlreadyDone { update, updates });
    }
    let metrics = match &spec.job {
        Job::Train { .. } => {
            let dir = &spec.run_dir;
            std::fs::create_dir_all(dir).map_err(|e| navthinker_runfiles::RunsError::io(dir, e))?;
            let keep = spec.resume.as_ref().map(|(_, u)| *u);
            Some(MetricsWriter::create(&dir.join("metrics.mcap"), keep)?)
        }
        Job::Eval { .. } => None,
    };
    let resume = spec.resume.as_ref().map(|(p, _)| p.display().to_string());
    Ok(State::new(metrics, resume, update, env_steps))
}

/// The gRPC server on `listener` (TLS when the spec has it, the token
/// checked on every call); it runs until the returned `Notify` fires.
#[allow(clippy::type_complexity)]
fn start_server(
    shared: &Arc<Shared>,
    listener: tokio::net::TcpListener,
) -> Result<
    (tokio::task::JoinHandle<Result<(), tonic::transport::Error>>, Arc<Notify>),
    CoordinatorError,
> {
    let svc = CoordinatorServer::new(Service(shared.clone()))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let svc = InterceptedService::new(svc, TokenCheck(shared.spec.token.clone()));
    // Nagle off on every accepted connection (tonic's builder setting covers only listeners it
    // binds itself): a small reply must not wait for the worker's delayed ACK.
    let incoming = tokio_stream::StreamExt::map(
        tokio_stream::wrappers::TcpListenerStream::new(listener),
        |s| {
            if let Ok(s) = &s {
                let _ = s.set_nodelay(true);
            }
            s
        },
    );
    let done = Arc::new(Notify::new());
    let d2 = done.clone();
    let mut builder = tonic::transport::Server::builder();
    if let Some(t) = &shared.spec.tls {
        builder = builder.tls_config(t.config()).map_err(CoordinatorError::Tls)?;
    }
    let server = tokio::spawn(async move {
        builder
            .initial_stream_window_size(Some(4 << 20))
            .initial_connection_window_size(Some(8 << 20))
            .add_service(svc)
            .serve_with_incoming_shutdown(incoming, async move { d2.notified().await })
            .await
    });
    Ok((server, done))
}

/// Every 250 ms until the job is done: heartbeat deaths, the stop
/// deadline, idleness.
async fn watchdog(sh: Arc<Shared>) {
    let tick = Duration::from_millis(250);
    let mut last_tick = Instant::now();
    loop {
        tokio::time::sleep(tick).await;
        // A tick far behind its time (this process was paused, or starved): the
        // workers' silence is ours, not theirs. Count their time from now.
        let late = last_tick.elapsed() > (sh.spec.heartbeat_timeout / 2).max(tick * 8);
        last_tick = Instant::now();
        let Some(dead) = sh.watch(late) else { break };
        for id in dead {
            sh.mark_dead(id, "no heartbeat within the timeout");
        }
    }
}

impl Shared {
    /// One watchdog tick: the workers whose heartbeats stopped, or `None`
    /// once the job is done (finished, past its stop deadline, or idle).
    fn watch(&self, late: bool) -> Option<Vec<u64>> {
        let mut st = lock(self);
        if late {
            tracing::warn!(
                "the watchdog ran late (this process was paused?): heartbeats are counted from now, nobody is evicted for it"
            );
            st.workers.values_mut().filter(|w| w.alive).for_each(|w| w.last_seen = Instant::now());
        }
        st.prune_departed();
        if st.phase == Phase::Done {
            return None;
        }
        if st.stop_deadline.is_some_and(|d| Instant::now() > d) {
            tracing::error!("no checkpoint arrived after the stop: giving up waiting");
            st.phase = Phase::Done;
            self.done.notify_one();
            return None;
        }
        if st.idle_since.is_some_and(|t| t.elapsed() > self.spec.idle_timeout) {
            st.failed = Some(format!("no workers for {:?}", self.spec.idle_timeout));
            st.phase = Phase::Done;
            self.done.notify_one();
            return None;
        }
        let timeout = self.spec.heartbeat_timeout;
        Some(
            st.workers
                .iter()
                .filter(|(_, w)| w.alive && w.last_seen.elapsed() > timeout)
                .map(|(&id, _)| id)
                .collect(),
        )
    }
}

impl State {
    fn outcome(&self) -> Outcome {
        Outcome {
            updates: self.update,
            env_steps: self.env_steps,
            interrupted: self.interrupted,
            generations: self.generation,
            last_checkpoint: self.checkpoints.last().cloned(),
            last_eval: self.last_eval,
            records: self.eval_results.values().cloned().collect(),
            failed: self.failed.clone(),
            requeue: self.requeue,
            update_seconds: self.update_seconds.clone(),
            merged_updates: self.merged_updates,
            traj_reward_nonzero: self.traj_reward_nonzero,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use navthinker_proto::PROTOCOL_VERSION;
    use std::collections::BTreeMap;

    /// A running eval-job coordinator on a free loopback port (eval jobs write no files).
    fn serve_eval(rt: &tokio::runtime::Runtime, token: Option<&str>) -> (String, Arc<Notify>) {
        serve_eval_with(rt, token, 1, Duration::from_secs(10), Duration::from_secs(1))
    }

    /// [`serve_eval`] waiting for `expected` workers, with these heartbeat settings.
    fn serve_eval_with(
        rt: &tokio::runtime::Runtime,
        token: Option<&str>,
        expected: usize,
        heartbeat_timeout: Duration,
        heartbeat_interval: Duration,
    ) -> (String, Arc<Notify>) {
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).expect("bind");
        let addr = listener.local_addr().expect("addr").to_string();
        let spec = CoordinatorSpec {
            config_toml: String::new(),
            run_dir: std::env::temp_dir(),
            job: Job::Eval { task: pb::EvalTask::default(), episodes: 1 },
            expected_workers: expected,
            heartbeat_timeout,
            heartbeat_interval,
            scenes: Vec::new(),
            token: token.map(str::to_string),
            tls: None,
            resume: None,
            idle_timeout: Duration::from_secs(60),
        };
        let stop = Arc::new(Notify::new());
        let s2 = stop.clone();
        rt.spawn(async move {
            serve(spec, listener, s2, Arc::new(std::sync::atomic::AtomicBool::new(false))).await
        });
        (addr, stop)
    }

    /// A report of the end of `update` from `worker` as `rank` of
    /// `generation` (with stats, or, without, a warm-up's end), carrying
    /// `episodes` training episodes.
    fn report(
        worker: u64,
        generation: u64,
        rank: u32,
        update: u64,
        stats: bool,
        episodes: usize,
    ) -> pb::UpdateReport {
        use pb::update_report::Intent;
        let intent = if stats {
            let stats =
                pb::TrainStats { update, env_step: 16 * update, policy: 0.5, ..Default::default() };
            Intent::Done(pb::UpdateDone { stats: Some(stats), ..Default::default() })
        } else {
            Intent::Warmup(pb::WarmupDone {})
        };
        let episode = pb::TrainEpisode { update, ..Default::default() };
        pb::UpdateReport {
            worker_id: worker,
            generation,
            rank,
            update,
            messages: vec![pb::Metric::Episode(episode).into(); episodes],
            env_steps: 16 * update,
            intent: Some(intent),
        }
    }

    /// Nothing is merged that the coordinator did not ask for: reports from a
    /// registered worker that is not a member, for another rank, for an
    /// invented generation or a far update; reports without an intent or an
    /// update's without its stats; rollout counts from outside the
    /// membership. The member's own report merges.
    #[test]
    fn only_the_membership_reports() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("runtime");
        let dir = std::env::temp_dir()
            .join(format!("navthinker-coordinator-trust-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).expect("bind");
        let addr = listener.local_addr().expect("addr").to_string();
        let spec = CoordinatorSpec {
            config_toml: String::new(),
            run_dir: dir.clone(),
            job: Job::Train { updates: 1, val_episodes: 0 },
            expected_workers: 1,
            heartbeat_timeout: Duration::from_secs(30),
            heartbeat_interval: Duration::from_secs(1),
            scenes: vec![("hm3d-like/train/0".into(), 1)],
            token: None,
            tls: None,
            resume: None,
            idle_timeout: Duration::from_secs(60),
        };
        let job = rt.spawn(async move {
            serve(
                spec,
                listener,
                Arc::new(Notify::new()),
                Arc::new(std::sync::atomic::AtomicBool::new(false)),
            )
            .await
        });
        rt.block_on(async {
            let mut c = navthinker_proto::connect(&addr, None).await.expect("connect");
            let member = c
                .register(register(PROTOCOL_VERSION))
                .await
                .expect("register")
                .into_inner()
                .worker_id;
            let mut events = c
                .events(pb::EventsRequest { worker_id: member })
                .await
                .expect("events")
                .into_inner();
            let Some(pb::event::Kind::Assignment(a)) =
                events.message().await.expect("event").and_then(|e| e.kind)
            else {
                panic!("no assignment")
            };
            assert_eq!((a.generation, a.rank, a.world), (1, 0, 1));
            let outsider = c
                .register(register(PROTOCOL_VERSION))
                .await
                .expect("register")
                .into_inner()
                .worker_id;
            for (what, r, code) in [
                ("an outsider", report(outsider, 1, 0, 1, true, 0), tonic::Code::PermissionDenied),
                ("another rank", report(member, 1, 1, 1, true, 0), tonic::Code::PermissionDenied),
                (
                    "an invented generation",
                    report(member, 7, 0, 1, true, 0),
                    tonic::Code::PermissionDenied,
                ),
                (
                    "a far update",
                    report(member, 1, 0, 1_000_000_000_000, true, 0),
                    tonic::Code::InvalidArgument,
                ),
                (
                    "an outsider's messages",
                    report(outsider, 1, 0, 0, false, 1),
                    tonic::Code::PermissionDenied,
                ),
                (
                    "a report without an intent",
                    pb::UpdateReport { intent: None, ..report(member, 1, 0, 1, true, 1) },
                    tonic::Code::InvalidArgument,
                ),
                (
                    "an update without its statistics",
                    pb::UpdateReport {
                        intent: Some(pb::update_report::Intent::Done(pb::UpdateDone::default())),
                        ..report(member, 1, 0, 1, true, 1)
                    },
                    tonic::Code::InvalidArgument,
                ),
            ] {
                let e = c.report_update(r).await.expect_err(what);
                assert_eq!(e.code(), code, "{what}: {}", e.message());
                assert!(navthinker_proto::error_kind(&e).is_some(), "{what}: a typed refusal");
            }
            let e = c
                .rollout_done(pb::RolloutDoneRequest {
                    worker_id: outsider,
                    generation: 1,
                    update: 1,
                    steps: 8,
                    preempted: false,
                })
                .await
                .expect_err("outsider's count");
            assert_eq!(
                navthinker_proto::error_kind(&e),
                Some(navthinker_proto::ErrorKind::NotMember)
            );
            // The member's report merges, and its message with it; an empty message is dropped.
            let mut r = report(member, 1, 0, 1, true, 1);
            r.messages.push(pb::MetricsMessage { payload: None });
            c.report_update(r).await.expect("the member's report");
            drop(events);
        });
        let out = rt.block_on(job).expect("join").expect("serve");
        assert_eq!((out.updates, out.env_steps), (1, 16));
        let bytes = std::fs::read(dir.join("metrics.mcap")).expect("metrics");
        let mut topics: BTreeMap<String, Vec<serde_json::Value>> = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).expect("mcap") {
            let m = m.expect("message");
            topics
                .entry(m.channel.topic.clone())
                .or_default()
                .push(serde_json::from_slice(&m.data).expect("json"));
        }
        let stats = &topics["/train/stats"];
        assert_eq!(stats.len(), 1, "{stats:?}");
        assert_eq!(
            (
                stats[0]["update"].as_u64(),
                stats[0]["losses/policy"].as_f64(),
                stats[0]["cluster/world"].as_u64()
            ),
            (Some(1), Some(0.5), Some(1))
        );
        assert_eq!(topics.get("/train/episodes").map(Vec::len), Some(1));
        assert_eq!(topics["/train/episodes"][0]["update"].as_u64(), Some(1));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Workers that register and vanish are forgotten once they are declared
    /// gone: under churn the registry stays as large as the live cluster.
    #[test]
    fn departed_workers_leave_the_registry() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("runtime");
        let (addr, _stop) = serve_eval_with(
            &rt,
            None,
            1000,
            Duration::from_millis(500),
            Duration::from_millis(100),
        );
        rt.block_on(async {
            let mut c = navthinker_proto::connect(&addr, None).await.expect("connect");
            for _ in 0..40 {
                c.register(register(PROTOCOL_VERSION)).await.expect("register");
            }
            assert_eq!(
                c.status(pb::StatusRequest {}).await.expect("status").into_inner().registered,
                40
            );
            let deadline = Instant::now() + Duration::from_secs(10);
            loop {
                let n =
                    c.status(pb::StatusRequest {}).await.expect("status").into_inner().registered;
                if n == 0 {
                    break;
                }
                assert!(Instant::now() < deadline, "{n} departed workers still registered");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        });
    }

    fn register(version: u32) -> pb::RegisterRequest {
        pb::RegisterRequest {
            protocol_version: version,
            name: "t".into(),
            ring_port: 1,
            ring_host: "127.0.0.1".into(),
            state_update: -1,
        }
    }

    #[test]
    fn another_protocol_version_or_token_is_refused_by_name() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("runtime");
        let (addr, _stop) = serve_eval(&rt, Some("sesame"));
        rt.block_on(async {
            let mut ok =
                navthinker_proto::connect(&addr, Some("sesame".into())).await.expect("connect");
            let e = ok.register(register(PROTOCOL_VERSION + 1)).await.expect_err("other version");
            assert_eq!(e.code(), tonic::Code::FailedPrecondition);
            assert!(
                e.message().contains(&format!("protocol {}", PROTOCOL_VERSION + 1))
                    && e.message().contains(&format!("protocol {PROTOCOL_VERSION}")),
                "{}",
                e.message()
            );
            let r =
                ok.register(register(PROTOCOL_VERSION)).await.expect("same version").into_inner();
            assert_eq!((r.job(), r.protocol_version), (JobKind::Eval, PROTOCOL_VERSION));
            assert_eq!(
                navthinker_proto::error_kind(&e),
                Some(navthinker_proto::ErrorKind::ProtocolVersion)
            );
            for bad in [None, Some("open".to_string())] {
                let mut c = navthinker_proto::connect(&addr, bad).await.expect("connect");
                let e = c.status(pb::StatusRequest {}).await.expect_err("no or wrong token");
                assert_eq!(e.code(), tonic::Code::Unauthenticated);
            }
            let s = ok.status(pb::StatusRequest {}).await.expect("status").into_inner();
            assert_eq!((s.job(), s.state()), (JobKind::Eval, navthinker_proto::JobState::Waiting));
        });
    }
}
