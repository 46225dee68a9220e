//! The training loop of a worker: for each generation, the ring, the state
//! sync, the warm-up if still due, then updates — the `train` crate's
//! training step with DD-PPO's preemption rule as its rollout control and
//! the ring as its collective — each reported to the coordinator.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use navthinker_collective::Ring;
use navthinker_env::{AssetCache, Dataset};
use navthinker_proto::pb::update_report::Intent;
use navthinker_proto::{pb, request};
use navthinker_runfiles::{BufferedSink, GenerationSync, Metric};
use navthinker_train::{
    Control, Rank, RolloutReport, StepReport, StragglerPolicy, UpdateError, load_train_where,
    load_val, scene_filter,
};

use crate::error::{Result, WorkerError};
use crate::{Faults, Order, WorkerJob, WorkerOutcome};

/// The fault tests' knobs for one update (inert without the `faults` feature).
pub(crate) struct FaultKnobs {
    #[cfg(feature = "faults")]
    inner: crate::faults::Active,
}

impl FaultKnobs {
    #[allow(unused_variables)]
    pub(crate) fn new(f: &Faults, update: u64, num_steps: usize) -> FaultKnobs {
        FaultKnobs {
            #[cfg(feature = "faults")]
            inner: crate::faults::Active::new(f, update, num_steps),
        }
    }

    /// Before each rollout step.
    #[allow(unused_variables)]
    pub(crate) fn before_step(&mut self, done: usize) {
        #[cfg(feature = "faults")]
        self.inner.before_step(done);
    }

    /// Whether this worker is set to die inside this update's all-reduce.
    pub(crate) fn dies_in_allreduce(&self) -> bool {
        #[cfg(feature = "faults")]
        return self.inner.dies_in_allreduce();
        #[cfg(not(feature = "faults"))]
        false
    }

    /// Whether this worker's gradients are set to be NaN in this update.
    pub(crate) fn poisons_gradients(&self) -> bool {
        #[cfg(feature = "faults")]
        return self.inner.poisons_gradients();
        #[cfg(not(feature = "faults"))]
        false
    }
}

