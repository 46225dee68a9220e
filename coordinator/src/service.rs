//! The rpc bodies of the coordinator service (the contract is the
//! `.proto` in the `proto` crate; the token is checked by its interceptor
//! before any body runs).

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use navthinker_proto::pb::coordinator_server::Coordinator;
use navthinker_proto::{ErrorKind, JobState, PROTOCOL_VERSION, error, pb};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tonic::{Code, Request, Response, Status};

use crate::Job;
use crate::reports::Sender;
use crate::state::{MAX_RING_EVICTIONS, Phase, Shared, Worker, lock};

pub(crate) struct Service(pub(crate) Arc<Shared>);

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::Event, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for Service {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        let remote = req.remote_addr();
        let r = req.into_inner();
        if r.protocol_version != PROTOCOL_VERSION {
            let msg = format!(
                "worker speaks protocol {}, this coordinator speaks protocol {PROTOCOL_VERSION}",
                r.protocol_version
            );
            return Err(error(ErrorKind::ProtocolVersion, Code::FailedPrecondition, msg));
        }
        if r.ring_port == 0 {
            return Err(error(ErrorKind::Invalid, Code::InvalidArgument, "ring_port must be set"));
        }
        let host = if r.ring_host.is_empty() {
            remote.map(|a| a.ip().to_string()).ok_or_else(|| {
                error(
                    ErrorKind::Invalid,
                    Code::InvalidArgument,
                    "ring_host is empty and the caller's address is unknown",
                )
            })?
        } else {
            r.ring_host.clone()
        };
        let host =
            if host.contains(':') && !host.starts_with('[') { format!("[{host}]") } else { host };
        let spec = &self.0.spec;
        let mut st = lock(&self.0);
        if st.phase == Phase::Done {
            return Err(error(ErrorKind::JobOver, Code::Unavailable, "the job is over"));
        }
        if !r.name.is_empty()
            && st.ring_faults.evictions.get(&r.name).is_some_and(|&n| n >= MAX_RING_EVICTIONS)
        {
            return Err(error(
                ErrorKind::Invalid,
                Code::FailedPrecondition,
                format!(
                    "worker {} was evicted {MAX_RING_EVICTIONS} times for keeping the ring from forming: not taken again",
                    r.name
                ),
            ));
        }
        let id = st.next_id;
        st.next_id += 1;
        let name = if r.name.is_empty() { format!("worker-{id}") } else { r.name.clone() };
        tracing::info!(
            "worker {id} ({name}) registered, ring at {host}:{}, state at update {}",
            r.ring_port,
            r.state_update
        );
        st.workers.insert(
            id,
            Worker {
                name,
                ring_addr: format!("{host}:{}", r.ring_port),
                last_seen: Instant::now(),
                state_update: r.state_update,
                tx: None,
                alive: true,
            },
        );
        Ok(Response::new(pb::RegisterReply {
            worker_id: id,
            config_toml: spec.config_toml.clone(),
            run_dir: spec.run_dir.display().to_string(),
            heartbeat_interval_ms: spec.heartbeat_interval.as_millis() as u32,
            heartbeat_timeout_ms: spec.heartbeat_timeout.as_millis() as u32,
            job: spec.job.kind() as i32,
            protocol_version: PROTOCOL_VERSION,
        }))
    }

    async fn heartbeat(
        &self,
        req: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatReply>, Status> {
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

    async fn events(
        &self,
        req: Request<pb::EventsRequest>,
    ) -> Result<Response<Self::EventsStream>, Status> {
        let id = req.into_inner().worker_id;
        let (tx, rx) = mpsc::channel(4096);
        {
            let mut st = lock(&self.0);
            let Some(w) = st.workers.get_mut(&id) else {
                return Err(error(
                    ErrorKind::UnknownWorker,
                    Code::NotFound,
                    format!("no worker {id}: register first"),
                ));
            };
            if !w.alive {
                return Err(error(
                    ErrorKind::UnknownWorker,
                    Code::NotFound,
                    format!("worker {id} was dropped: register again"),
                ));
            }
            w.tx = Some(tx.clone());
            w.last_seen = Instant::now();
            let first_ready = st.generation == 0
                && st.workers.values().filter(|w| w.alive && w.tx.is_some()).count()
                    >= self.0.spec.expected_workers;
            if first_ready || (st.generation > 0 && st.members.is_empty()) {
                self.0.regenerate(&mut st, "workers ready");
            } else if st.generation > 0 {
                // Joins wait for the end of the current update.
                st.join_pending = true;
                if st.phase == Phase::Stopping {
                    self.0.send(
                        &mut st,
                        id,
                        pb::event::Kind::Stop(pb::Stop {
                            reason: "the job is stopping".into(),
                            checkpoint: false,
                        }),
                    );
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

    async fn rollout_done(
        &self,
        req: Request<pb::RolloutDoneRequest>,
    ) -> Result<Response<pb::Ack>, Status> {
        let r = req.into_inner();
        let mut st = lock(&self.0);
        if r.generation != st.generation {
            return Ok(Response::new(pb::Ack {}));
        }
        if !st.members.contains(&r.worker_id) {
            return Err(not_member(r.worker_id, r.generation));
        }
        let done = st.num_done.entry((r.generation, r.update)).or_default();
        done.insert(r.worker_id);
        let count = done.len() as u32;
        st.num_done.retain(|&(g, u), _| g == r.generation && u + 2 > r.update);
        let members = st.members.clone();
        for id in members {
            self.0.send(
                &mut st,
                id,
                pb::event::Kind::NumDone(pb::NumDone {
                    generation: r.generation,
                    update: r.update,
                    count,
                }),
            );
        }
        Ok(Response::new(pb::Ack {}))
    }

    async fn report_update(
        &self,
        req: Request<pb::UpdateReport>,
    ) -> Result<Response<pb::Ack>, Status> {
        let r = req.into_inner();
        let Some(intent) = r.intent else {
            return Err(error(
                ErrorKind::Invalid,
                Code::InvalidArgument,
                "a report must say what it reports (its intent)",
            ));
        };
        let mut st = lock(&self.0);
        // Only what the coordinator asked for: a member's report, for its rank, of an
        // update it can be at.
        let member = st.is_member(r.generation, r.rank, r.worker_id);
        let pending_member = st.reports.get(&r.update).is_some_and(|p| {
            p.generation == r.generation && p.expected.get(r.rank as usize) == Some(&r.worker_id)
        });
        if !member && !pending_member {
            tracing::warn!(
                "report of update {} from worker {} as rank {} of generation {}: not a member, dropped",
                r.update,
                r.worker_id,
                r.rank,
                r.generation
            );
            return Err(not_member(r.worker_id, r.generation));
        }
        let from = Sender {
            worker: r.worker_id,
            generation: r.generation,
            rank: r.rank,
            update: r.update,
            env_steps: r.env_steps,
            member,
        };
        self.0.report(&mut st, from, intent, r.messages)?;
        Ok(Response::new(pb::Ack {}))
    }

    async fn report_fault(
        &self,
        req: Request<pb::FaultReport>,
    ) -> Result<Response<pb::Ack>, Status> {
        let r = req.into_inner();
        let generation = {
            let mut st = lock(&self.0);
            if !st.workers.get(&r.worker_id).is_some_and(|w| w.alive) {
                return Err(not_member(r.worker_id, r.generation));
            }
            if let Some(w) = st.workers.get_mut(&r.worker_id) {
                w.state_update = r.state_update;
                tracing::warn!(
                    "worker {} ({}) reports a fault in generation {}: {}",
                    r.worker_id,
                    w.name,
                    r.generation,
                    r.error
                );
            }
            if r.generation == st.generation && st.members.contains(&r.worker_id) {
                st.ring_faults.reporters.insert(r.worker_id);
                if let Some(&named) = r.suspect_rank.and_then(|k| st.members.get(k as usize)) {
                    *st.ring_faults.named.entry(named).or_default() += 1;
                }
            }
            st.generation
        };
        if r.generation == generation {
            // Give death detection (and the other members' reports) a moment, then
            // re-form the ring over whoever is left.
            let shared = self.0.clone();
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(1500)).await;
                let mut st = lock(&shared);
                if st.generation == generation && st.phase == Phase::Running {
                    shared.evict_ring_blockers(&mut st);
                    shared.regenerate(&mut st, "ring fault");
                }
            });
        }
        Ok(Response::new(pb::Ack {}))
    }

    async fn request_stop(
        &self,
        req: Request<pb::StopRequest>,
    ) -> Result<Response<pb::Ack>, Status> {
        let r = req.into_inner();
        let mut st = lock(&self.0);
        if !st.workers.get(&r.worker_id).is_some_and(|w| w.alive) {
            return Err(not_member(r.worker_id, st.generation));
        }
        let reason = format!("worker {} asked: {}", r.worker_id, r.reason);
        if r.failed {
            if matches!(st.phase, Phase::Done) {
                return Ok(Response::new(pb::Ack {}));
            }
            tracing::error!("stopping: {reason}");
            st.failed = Some(format!("{}; {}", r.reason, st.last_checkpoint_words()));
            self.0.finish(&mut st, &reason, false);
        } else {
            self.0.stop(&mut st, &reason, r.requeue);
        }
        Ok(Response::new(pb::Ack {}))
    }

    async fn report_eval(&self, req: Request<pb::EvalReport>) -> Result<Response<pb::Ack>, Status> {
        let r = req.into_inner();
        let mut st = lock(&self.0);
        let Job::Eval { episodes, .. } = self.0.spec.job else {
            return Err(error(ErrorKind::Invalid, Code::FailedPrecondition, "not an eval job"));
        };
        if r.generation != st.generation || !st.members.contains(&r.worker_id) {
            return Err(not_member(r.worker_id, r.generation));
        }
        if !r.error.is_empty() {
            tracing::error!("worker {} failed its evaluation share: {}", r.worker_id, r.error);
            st.failed = Some(r.error.clone());
            self.0.finish(&mut st, "evaluation failed", false);
            return Ok(Response::new(pb::Ack {}));
        }
        for e in r.results {
            let Some(record) = e.record else {
                st.failed =
                    Some(format!("worker {} sent no record of episode {}", r.worker_id, e.index));
                self.0.finish(&mut st, "evaluation failed", false);
                return Ok(Response::new(pb::Ack {}));
            };
            if (e.index as usize) < episodes
                && st.eval_assigned.get(&r.worker_id).is_some_and(|a| a.contains(&e.index))
            {
                st.eval_results.insert(e.index, record);
            } else {
                tracing::warn!(
                    "worker {} sent episode {}, which is not its share: dropped",
                    r.worker_id,
                    e.index
                );
            }
        }
        tracing::info!("{} of {episodes} episodes evaluated", st.eval_results.len());
        if st.eval_results.len() == episodes {
            self.0.finish(&mut st, "finished", false);
        }
        Ok(Response::new(pb::Ack {}))
    }

    async fn status(
        &self,
        _req: Request<pb::StatusRequest>,
    ) -> Result<Response<pb::StatusReply>, Status> {
        let st = lock(&self.0);
        let updates = match self.0.spec.job {
            Job::Train { updates, .. } => updates,
            Job::Eval { episodes, .. } => episodes as u64,
        };
        let state = match st.phase {
            Phase::Waiting => JobState::Waiting,
            Phase::Running => JobState::Running,
            Phase::Stopping => JobState::Stopping,
            Phase::Done if st.failed.is_some() => JobState::Failed,
            Phase::Done => JobState::Finished,
        };
        Ok(Response::new(pb::StatusReply {
            job: self.0.spec.job.kind() as i32,
            generation: st.generation,
            world: st.members.len() as u32,
            update: st.update,
            updates,
            env_steps: st.env_steps,
            state: state as i32,
            checkpoint: st.checkpoints.last().cloned().unwrap_or_default(),
            registered: st.workers.len() as u32,
        }))
    }
}

/// The refusal of a call from a worker that is not a member of the generation it names.
pub(crate) fn not_member(worker: u64, generation: u64) -> Status {
    error(
        ErrorKind::NotMember,
        Code::PermissionDenied,
        format!("worker {worker} is not a member of generation {generation}"),
    )
}
