//! The merge of the workers' reports of one update into `metrics.mcap`:
//! once every member of its generation has reported (or died), its stats
//! are merged field by field ([`TrainStats::merge`]), the coordinator adds
//! the cluster's own figures, and the update's other messages, evaluation
//! share and checkpoint are recorded.

use std::collections::BTreeMap;
use std::time::Instant;

use navthinker_env::{EpisodeRecord, Summary};
use navthinker_proto::pb;
use navthinker_runfiles::{TrainStats, topics};

use crate::Job;
use crate::state::{Phase, RankReport, Shared, State};

impl Shared {
    /// Merge every pending update whose members have all reported or died, oldest first.
    pub(crate) fn complete_pending(&self, st: &mut State) {
        loop {
            if st.phase == Phase::Stopping && st.final_report && st.reports.is_empty() {
                // Everything the members finished before the stop is merged.
                st.phase = Phase::Done;
                self.done.notify_one();
                return;
            }
            let ready = st
                .reports
                .iter()
                .find(|(_, p)| {
                    p.expected.iter().all(|id| {
                        p.reports.values().any(|r| r.worker_id == *id)
                            || !st.workers.get(id).is_some_and(|w| w.alive)
                    })
                })
                .map(|(&u, _)| u);
            let Some(u) = ready else { return };
            let Some(p) = st.reports.remove(&u) else { return };
            if u > st.update && !p.reports.is_empty() {
                self.merge(st, u, p.world, p.generation, p.reports);
            }
        }
    }

    fn merge(
        &self,
        st: &mut State,
        update: u64,
        world: usize,
        generation: u64,
        reps: BTreeMap<u32, RankReport>,
    ) {
        let Job::Train { updates, val_episodes } = self.spec.job else { return };
        let ranks: Vec<TrainStats> = reps.values().map(|r| r.stats.clone()).collect();
        let Some(mut stats) = TrainStats::merge(&ranks) else { return };
        let env_steps = reps.values().map(|r| r.env_steps).max().unwrap_or(0);
        st.env_steps = env_steps;
        (stats.env_step, stats.update) = (env_steps, update);
        cluster_figures(st, &mut stats, &reps, world, generation);
        for r in reps.values() {
            self.log_messages(st, r.worker_id, &r.messages);
        }
        self.log(st, topics::TRAIN_STATS, &serde_json::to_value(&stats).unwrap_or_default());
        st.merged_updates += 1;
        if stats.social_reward_mean != 0.0 {
            st.traj_reward_nonzero += 1;
        }
        self.held_out_evaluation(st, update, val_episodes, &reps);
        let checkpoint_failed = register_checkpoints(st, update, &reps);
        if let Some(m) = st.metrics.as_mut()
            && let Err(e) = m.flush()
        {
            tracing::error!("metrics: {e}");
        }
        st.update = st.update.max(update);
        st.resume = None;
        st.ring_faults.failures_in_row = 0;
        let sps = stats.sps.unwrap_or(0.0);
        let partial = reps.len() < world;
        tracing::info!(
            "update {update}/{updates}: {} env steps, {sps:.1} SPS, recent SR {:.2}, {world} workers{}",
            st.env_steps,
            stats.recent_sr,
            if partial { format!(" ({} reported)", reps.len()) } else { String::new() }
        );
        if update >= updates {
            if let Some(e) = checkpoint_failed {
                st.final_checkpoint_failed(update, &e);
            }
            self.finish(st, "finished", false);
        }
    }

    /// The update's held-out evaluation, when its ranks ran one: logged
    /// (`/eval/val`) and printed when every episode is there.
    fn held_out_evaluation(
        &self,
        st: &mut State,
        update: u64,
        val_episodes: usize,
        reps: &BTreeMap<u32, RankReport>,
    ) {
        let evals: Vec<&pb::EpisodeResult> = reps.values().flat_map(|r| &r.done.eval).collect();
        if evals.is_empty() {
            return;
        }
        let mut recs: Vec<(u32, EpisodeRecord)> = Vec::new();
        for e in &evals {
            match &e.record {
                Some(r) => recs.push((e.index, r.clone())),
                None => tracing::error!(
                    "update {update}: the evaluation result of episode {} has no record",
                    e.index
                ),
            }
        }
        recs.sort_by_key(|(i, _)| *i);
        recs.dedup_by_key(|(i, _)| *i);
        if recs.len() != val_episodes {
            tracing::warn!(
                "update {update}: evaluation incomplete ({} of {val_episodes} episodes): not logged",
                recs.len()
            );
            return;
        }
        let recs: Vec<EpisodeRecord> = recs.into_iter().map(|(_, r)| r).collect();
        let s = Summary::of(&recs);
        let m = s.eval_message(update, st.env_steps);
        self.log(st, topics::EVAL_VAL, &serde_json::to_value(&m).unwrap_or_default());
        if st.best_eval.is_none_or(|(b, _)| s.sr > b) {
            st.best_eval = Some((s.sr, update));
        }
        let (best, at) = st.best_eval.unwrap_or((s.sr, update));
        tracing::info!(
            "held-out evaluation at update {update} ({} env steps, {} episodes): SR {:.3}, SPL {:.3}, PSC {:.3}, H-Coll {:.3}; best SR {best:.3} (update {at})",
            st.env_steps,
            s.episodes,
            s.sr,
            s.spl,
            s.psc,
            s.h_coll
        );
        st.last_eval = Some(s);
    }
}

/// What only the coordinator knows of an update: its wall time and SPS
/// (from the first update this coordinator merged, warm-up excluded), the
/// ranks' parameter hashes and whether they agree, the generation, the
/// timeline.
fn cluster_figures(
    st: &mut State,
    stats: &mut TrainStats,
    reps: &BTreeMap<u32, RankReport>,
    world: usize,
    generation: u64,
) {
    let now = Instant::now();
    if let Some(t) = st.last_merge {
        let dt = now.duration_since(t).as_secs_f64();
        st.update_seconds.push(dt);
        stats.update_wall_s = Some(dt);
        let elapsed = st.t_start.map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0).max(1e-9);
        stats.sps = Some(stats.env_step.saturating_sub(st.steps_at_start) as f64 / elapsed);
    } else {
        st.t_start = Some(now);
        st.steps_at_start = stats.env_step;
    }
    st.last_merge = Some(now);
    let hashes: Vec<String> =
        reps.values().map(|r| format!("{:016x}", r.done.param_hash)).collect();
    let identical = hashes.windows(2).all(|w| w[0] == w[1]);
    if !identical {
        tracing::error!(
            "update {}: parameter hashes differ across ranks: {hashes:?}",
            stats.update
        );
    }
    stats.generation = Some(generation);
    stats.world = Some(world as u32);
    stats.reports = Some(reps.len() as u32);
    stats.param_hashes = hashes;
    stats.params_identical = Some(identical);
    stats.timeline = Some(st.timeline);
}

/// The checkpoints rank 0 wrote after the update; the last error of one it
/// could not write (the job goes on, the next checkpoint is tried at its time).
fn register_checkpoints(
    st: &mut State,
    update: u64,
    reps: &BTreeMap<u32, RankReport>,
) -> Option<String> {
    let mut failed = None;
    for r in reps.values() {
        if !r.done.checkpoint.is_empty() {
            st.checkpoints.push(r.done.checkpoint.clone());
        }
        if !r.done.checkpoint_error.is_empty() {
            tracing::warn!(
                "update {update}: rank {} could not write its checkpoint: {}",
                r.rank,
                r.done.checkpoint_error
            );
            failed = Some(r.done.checkpoint_error.clone());
        }
    }
    failed
}
