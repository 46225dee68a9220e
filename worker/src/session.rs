//! The worker's session with its coordinator: registration, heartbeats and
//! the event stream, in an async task that retries a lost coordinator for
//! `train.cluster.reconnect_s`; what it hears lands in an inbox the
//! training thread reads.

use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use navthinker_collective::RingAbort;
use navthinker_proto::{ErrorKind, error_kind, pb, request};

use crate::WorkerOptions;

#[derive(Default)]
pub(crate) struct Inbox {
    pub(crate) reply: Option<pb::RegisterReply>,
    /// The newest assignment and its key (see [`Shared::generation`]).
    pub(crate) assignment: Option<(u64, pb::Assignment)>,
    pub(crate) stop: Option<pb::Stop>,
    pub(crate) num_done: (u64, u64, u32),
    pub(crate) fatal: Option<String>,
}

/// What the event task and the training thread share.
pub(crate) struct Shared {
    pub(crate) inbox: Mutex<Inbox>,
    pub(crate) cv: Condvar,
    /// Key of the newest assignment: the registration session in the high
    /// bits, the coordinator's generation in the low 40 (a restarted
    /// coordinator counts generations from 1 again).
    pub(crate) generation: AtomicU64,
    /// Registrations so far.
    pub(crate) session: AtomicU64,
    pub(crate) stopping: AtomicBool,
    pub(crate) abort: Mutex<RingAbort>,
    pub(crate) worker_id: AtomicU64,
    pub(crate) state_update: AtomicI64,
    /// Signals received by the process.
    pub(crate) signals: Arc<AtomicBool>,
    /// The signal was SIGUSR1 (ask for a requeue).
    pub(crate) usr1: Arc<AtomicBool>,
    /// How long to keep trying to reach a lost coordinator, in milliseconds
    /// (the options' value until the job's `train.cluster.reconnect_s` is known).
    pub(crate) reconnect_ms: AtomicU64,
    /// The job's heartbeat timeout in milliseconds (from the registration
    /// reply; the default before the first): the deadline of every call, and
    /// how long the coordinator may leave heartbeats unanswered.
    pub(crate) heartbeat_timeout_ms: AtomicU64,
}

impl Shared {
    /// The deadline of a call to the coordinator.
    pub(crate) fn call_deadline(&self) -> Duration {
        Duration::from_millis(self.heartbeat_timeout_ms.load(Ordering::SeqCst).max(1000))
    }

    pub(crate) fn inbox(&self) -> std::sync::MutexGuard<'_, Inbox> {
        self.inbox.lock().unwrap_or_else(|p| p.into_inner())
    }
    pub(crate) fn abort_ring(&self) {
        self.abort.lock().unwrap_or_else(|p| p.into_inner()).abort();
    }
    /// Members done collecting `update` in the generation of assignment `key`.
    pub(crate) fn num_done(&self, key: u64, update: u64) -> u32 {
        let (k, u, c) = self.inbox().num_done;
        if k == key && u == update { c } else { 0 }
    }
}

pub(crate) async fn session(shared: Arc<Shared>, opts: WorkerOptions, ring_port: u16) {
    let mut lost_since: Option<Instant> = None;
    loop {
        let e = match run_session(&shared, &opts, ring_port).await {
            Ok(()) => return,
            Err(SessionEnd::Refused(why)) => {
                let mut ib = shared.inbox();
                ib.fatal = Some(why);
                shared.cv.notify_all();
                return;
            }
            Err(SessionEnd::Lost(e)) => e,
        };
        let t = *lost_since.get_or_insert_with(Instant::now);
        if shared.stopping.load(Ordering::SeqCst) {
            return;
        }
        let reconnect = Duration::from_millis(shared.reconnect_ms.load(Ordering::SeqCst));
        if t.elapsed() > reconnect {
            let mut ib = shared.inbox();
            ib.fatal = Some(format!(
                "lost the coordinator at {} for {reconnect:?}: {e}",
                opts.coordinator
            ));
            shared.cv.notify_all();
            return;
        }
        // Whatever ring was in flight belongs to a coordinator that is gone.
        shared.abort_ring();
        tracing::warn!("coordinator: {e}; retrying");
        tokio::time::sleep(Duration::from_millis(500)).await;
        lost_since = None;
    }
}

/// Why a session with the coordinator ended.
#[derive(Debug)]
enum SessionEnd {
    /// A refusal the worker cannot get past by retrying (the protocol
    /// version, the token, a job that is over).
    Refused(String),
    /// The coordinator was lost (a connection, a call, the event stream,
    /// heartbeats unanswered): tried again for `train.cluster.reconnect_s`.
    Lost(String),
}

