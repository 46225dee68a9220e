//! The eval loop of a worker: run this generation's share of an eval job's
//! episodes with the checkpoint's networks and report the records.

use std::path::Path;

use navthinker_env::AssetCache;
use navthinker_learner::{ActionChoice, load_acting};
use navthinker_proto::{pb, request};
use navthinker_runfiles::read_checkpoint;
use navthinker_train::{load_dataset, run_episodes_at};

use crate::error::Result;
use crate::{Order, WorkerJob, WorkerOutcome};

impl WorkerJob<'_> {
    pub(crate) fn eval_loop(&mut self) -> Result<WorkerOutcome> {
        let assets = AssetCache::new(self.cfg.env.clone());
        let mut seen = 0;
        loop {
            let a = match self.next(seen)? {
                Order::Stop(s) => {
                    return Ok(WorkerOutcome { reason: s.reason, ..Default::default() });
                }
                Order::Assignment(k, a) => {
                    seen = k;
                    a
                }
            };
            let Some(t) = a.eval.clone() else { continue };
            let res = (|| -> Result<Vec<pb::EpisodeResult>> {
                let p = Path::new(&t.checkpoint);
                let ck = read_checkpoint(p)?;
                let (nets, _) =
                    load_acting(&ck, p, &self.cfg.train.learner(), self.cfg.obs_shape())?;
                let data =
                    load_dataset(&assets, &self.cfg.episodes, &t.episodes, 0.0, t.count as usize)?;
                let idx: Vec<usize> = t.indices.iter().map(|&i| i as usize).collect();
                let choice = if t.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
                let recs = run_episodes_at(
                    &nets,
                    &assets,
                    &data,
                    &idx,
                    t.batch.max(1) as usize,
                    choice,
                    t.seed,
                    &|| {},
                )?;
                recs.into_iter()
                    .map(|(i, r)| Ok(pb::EpisodeResult { index: i as u32, record: Some(r) }))
                    .collect()
            })();
            let id = self.id();
            let report = match res {
                Ok(results) => pb::EvalReport {
                    worker_id: id,
                    generation: a.generation,
                    results,
                    error: String::new(),
                },
                Err(e) => pb::EvalReport {
                    worker_id: id,
                    generation: a.generation,
                    results: Vec::new(),
                    error: e.to_string(),
                },
            };
            let _ = self
                .rt
                .block_on(self.client.report_eval(request(report, self.shared.call_deadline())));
        }
    }
}