impl WorkerJob<'_> {
    pub(crate) fn train_loop(&mut self) -> Result<WorkerOutcome> {
        let cfg = self.cfg.clone();
        let assets = Arc::new(AssetCache::new(cfg.env.clone()));
        // Each generation draws (or reads) only its shard's training episodes.
        let val = match load_val(&cfg, &assets) {
            Ok(v) => Arc::new(v),
            Err(e) => return Err(self.fail_job(format!("the validation episodes: {e}"))),
        };
        let mut loaded: Option<(Vec<String>, Arc<Dataset>)> = None;
        let mut seen = 0u64;
        loop {
            let (key, a) = match self.next(seen)? {
                Order::Stop(s) => return self.stopped(&s),
                Order::Assignment(k, a) => (k, a),
            };
            seen = key;
            let rank = a.rank as usize;
            let world = a.world as usize;
            let shard = self.load_shard(&cfg, &assets, &mut loaded, &a)?;
            self.ensure_rank(&cfg, &assets, &shard, &val, rank)?;
            let mut ring = match self.form_ring(key, &a) {
                Ok(r) => r,
                Err(e) => {
                    let suspect = e.ring_suspect();
                    self.fault(key, a.generation, &format!("forming the ring: {e}"), true, suspect);
                    continue;
                }
            };
            // State: the checkpoint everyone loads, or rank 0's state down the ring.
            let source = match self.sync_state(&a, &mut ring, shard.clone()) {
                Ok(s) => s,
                Err(e) => {
                    self.fault(key, a.generation, &format!("state sync: {e}"), false, None);
                    continue;
                }
            };
            if !self.report_synced(&a, &source, rank, world) {
                continue;
            }
            if !self.warm_up(key, &a, &mut ring)? {
                continue;
            }
            match self.updates(key, &a, &mut ring, world, rank) {
                Ok(Some(out)) => return Ok(out),
                Ok(None) => {}
                Err(e) => return Err(e),
            }
        }
    }

    /// The training episodes of generation `a`'s scenes: those in `loaded`,
    /// read anew (and kept there) when the scenes changed.
    fn load_shard(
        &mut self,
        cfg: &navthinker_train::AppConfig,
        assets: &AssetCache,
        loaded: &mut Option<(Vec<String>, Arc<Dataset>)>,
        a: &pb::Assignment,
    ) -> Result<Arc<Dataset>> {
        if loaded.as_ref().is_none_or(|(scenes, _)| *scenes != a.scenes) {
            let t0 = std::time::Instant::now();
            let d = shard_of(cfg, assets, a).map_err(|e| self.fail_job(e.to_string()))?;
            *loaded = Some((a.scenes.clone(), Arc::new(d)));
            tracing::info!(
                "generation {}: the shard's episodes loaded in {:.1} s",
                a.generation,
                t0.elapsed().as_secs_f64()
            );
        }
        Ok(loaded.as_ref().map(|(_, d)| d.clone()).unwrap_or_default())
    }

    /// A fresh training state of rank `rank` on `shard` when there is none (not
    /// usable until a state is synced into it).
    fn ensure_rank(
        &mut self,
        cfg: &Arc<navthinker_train::AppConfig>,
        assets: &Arc<AssetCache>,
        shard: &Arc<Dataset>,
        val: &Arc<Dataset>,
        rank: usize,
    ) -> Result<()> {
        if self.rank_state.is_none() {
            self.rank_state = Some(
                Rank::new(
                    cfg.clone(),
                    self.config_toml.clone(),
                    &self.run_dir,
                    assets.clone(),
                    shard.clone(),
                    val.clone(),
                    rank as u64,
                )?
                .with_build(self.opts.build.clone()),
            );
            self.usable = false;
        }
        Ok(())
    }

    /// Logs the state generation `a` starts from (synced from `source`) and,
    /// on rank 0, reports it: `false` when there is no training state.
    fn report_synced(
        &mut self,
        a: &pb::Assignment,
        source: &str,
        rank: usize,
        world: usize,
    ) -> bool {
        let Some(t) = self.rank_state.as_ref() else { return false };
        let (at, hash, env_steps) = (t.learner.update, t.learner.param_hash(), t.learner.env_steps);
        self.shared.state_update.store(at as i64, Ordering::SeqCst);
        tracing::info!(
            "generation {}: at update {at} ({env_steps} env steps, from {source}), parameter hash {hash:016x}",
            a.generation
        );
        if rank == 0 {
            let sync = GenerationSync {
                generation: a.generation,
                world: world as u32,
                synced_update: at,
                env_steps,
                source: source.to_string(),
                param_hash: format!("{hash:016x}"),
            };
            let sink = BufferedSink { messages: vec![Metric::Synced(sync)] };
            self.report(a, at, Intent::Synced(pb::StateSynced { param_hash: hash }), sink);
        }
        true
    }

    /// The world model's warm-up and the encoder's pre-training, if still
    /// due: `false` when it was left part-way (a stop, a signal, a new
    /// generation) or failed (reported as a fault): the generation is over.
    fn warm_up(&mut self, key: u64, a: &pb::Assignment, ring: &mut Ring) -> Result<bool> {
        let rank = a.rank as usize;
        let Some(t) = self.rank_state.as_mut() else { return Ok(false) };
        if !t.learner.needs_warmup() {
            return Ok(true);
        }
        let mut sink = BufferedSink::default();
        let mut progress = crate::progress::WarmupLog::default();
        // The warm-up takes minutes and writes no checkpoint: a stop, a
        // signal or a new generation leaves it at once.
        let shared = self.shared.clone();
        let stop = move || {
            shared.stopping.load(Ordering::SeqCst)
                || shared.signals.load(Ordering::SeqCst)
                || shared.generation.load(Ordering::SeqCst) != key
        };
        let ran = t.warmup(
            ring,
            &mut sink,
            rank == 0,
            &mut |w| {
                if rank == 0 {
                    progress.show(w)
                }
            },
            &stop,
        );
        match ran {
            Ok(navthinker_learner::Ran::Done(())) => {}
            Ok(navthinker_learner::Ran::Stopped(during)) => {
                // Left part-way: the next generation (or none, when the job stops) starts it afresh.
                tracing::info!("generation {}: stopped during {during}", a.generation);
                self.rank_state = None;
                self.usable = false;
                self.shared.state_update.store(-1, Ordering::SeqCst);
                return Ok(false);
            }
            Err(e) => {
                self.fault(key, a.generation, &format!("warm-up: {e}"), false, None);
                return Ok(false);
            }
        }
        if rank == 0 {
            self.report(a, 0, Intent::Warmup(pb::WarmupDone {}), sink);
        }
        Ok(true)
    }

    /// The update loop of one generation: `Some` when the job ended, `None` for a new generation.
    fn updates(
        &mut self,
        key: u64,
        a: &pb::Assignment,
        ring: &mut Ring,
        world: usize,
        rank: usize,
    ) -> Result<Option<WorkerOutcome>> {
        let tc = self.cfg.train.clone();
        let policy = StragglerPolicy::from(&tc.cluster);
        let generation = a.generation;
        loop {
            let Some(at) = self.rank_state.as_ref().map(|t| t.learner.update) else {
                return Ok(None);
            };
            if at >= tc.updates {
                // Done: wait for the coordinator's stop.
                return match self.next(u64::MAX)? {
                    Order::Stop(s) => self.stopped(&s).map(Some),
                    Order::Assignment(..) => Ok(None),
                };
            }
            self.forward_signal();
            if self.shared.signals.load(Ordering::SeqCst) {
                // Asked the coordinator to stop: wait for its Stop.
                return match self.next(u64::MAX)? {
                    Order::Stop(s) => self.stopped(&s).map(Some),
                    Order::Assignment(..) => Ok(None),
                };
            }
            let shared = self.shared.clone();
            if shared.stopping.load(Ordering::SeqCst)
                || shared.generation.load(Ordering::SeqCst) != key
            {
                return Ok(None);
            }
            let stepped = self.step(key, generation, ring, world, at + 1, &policy);
            let done = match stepped {
                Ok(Some(d)) => d,
                Ok(None) => continue,
                Err(UpdateError::Collect(e)) => return Err(e.into()),
                Err(UpdateError::Counters(e)) => {
                    self.fault(key, generation, &e.to_string(), true, None);
                    return Ok(None);
                }
                Err(UpdateError::Learn(e)) => {
                    self.fault(key, generation, &e.to_string(), false, None);
                    return Ok(None);
                }
            };
            let diverged = self.report_done(a, done, rank, world)?;
            if let Some((update, in_row)) = diverged {
                if rank == 0 {
                    self.ask_to_stop_diverged(update, in_row);
                }
                // Every rank skipped the same steps: all wait for the stop.
                return match self.next(u64::MAX)? {
                    Order::Stop(s) => self.stopped(&s).map(Some),
                    Order::Assignment(..) => Ok(None),
                };
            }
        }
    }

    /// Collect and learn update `target` with the ring, under DD-PPO's
    /// preemption rule; the coordinator is told when the rollout is done.
    fn step(
        &mut self,
        key: u64,
        generation: u64,
        ring: &mut Ring,
        world: usize,
        target: u64,
        policy: &StragglerPolicy,
    ) -> Result<Option<StepReport>, UpdateError> {
        let num_steps = self.cfg.train.ppo.num_steps;
        let shared = self.shared.clone();
        let faults = self.opts.faults.clone();
        let mut knobs = FaultKnobs::new(&faults, target, num_steps);
        let (dies, poisons) = (knobs.dies_in_allreduce(), knobs.poisons_gradients());
        let Some(t) = self.rank_state.as_mut() else { return Ok(None) };
        let id = shared.worker_id.load(Ordering::SeqCst);
        let deadline = shared.call_deadline();
        let (rt, client) = (self.rt, &mut *self.client);
        let mut control = |done: usize| {
            knobs.before_step(done);
            if shared.stopping.load(Ordering::SeqCst)
                || shared.generation.load(Ordering::SeqCst) != key
                || shared.signals.load(Ordering::SeqCst)
            {
                return Control::Abort;
            }
            if done < num_steps
                && policy.should_stop(done, num_steps, shared.num_done(key, target) as usize, world)
            {
                return Control::Preempt;
            }
            Control::Continue
        };
        let mut after_rollout = |c: &RolloutReport| {
            let done = pb::RolloutDoneRequest {
                worker_id: id,
                generation,
                update: target,
                steps: c.steps as u32,
                preempted: c.preempted,
            };
            let _ = rt.block_on(client.rollout_done(request(done, deadline)));
        };
        #[cfg(feature = "faults")]
        if dies || poisons {
            let mut faulty = crate::faults::Faulty::new(ring, dies, poisons);
            return t.step(&mut faulty, &mut control, &mut after_rollout);
        }
        let _ = (dies, poisons);
        t.step(ring, &mut control, &mut after_rollout)
    }

    /// Report a finished update: its messages, this rank's share of the
    /// held-out evaluation when due, rank 0's checkpoint when due. Returns
    /// `(update, in_row)` when the run diverged (too many updates in a row
    /// with a non-finite gradient).
    fn report_done(
        &mut self,
        a: &pb::Assignment,
        done: StepReport,
        rank: usize,
        world: usize,
    ) -> Result<Option<(u64, u32)>> {
        let Some(t) = self.rank_state.as_ref() else { return Ok(None) };
        let mut sink = BufferedSink::default();
        t.step_messages(&done.collected, rank == 0, &mut sink)?;
        let mut eval = Vec::new();
        if t.eval_due() {
            let mine: Vec<usize> = (rank..t.val_data().episodes.len()).step_by(world).collect();
            for (i, r) in t.evaluate_val(&mine)? {
                eval.push(pb::EpisodeResult { index: i as u32, record: Some(r) });
            }
        }
        // A checkpoint that cannot be written (a full disk, a read-only directory) is
        // told to the coordinator; the job goes on and tries again at the next one.
        let (mut checkpoint, mut checkpoint_error) = (String::new(), String::new());
        let (hash, update) = (t.learner.param_hash(), t.learner.update);
        if rank == 0 && t.checkpoint_due() {
            match t.save_checkpoint() {
                Ok(p) => checkpoint = p.display().to_string(),
                Err(e) => {
                    tracing::warn!("update {update}: checkpoint not written: {e}");
                    checkpoint_error = e.to_string();
                }
            }
        }
        let diverged = t.diverged().then_some((update, t.learner.nonfinite_in_row));
        let mut stats = done.stats;
        stats.preempted = Some(f64::from(u8::from(done.collected.preempted)));
        stats.rank = Some(rank as u32);
        tracing::info!("update {update}: parameter hash {hash:016x}");
        self.shared.state_update.store(update as i64, Ordering::SeqCst);
        let stats = Some(stats);
        let done = pb::UpdateDone { stats, eval, checkpoint, checkpoint_error, param_hash: hash };
        self.report(a, update, Intent::Done(done), sink);
        Ok(diverged)
    }

    /// The job's configuration cannot run here (its episodes cannot be
    /// drawn or read): the same on every worker, so the coordinator is asked
    /// to end the job as failed, with `reason`, which is also returned.
    fn fail_job(&mut self, reason: String) -> WorkerError {
        tracing::error!("{reason}");
        let stop = pb::StopRequest {
            worker_id: self.id(),
            reason: reason.clone(),
            requeue: false,
            failed: true,
        };
        if let Err(s) =
            self.rt.block_on(self.client.request_stop(request(stop, self.shared.call_deadline())))
        {
            tracing::warn!("asking the coordinator to stop: {}", s.message());
        }
        WorkerError::Job(reason)
    }

    /// Rank 0 of a diverged run asks the coordinator to end the job as failed.
    fn ask_to_stop_diverged(&mut self, update: u64, in_row: u32) {
        let max = self.cfg.train.max_nonfinite_updates;
        let reason = format!(
            "update {update}: {in_row} updates in a row had a non-finite gradient (those optimizer steps were skipped on every rank; the weights are finite): the run stops (train.max_nonfinite_updates = {max})"
        );
        tracing::error!("{reason}");
        let stop = pb::StopRequest { worker_id: self.id(), reason, requeue: false, failed: true };
        if let Err(s) =
            self.rt.block_on(self.client.request_stop(request(stop, self.shared.call_deadline())))
        {
            tracing::warn!("asking the coordinator to stop: {}", s.message());
        }
    }

    /// Tell the coordinator `intent` about `update`, with the messages of `sink`.
    /// A report that does not arrive is not retried: the coordinator treats
    /// the missing rank as it treats a dead one.
    fn report(&mut self, a: &pb::Assignment, update: u64, intent: Intent, sink: BufferedSink) {
        let env_steps = self.rank_state.as_ref().map(|t| t.learner.env_steps).unwrap_or(0);
        let r = pb::UpdateReport {
            worker_id: self.id(),
            generation: a.generation,
            rank: a.rank,
            update,
            messages: sink.messages.into_iter().map(pb::MetricsMessage::from).collect(),
            env_steps,
            intent: Some(intent),
        };
        if let Err(s) =
            self.rt.block_on(self.client.report_update(request(r, self.shared.call_deadline())))
        {
            tracing::warn!("report of update {update}: {}", s.message());
        }
    }

    /// The job is stopping: rank 0 of the last generation checkpoints.
    pub(crate) fn stopped(&mut self, s: &pb::Stop) -> Result<WorkerOutcome> {
        let a = self.shared.inbox().assignment.clone().map(|(_, a)| a);
        let (update, env_steps) = self
            .rank_state
            .as_ref()
            .map(|t| (t.learner.update, t.learner.env_steps))
            .unwrap_or((0, 0));
        if let (true, Some(a)) = (s.checkpoint, a.as_ref())
            && a.rank == 0
        {
            let (checkpoint, error) = match self.rank_state.as_ref() {
                Some(t) if t.learner.update > 0 => match t.save_checkpoint() {
                    Ok(p) => (p.display().to_string(), String::new()),
                    Err(e) => {
                        tracing::error!(
                            "update {update}: the final checkpoint could not be written: {e}"
                        );
                        (String::new(), e.to_string())
                    }
                },
                _ => (String::new(), String::new()),
            };
            let last = Intent::FinalCheckpoint(pb::FinalCheckpoint { checkpoint, error });
            self.report(a, update, last, BufferedSink::default());
        }
        Ok(WorkerOutcome { update, env_steps, reason: s.reason.clone() })
    }
}

/// The training episodes of this worker's scenes in generation `a`.
fn shard_of(
    cfg: &navthinker_train::AppConfig,
    assets: &AssetCache,
    a: &pb::Assignment,
) -> Result<Dataset> {
    let d = load_train_where(cfg, assets, &scene_filter(&a.scenes))?;
    if d.episodes.is_empty() {
        return Err(WorkerError::Job(format!(
            "generation {}: the shard of {} scenes has no training episodes",
            a.generation,
            a.scenes.len()
        )));
    }
    Ok(d)
}