/// One session: register, then hold the event stream open (with
/// heartbeats beside it) until it ends.
async fn run_session(
    shared: &Arc<Shared>,
    opts: &WorkerOptions,
    ring_port: u16,
) -> Result<(), SessionEnd> {
    let (mut client, reply) = register(shared, opts, ring_port).await?;
    let id = reply.worker_id;
    shared.worker_id.store(id, Ordering::SeqCst);
    let session = shared.session.fetch_add(1, Ordering::SeqCst) + 1;
    let hb = Duration::from_millis(u64::from(reply.heartbeat_interval_ms.max(50)));
    if reply.heartbeat_timeout_ms > 0 {
        shared.heartbeat_timeout_ms.store(u64::from(reply.heartbeat_timeout_ms), Ordering::SeqCst);
    }
    {
        let mut ib = shared.inbox();
        ib.reply = Some(reply);
        shared.cv.notify_all();
    }
    // The event stream is open for the worker's life: no deadline on it.
    let mut stream = client
        .events(pb::EventsRequest { worker_id: id })
        .await
        .map_err(|s| SessionEnd::Lost(format!("events: {}", s.message())))?
        .into_inner();
    let (heart, mut lost) = heartbeats(client.clone(), id, hb, shared.call_deadline());
    let res = loop {
        let next = tokio::select! {
            why = &mut lost => break Err(SessionEnd::Lost(why.unwrap_or_else(|_| "the heartbeat stopped".into()))),
            m = stream.message() => m,
        };
        match next {
            Ok(Some(ev)) => event(shared, session, ev),
            Ok(None) => {
                break Err(SessionEnd::Lost("the coordinator closed the event stream".into()));
            }
            Err(s) => break Err(SessionEnd::Lost(format!("event stream: {}", s.message()))),
        }
    };
    heart.abort();
    res
}

/// Connect and register: the client and the coordinator's reply.
async fn register(
    shared: &Arc<Shared>,
    opts: &WorkerOptions,
    ring_port: u16,
) -> Result<(navthinker_proto::Client, pb::RegisterReply), SessionEnd> {
    let mut client =
        navthinker_proto::connect_with(&opts.coordinator, opts.token.clone(), opts.tls.as_ref())
            .await
            .map_err(|e| SessionEnd::Lost(format!("connecting to {}: {e}", opts.coordinator)))?;
    let req = pb::RegisterRequest {
        protocol_version: navthinker_proto::PROTOCOL_VERSION,
        name: opts.name.clone(),
        ring_port: u32::from(ring_port),
        ring_host: opts.ring_host.clone(),
        state_update: shared.state_update.load(Ordering::SeqCst),
    };
    match client.register(request(req, shared.call_deadline())).await {
        Ok(r) => Ok((client, r.into_inner())),
        Err(s) => Err(match error_kind(&s) {
            Some(ErrorKind::ProtocolVersion | ErrorKind::Unauthenticated | ErrorKind::Invalid) => {
                SessionEnd::Refused(format!(
                    "the coordinator refused to register this worker: {}",
                    s.message()
                ))
            }
            Some(ErrorKind::JobOver) => SessionEnd::Refused("the job is over".into()),
            _ => SessionEnd::Lost(format!("register: {}", s.message())),
        }),
    }
}

/// Heartbeats every `hb` beside the event stream. A coordinator that stops
/// answering (hung, SIGSTOPped, its machine gone without closing the
/// connection) is noticed here: no heartbeat answered for `timeout` (the
/// job's heartbeat timeout) sends why on the returned channel.
fn heartbeats(
    mut client: navthinker_proto::Client,
    id: u64,
    hb: Duration,
    timeout: Duration,
) -> (tokio::task::JoinHandle<()>, tokio::sync::oneshot::Receiver<String>) {
    let (lost_tx, lost) = tokio::sync::oneshot::channel::<String>();
    let heart = tokio::spawn(async move {
        let mut answered = Instant::now();
        loop {
            tokio::time::sleep(hb).await;
            match client.heartbeat(request(pb::HeartbeatRequest { worker_id: id }, timeout)).await {
                Ok(r) if !r.get_ref().known => {
                    let _ = lost_tx.send("the coordinator no longer counts this worker".into());
                    return;
                }
                Ok(_) => answered = Instant::now(),
                Err(_) if answered.elapsed() >= timeout => {
                    let _ = lost_tx.send(format!(
                        "the coordinator did not answer a heartbeat for {timeout:?}"
                    ));
                    return;
                }
                Err(_) => {}
            }
        }
    });
    (heart, lost)
}

/// One pushed event into the inbox the training thread reads.
fn event(shared: &Arc<Shared>, session: u64, ev: pb::Event) {
    match ev.kind {
        Some(pb::event::Kind::Assignment(a)) => {
            tracing::info!(
                "generation {}: rank {} of {}, {} scenes",
                a.generation,
                a.rank,
                a.world,
                a.scenes.len()
            );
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
    }
}
