//! A worker's report, intent by intent: a finished update (held until
//! every member has reported, then merged), rank 0's state sync, the end of
//! its warm-up, and its checkpoint of a stopped job.

use std::collections::BTreeMap;
use std::time::Instant;

use navthinker_proto::pb::update_report::Intent;
use navthinker_proto::{ErrorKind, error, pb};
use tonic::{Code, Status};

use crate::Job;
use crate::state::{Pending, Phase, RankReport, Shared, State};

/// A report's header: who sent it, for which update.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sender {
    pub(crate) worker: u64,
    pub(crate) generation: u64,
    pub(crate) rank: u32,
    pub(crate) update: u64,
    pub(crate) env_steps: u64,
    /// Whether `worker` holds `rank` in the current generation (otherwise it
    /// holds it in the generation still collecting `update`).
    pub(crate) member: bool,
}

impl Shared {
    /// Act on one report; the sender is known to hold its rank.
    pub(crate) fn report(
        &self,
        st: &mut State,
        from: Sender,
        intent: Intent,
        messages: Vec<pb::MetricsMessage>,
    ) -> Result<(), Status> {
        if let Some(w) = st.workers.get_mut(&from.worker) {
            w.state_update = from.update as i64;
            w.last_seen = Instant::now();
        }
        let done = match intent {
            Intent::Done(done) => return self.update_done(st, from, done, messages),
            other => other,
        };
        if from.rank != 0 || !from.member {
            return Err(error(
                ErrorKind::Invalid,
                Code::FailedPrecondition,
                "only rank 0 of the current generation reports outside an update",
            ));
        }
        self.log_messages(st, from.worker, &messages);
        match done {
            Intent::Synced(_) => self.state_synced(st, from),
            Intent::FinalCheckpoint(c) => self.final_checkpoint(st, from, &c),
            Intent::Warmup(_) | Intent::Done(_) => {}
        }
        if st.phase == Phase::Stopping {
            st.final_report = true;
            self.complete_pending(st);
        }
        Ok(())
    }

    /// Write a report's messages to `metrics.mcap`, each on its kind's channel.
    pub(crate) fn log_messages(
        &self,
        st: &mut State,
        worker: u64,
        messages: &[pb::MetricsMessage],
    ) {
        for m in messages {
            match &m.payload {
                Some(m) => self.log(st, m.topic(), &m.to_json()),
                None => tracing::warn!("worker {worker} sent an empty metrics message: dropped"),
            }
        }
    }

    /// Rank 0 after the state sync of a generation: where the members now
    /// are (behind the last merged update when they went back to a checkpoint).
    fn state_synced(&self, st: &mut State, from: Sender) {
        if st.phase != Phase::Running {
            return;
        }
        if from.update < st.update {
            // Updates after the checkpoint were merged and are redone: a new timeline.
            tracing::warn!(
                "generation {}: the members went back to update {} (from {})",
                from.generation,
                from.update,
                st.update
            );
            st.reports.retain(|&u, _| u <= from.update);
            st.timeline += 1;
            let msg = serde_json::json!({"generation": from.generation, "world": st.members.len(), "update": from.update, "rolled_back_from": st.update, "timeline": st.timeline});
            self.log(st, navthinker_runfiles::topics::CLUSTER_GENERATIONS, &msg);
            // SPS counts again from here (the env steps went back too).
            st.t_start = Some(Instant::now());
            st.steps_at_start = from.env_steps;
        }
        st.update = from.update;
        st.env_steps = from.env_steps;
        if let Job::Train { updates, .. } = self.spec.job
            && from.update >= updates
        {
            // The members hold the last update, whose reports were lost (a coordinator
            // that stopped answering): nothing is left to merge.
            tracing::warn!(
                "generation {}: the members are at update {} of {updates}: finishing",
                from.generation,
                from.update
            );
            self.finish(st, "finished", false);
        }
    }

    /// Rank 0's checkpoint of a stopped job: registered, or the job fails
    /// (what was learned since the last checkpoint is lost).
    fn final_checkpoint(&self, st: &mut State, from: Sender, c: &pb::FinalCheckpoint) {
        if !c.checkpoint.is_empty() {
            tracing::info!("checkpoint {} (update {})", c.checkpoint, from.update);
            st.checkpoints.push(c.checkpoint.clone());
        }
        if !c.error.is_empty() && st.phase == Phase::Stopping {
            tracing::error!(
                "update {}: rank 0 could not write the final checkpoint: {}",
                from.update,
                c.error
            );
            st.final_checkpoint_failed(from.update, &c.error);
        }
    }

    /// One rank's end of an update: held with the others of its generation
    /// until every member has reported or died, then merged.
    fn update_done(
        &self,
        st: &mut State,
        from: Sender,
        done: pb::UpdateDone,
        messages: Vec<pb::MetricsMessage>,
    ) -> Result<(), Status> {
        let Some(stats) = done.stats.as_ref().map(|s| s.reported_by(from.rank)) else {
            return Err(error(
                ErrorKind::Invalid,
                Code::InvalidArgument,
                format!("the report of update {} has no statistics", from.update),
            ));
        };
        let u = from.update;
        if u <= st.update {
            tracing::warn!(
                "late report of update {u} from generation {} (now at update {}): dropped",
                from.generation,
                st.update
            );
            return Ok(());
        }
        // Members are at most one update apart (the ring keeps them in step): the
        // next update, or the one after while a slower member's report is in flight.
        if u > st.update + 2 {
            return Err(error(
                ErrorKind::Invalid,
                Code::InvalidArgument,
                format!("report of update {u} while the job is at update {}", st.update),
            ));
        }
        if !from.member && !st.reports.contains_key(&u) {
            // A superseded generation's report opens no update of its own.
            return Err(crate::service::not_member(from.worker, from.generation));
        }
        let Some(p) = self.pending(st, from) else { return Ok(()) };
        let report = RankReport {
            worker_id: from.worker,
            rank: from.rank,
            env_steps: from.env_steps,
            messages,
            done,
            stats,
        };
        p.reports.insert(from.rank, report);
        let before = st.update;
        self.complete_pending(st);
        if st.update > before && st.join_pending && st.phase == Phase::Running {
            self.regenerate(st, "a worker joined");
        }
        Ok(())
    }

    /// The reports of `from.update` being collected by `from`'s generation
    /// (opened by its first report, replacing an older generation's), or
    /// `None` when a newer generation is collecting it.
    fn pending<'s>(&self, st: &'s mut State, from: Sender) -> Option<&'s mut Pending> {
        let u = from.update;
        let members =
            if from.generation == st.generation { st.members.clone() } else { Vec::new() };
        if let Some(old) = st.reports.get(&u).map(|p| p.generation)
            && old < from.generation
        {
            tracing::warn!(
                "update {u} is being redone in generation {}: the reports of generation {old} are dropped",
                from.generation
            );
            st.reports.remove(&u);
        }
        let p = st.reports.entry(u).or_insert_with(|| Pending {
            generation: from.generation,
            world: members.len(),
            expected: members,
            reports: BTreeMap::new(),
        });
        if p.generation != from.generation {
            tracing::warn!(
                "report of update {u} from generation {} while generation {} is collecting it: dropped",
                from.generation,
                p.generation
            );
            return None;
        }
        Some(p)
    }
}
