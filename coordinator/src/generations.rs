//! Generations: every membership change re-issues ranks, the world size,
//! the ring order and the scene shards (and, for eval jobs, the episodes
//! still to run).

use std::time::Instant;

use navthinker_proto::pb;
use serde_json::json;

use crate::Job;
use crate::shards::deal_scenes;
use crate::state::{Phase, Shared, State};

impl Shared {
    /// Start a new generation over the connected workers (or wait for them).
    pub(crate) fn regenerate(&self, st: &mut State, why: &str) {
        if matches!(st.phase, Phase::Done | Phase::Stopping) {
            return;
        }
        st.join_pending = false;
        let mut alive: Vec<(i64, u64)> = st
            .workers
            .iter()
            .filter(|(_, w)| w.alive && w.tx.is_some())
            .map(|(&id, w)| (w.state_update, id))
            .collect();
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
        st.ring_faults.reporters.clear();
        st.ring_faults.named.clear();
        // Rank 0 is the member with the newest state (ties: the oldest member).
        alive.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        let members: Vec<u64> = alive.iter().map(|&(_, id)| id).collect();
        let world = members.len();
        st.generation += 1;
        st.members = members.clone();
        st.phase = Phase::Running;
        // A resumed job: every member loads the checkpoint (until an update is done).
        // Otherwise the members agree among themselves on the newest state (see the worker).
        let resume = st.resume.clone();
        let peers: Vec<String> =
            members.iter().map(|id| st.workers[id].ring_addr.clone()).collect();
        let shards = deal_scenes(&self.spec.scenes, world);
        let eval_shares = self.eval_shares(st, world);
        st.eval_assigned = members
            .iter()
            .zip(&eval_shares)
            .map(|(&id, t)| (id, t.iter().flat_map(|t| t.indices.iter().copied()).collect()))
            .collect();
        let gen_msg = generation_record(st, why, &resume, &members, &shards);
        tracing::info!(
            "generation {} ({why}): {world} workers, update {}",
            st.generation,
            st.update
        );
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
    /// Each of the `world` ranks' share of an eval job's episodes still to
    /// run (dealt round-robin); `None` for every rank of a training job.
    fn eval_shares(&self, st: &State, world: usize) -> Vec<Option<pb::EvalTask>> {
        match &self.spec.job {
            Job::Train { .. } => vec![None; world],
            Job::Eval { task, episodes } => {
                let todo: Vec<u32> =
                    (0..*episodes as u32).filter(|i| !st.eval_results.contains_key(i)).collect();
                (0..world)
                    .map(|r| {
                        let mut t = task.clone();
                        t.indices = todo.iter().copied().skip(r).step_by(world).collect();
                        Some(t)
                    })
                    .collect()
            }
        }
    }
}

/// The `/cluster/generations` record of the generation `st` has just started.
fn generation_record(
    st: &State,
    why: &str,
    resume: &Option<String>,
    members: &[u64],
    shards: &[Vec<String>],
) -> serde_json::Value {
    let world = members.len();
    json!({
        "generation": st.generation,
        "update": st.update,
        "world": world,
        "why": why,
        "resume_checkpoint": resume,
        "members": members.iter().enumerate().map(|(r, id)| json!({"rank": r, "worker_id": id, "name": st.workers[id].name, "ring": st.workers[id].ring_addr, "scenes": shards[r].len(), "state_update": st.workers[id].state_update})).collect::<Vec<_>>(),
    })
}
