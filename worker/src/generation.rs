//! A generation's ring and state sync: the ring formed over the
//! assignment's peers, and every rank brought to the same state before the
//! first update of the generation.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use navthinker_collective::{Ring, RingAbort, RingOptions, RingPlace};
use navthinker_env::Dataset;
use navthinker_proto::pb;
use navthinker_runfiles::{checkpoint_bytes, newest_checkpoint, parse_checkpoint, read_checkpoint};

use crate::WorkerJob;
use crate::error::{Result, WorkerError};

impl WorkerJob<'_> {
    pub(crate) fn form_ring(&mut self, key: u64, a: &pb::Assignment) -> Result<Ring> {
        let world = a.world as usize;
        let rank = a.rank as usize;
        let next =
            if world > 1 {
                let p = a.peers.get((rank + 1) % world).ok_or_else(|| {
                    WorkerError::Job("an assignment without peer addresses".into())
                })?;
                let resolved = p
                    .to_socket_addrs()
                    .map_err(|e| WorkerError::io(format!("peer address {p}"), e))?;
                Some(resolved.into_iter().next().ok_or_else(|| {
                    WorkerError::Job(format!("peer address {p} resolves to nothing"))
                })?)
            } else {
                None
            };
        let c = &self.cfg.train.cluster;
        let opts = RingOptions {
            connect_timeout: Duration::from_secs_f32(c.connect_timeout_s),
            io_timeout: Duration::from_secs_f32(c.ring_timeout_s),
            frame_macs: c.ring_macs,
            ..RingOptions::default()
        };
        let abort = RingAbort::default();
        *self.shared.abort.lock().unwrap_or_else(|p| p.into_inner()) = abort.clone();
        if self.shared.generation.load(Ordering::SeqCst) != key {
            abort.abort();
        }
        let place = RingPlace {
            rank,
            world,
            generation: a.generation,
            next: next.map(|n: SocketAddr| n),
            token: self.opts.token.clone().unwrap_or_default(),
        };
        #[cfg(feature = "faults")]
        if self.opts.faults.no_ring {
            // The test knob: heartbeats go on, the ring is never joined.
            tracing::warn!("test knob: not joining the ring of generation {}", a.generation);
            while !abort.is_aborted()
                && self.shared.generation.load(Ordering::SeqCst) == key
                && !self.shared.stopping.load(Ordering::SeqCst)
            {
                std::thread::sleep(Duration::from_millis(50));
            }
            return Err(navthinker_collective::CollectiveError::Aborted.into());
        }
        Ok(Ring::form(&self.listener, &place, &opts, abort)?)
    }

    /// Make every rank's state identical at the start of a generation: the
    /// checkpoint of a resumed job; else the newest state any member holds
    /// (ranks compare their updates, the newest one sends its state down the
    /// ring); else, when no member holds a usable state (all new, or all hit
    /// by a fault inside an optimizer step), the run's newest checkpoint.
    pub(crate) fn sync_state(
        &mut self,
        a: &pb::Assignment,
        ring: &mut Ring,
        shard: Arc<Dataset>,
    ) -> Result<String> {
        let rank = a.rank as u64;
        let usable = self.usable;
        let Some(t) = self.rank_state.as_mut() else {
            return Err(WorkerError::Job("a state sync without a training state".into()));
        };
        let source;
        if !a.resume_checkpoint.is_empty() {
            let p = Path::new(&a.resume_checkpoint);
            let ck = read_checkpoint(p)?;
            t.restore(&ck, p, rank)?;
            source = format!("checkpoint {}", p.display());
        } else {
            let mine = if usable { t.learner.update as f64 } else { -1.0 };
            let all = ring.all_gather(&[mine])?;
            let at: Vec<f64> = all.iter().map(|v| v.first().copied().unwrap_or(-1.0)).collect();
            let best = (0..at.len()).fold(0, |b, r| if at[r] > at[b] { r } else { b });
            let newest = if at[best] < 0.0 {
                newest_checkpoint(&self.run_dir.join("checkpoints"))?
            } else {
                None
            };
            if let Some((p, ck, _)) = newest {
                tracing::warn!("no member holds a usable state: loading {}", p.display());
                t.restore(&ck, &p, rank)?;
                source = format!("checkpoint {}", p.display());
            } else {
                let t0 = Instant::now();
                let data = if rank as usize == best {
                    Some(checkpoint_bytes(&t.snapshot()?)?)
                } else {
                    None
                };
                let bytes = ring.broadcast(best, data)?;
                if rank as usize == best {
                    t.learner.set_stream_offset(rank);
                } else {
                    let what = format!("rank {best}'s state");
                    let ck = parse_checkpoint(&bytes, Path::new(&what))?;
                    t.restore(&ck, Path::new(&what), rank)?;
                }
                tracing::debug!(
                    "state sync from rank {best}: {} bytes in {:.3} s",
                    bytes.len(),
                    t0.elapsed().as_secs_f64()
                );
                source = if at[best] < 0.0 { "fresh".to_string() } else { format!("rank {best}") };
            }
        }
        t.reset_envs(Some(shard), rank)?;
        self.usable = true;
        Ok(source)
    }
}
