//! The coordinator's state: the workers it knows, the current generation,
//! the pending reports of each update, the metrics file, the job's phase.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Mutex;
use std::time::Instant;

use navthinker_env::{EpisodeRecord, Summary};
use navthinker_proto::pb;
use navthinker_runfiles::{MetricsWriter, TrainStats};
use serde_json::Value;
use tokio::sync::{Notify, mpsc};
use tonic::Status;

use crate::CoordinatorSpec;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Phase {
    Waiting,
    Running,
    Stopping,
    Done,
}

pub(crate) type EventTx = mpsc::Sender<Result<pb::Event, Status>>;

#[derive(Debug)]
pub(crate) struct Worker {
    pub(crate) name: String,
    pub(crate) ring_addr: String,
    pub(crate) last_seen: Instant,
    pub(crate) state_update: i64,
    pub(crate) tx: Option<EventTx>,
    pub(crate) alive: bool,
}

pub(crate) struct State {
    pub(crate) workers: BTreeMap<u64, Worker>,
    pub(crate) next_id: u64,
    pub(crate) generation: u64,
    pub(crate) members: Vec<u64>,
    /// Members done collecting, per (generation, update): each counted once.
    pub(crate) num_done: HashMap<(u64, u64), BTreeSet<u64>>,
    /// Eval jobs: the episodes each member of the current generation was given.
    pub(crate) eval_assigned: BTreeMap<u64, BTreeSet<u32>>,
    /// Reports of updates not merged yet.
    pub(crate) reports: BTreeMap<u64, Pending>,
    pub(crate) update: u64,
    pub(crate) env_steps: u64,
    pub(crate) steps_at_start: u64,
    pub(crate) t_start: Option<Instant>,
    pub(crate) metrics: Option<MetricsWriter>,
    pub(crate) checkpoints: Vec<String>,
    pub(crate) phase: Phase,
    pub(crate) resume: Option<String>,
    pub(crate) join_pending: bool,
    pub(crate) last_eval: Option<Summary>,
    /// The best held-out SR of this coordinator's evaluations and its update.
    pub(crate) best_eval: Option<(f64, u64)>,
    pub(crate) eval_results: BTreeMap<u32, EpisodeRecord>,
    pub(crate) interrupted: bool,
    pub(crate) requeue: bool,
    /// Stopping: rank 0's final report (and checkpoint) arrived.
    pub(crate) final_report: bool,
    pub(crate) last_merge: Option<Instant>,
    pub(crate) update_seconds: Vec<f64>,
    /// Updates merged by this coordinator, and those whose trajectory reward (TrajR) was not 0.
    pub(crate) merged_updates: u64,
    pub(crate) traj_reward_nonzero: u64,
    pub(crate) stop_deadline: Option<Instant>,
    pub(crate) idle_since: Option<Instant>,
    pub(crate) failed: Option<String>,
    /// Rollbacks so far (see `TrainStats::timeline`).
    pub(crate) timeline: u64,
    /// The ring faults of the current generation: who reported one, and how
    /// often each member was named as the peer that kept the ring from forming.
    pub(crate) ring_faults: RingFaults,
}

/// Who keeps a generation's ring from forming. A member that its
/// neighbours name and that reports no fault itself is not joining the
/// ring (it heartbeats, but its training is stuck): it is evicted. A worker
/// (by name) evicted [`MAX_RING_EVICTIONS`] times is refused when it
/// registers again, and after [`MAX_RING_FAILURES`] generations in a row
/// whose ring did not form the most-named member is evicted whatever it said.
#[derive(Debug, Default)]
pub(crate) struct RingFaults {
    pub(crate) reporters: BTreeSet<u64>,
    pub(crate) named: BTreeMap<u64, u32>,
    /// Generations in a row whose ring did not form (reset when an update merges).
    pub(crate) failures_in_row: u32,
    /// Evictions for ring faults, by worker name.
    pub(crate) evictions: BTreeMap<String, u32>,
}

pub(crate) const MAX_RING_EVICTIONS: u32 = 2;
pub(crate) const MAX_RING_FAILURES: u32 = 3;

/// The reports of one update: merged once every member of its generation
/// has reported or died.
pub(crate) struct Pending {
    pub(crate) generation: u64,
    pub(crate) world: usize,
    pub(crate) expected: Vec<u64>,
    pub(crate) reports: BTreeMap<u32, RankReport>,
}

/// One rank's report of a finished update, as the merge uses it.
pub(crate) struct RankReport {
    pub(crate) worker_id: u64,
    pub(crate) rank: u32,
    pub(crate) env_steps: u64,
    pub(crate) messages: Vec<pb::MetricsMessage>,
    pub(crate) done: pb::UpdateDone,
    /// `done.stats` as the rank reported it, the coordinator's fields cleared.
    pub(crate) stats: TrainStats,
}

pub(crate) struct Shared {
    pub(crate) spec: CoordinatorSpec,
    pub(crate) state: Mutex<State>,
    pub(crate) done: Notify,
}

pub(crate) fn lock(s: &Shared) -> std::sync::MutexGuard<'_, State> {
    s.state.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    pub(crate) fn send(&self, st: &mut State, id: u64, ev: pb::event::Kind) {
        if let Some(w) = st.workers.get_mut(&id)
            && let Some(tx) = &w.tx
            && tx.try_send(Ok(pb::Event { kind: Some(ev) })).is_err()
        {
            tracing::warn!("worker {id} ({}) does not take events: dropping it", w.name);
            w.tx = None;
            w.alive = false;
        }
    }

    pub(crate) fn log(&self, st: &mut State, topic: &str, msg: &Value) {
        if let Some(m) = st.metrics.as_mut()
            && let Err(e) = m.json(topic, msg)
        {
            tracing::error!("metrics: {e}");
        }
    }
}

impl State {
    /// A job's state before any worker registered: at `update` with
    /// `env_steps` (a resumed job's, from its checkpoint `resume`).
    pub(crate) fn new(
        metrics: Option<MetricsWriter>,
        resume: Option<String>,
        update: u64,
        env_steps: u64,
    ) -> State {
        State {
            workers: BTreeMap::new(),
            next_id: 1,
            generation: 0,
            members: Vec::new(),
            num_done: HashMap::new(),
            eval_assigned: BTreeMap::new(),
            reports: BTreeMap::new(),
            update,
            env_steps,
            steps_at_start: env_steps,
            t_start: None,
            metrics,
            checkpoints: resume.iter().cloned().collect(),
            phase: Phase::Waiting,
            resume,
            join_pending: false,
            last_eval: None,
            best_eval: None,
            eval_results: BTreeMap::new(),
            interrupted: false,
            requeue: false,
            final_report: false,
            last_merge: None,
            update_seconds: Vec::new(),
            merged_updates: 0,
            traj_reward_nonzero: 0,
            stop_deadline: None,
            idle_since: None,
            failed: None,
            timeline: 0,
            ring_faults: RingFaults::default(),
        }
    }

    /// The job fails: the checkpoint of its last update could not be written.
    pub(crate) fn final_checkpoint_failed(&mut self, update: u64, why: &str) {
        self.failed = Some(format!(
            "update {update}: the final checkpoint could not be written ({why}); {}",
            self.last_checkpoint_words()
        ));
    }

    /// "its last checkpoint is …" for the messages that end a job.
    pub(crate) fn last_checkpoint_words(&self) -> String {
        match self.checkpoints.last() {
            Some(p) => format!("its last checkpoint is {p}"),
            None => "it has no checkpoint".to_string(),
        }
    }

    /// Forget workers that left and that nothing waits for (not a member of
    /// the current generation, not expected in an update being collected):
    /// the registry stays as large as the live cluster under churn.
    pub(crate) fn prune_departed(&mut self) {
        let waited: BTreeSet<u64> = self
            .members
            .iter()
            .chain(self.reports.values().flat_map(|p| p.expected.iter()))
            .copied()
            .collect();
        self.workers.retain(|id, w| w.alive || waited.contains(id));
    }

    /// Whether `worker` holds `rank` in the current generation `generation`.
    pub(crate) fn is_member(&self, generation: u64, rank: u32, worker: u64) -> bool {
        generation == self.generation
            && self.members.get(rank as usize) == Some(&worker)
            && self.workers.get(&worker).is_some_and(|w| w.alive)
    }
}
