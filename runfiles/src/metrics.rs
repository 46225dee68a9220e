//! `metrics.mcap`: the channels, the writer, and where a run's messages go.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::RunsError;
use crate::topics::{self, Metric};

/// Channels of `metrics.mcap`: topic, schema name, JSON schema.
pub const CHANNELS: [(&str, &str, &str); 9] = [
    (
        topics::TRAIN_STATS,
        "navthinker.TrainStats",
        r#"{"type":"object","description":"One PPO update: losses/*, charts/* and worldmodel/* keyed by env_step","properties":{"update":{"type":"integer"},"env_step":{"type":"integer"}},"required":["update","env_step"]}"#,
    ),
    (
        topics::TRAIN_EPISODES,
        "navthinker.Episode",
        r#"{"type":"object","description":"One finished training episode: its metrics per robot","properties":{"env_step":{"type":"integer"},"episode_id":{"type":"string"},"scene_id":{"type":"string"},"robots":{"type":"array"}},"required":["env_step","robots"]}"#,
    ),
    (
        topics::WORLD_MODEL_EVAL,
        "navthinker.WorldModelEval",
        r#"{"type":"object","description":"Held-out world-model metrics","properties":{"env_step":{"type":"integer"},"cos_sim":{"type":"number"},"depth_rmse":{"type":"number"},"ade":{"type":"number"},"fde":{"type":"number"}},"required":["env_step"]}"#,
    ),
    (
        topics::WORLD_MODEL_WARMUP,
        "navthinker.WorldModelWarmup",
        r#"{"type":"object","description":"Where a warm-up stage of the world model ended (encoder_pretrain: depth_l1, frames; warmup_train: latent, depth, trajectory)","properties":{"stage":{"type":"string"},"depth_l1":{"type":"number"},"frames":{"type":"integer"},"latent":{"type":"number"},"depth":{"type":"number"},"trajectory":{"type":"number"}},"required":["stage"]}"#,
    ),
    (
        topics::EVAL_VAL,
        "navthinker.Evaluation",
        r#"{"type":"object","description":"Evaluation of the current policy on the held-out episodes (rates in [0, 1])","properties":{"env_step":{"type":"integer"},"sr":{"type":"number"},"spl":{"type":"number"},"psc":{"type":"number"},"h_coll":{"type":"number"}},"required":["env_step","sr"]}"#,
    ),
    (
        topics::CLUSTER_GENERATIONS,
        "navthinker.Generation",
        r#"{"type":"object","description":"A new generation of the cluster: its members, ranks and scene shards","properties":{"generation":{"type":"integer"},"update":{"type":"integer"},"world":{"type":"integer"},"members":{"type":"array"}},"required":["generation","world"]}"#,
    ),
    (topics::IMAGES_DEPTH, "foxglove.RawImage", RAW_IMAGE_SCHEMA),
    (topics::IMAGES_PREDICTED_DEPTH, "foxglove.RawImage", RAW_IMAGE_SCHEMA),
    (topics::WORLD_MODEL_IMAGINED, "foxglove.RawImage", RAW_IMAGE_SCHEMA),
];

/// Foxglove's `RawImage` as a JSON schema (bytes are base64 in JSON).
pub const RAW_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.RawImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"width":{"type":"integer"},"height":{"type":"integer"},"encoding":{"type":"string"},"step":{"type":"integer"},"data":{"type":"string","contentEncoding":"base64"}}}"#;

/// The file under a metrics writer. In the unit tests it can be told to
/// fail after some bytes, as a full disk does.
struct Sink {
    file: File,
    #[cfg(test)]
    budget: Option<std::sync::Arc<std::sync::atomic::AtomicU64>>,
}

impl std::io::Write for Sink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        #[cfg(test)]
        if let Some(b) = &self.budget {
            let left = b.load(std::sync::atomic::Ordering::SeqCst);
            if (buf.len() as u64) > left {
                return Err(std::io::Error::from_raw_os_error(28)); // ENOSPC
            }
            b.fetch_sub(buf.len() as u64, std::sync::atomic::Ordering::SeqCst);
        }
        self.file.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl std::io::Seek for Sink {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

/// A new uncompressed MCAP file at `path`.
fn create_mcap(path: &Path) -> Result<mcap::Writer<BufWriter<Sink>>, RunsError> {
    let file = File::create(path).map_err(|e| RunsError::io(path, e))?;
    let sink = Sink {
        file,
        #[cfg(test)]
        budget: test_budget::get(),
    };
    mcap_writer(BufWriter::new(sink), path)
}

/// Nanoseconds since the Unix epoch.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Which messages of an existing file a new writer keeps.
#[derive(Clone, Copy)]
enum Keep {
    /// Those of updates up to this one (a resume).
    UpTo(u64),
    /// Those with a sequence number up to this one (a rebuild after a failed write).
    Written(u32),
}

/// Messages held in memory after a failed write, at most (beyond that
/// writes fail: the run's metrics cannot be kept any longer).
pub const BACKLOG_MAX: usize = 100_000;

/// The metrics file of a run, open for writing.
///
/// A write that fails (a full disk) loses nothing: the writer keeps every
/// message not yet known to be in the file, and at the next
/// [`MetricsWriter::flush`] rebuilds the file from what it holds plus those
/// messages (up to [`BACKLOG_MAX`] of them wait in memory meanwhile).
pub struct MetricsWriter {
    w: Option<mcap::Writer<BufWriter<Sink>>>,
    channels: BTreeMap<&'static str, u16>,
    seq: u32,
    /// Sequence number of the last message the file is known to hold (its last flush).
    flushed: u32,
    /// Messages since the last flush: `(channel, log time, data)`.
    unflushed: Vec<(u16, u64, Vec<u8>)>,
    /// Why the file is not being written to (a failed write), until it is rebuilt.
    broken: Option<String>,
    path: PathBuf,
    set_aside: Option<PathBuf>,
}

impl std::fmt::Debug for MetricsWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MetricsWriter").field("path", &self.path).finish_non_exhaustive()
    }
}

impl MetricsWriter {
    /// Create `path`. When resuming, the messages of the existing file with
    /// `update ≤ keep_until` are copied first (a file cut short by a crash is
    /// read as far as it goes); the new file replaces the old one atomically.
    pub fn create(path: &Path, keep_until: Option<u64>) -> Result<MetricsWriter, RunsError> {
        let mut mw = MetricsWriter {
            w: None,
            channels: BTreeMap::new(),
            seq: 0,
            flushed: 0,
            unflushed: Vec::new(),
            broken: None,
            path: path.to_path_buf(),
            set_aside: None,
        };
        mw.open(keep_until.map(Keep::UpTo))?;
        Ok(mw)
    }

    /// (Re)build the file: a new one at a temporary path with the kept
    /// messages of the old one, renamed over it.
    fn open(&mut self, keep: Option<Keep>) -> Result<(), RunsError> {
        let path = self.path.clone();
        let old = match keep {
            Some(_) if path.exists() => {
                Some(std::fs::read(&path).map_err(|e| RunsError::io(&path, e))?)
            }
            _ => None,
        };
        let tmp = path.with_extension("mcap.tmp");
        let abandon = |mw: &mut MetricsWriter, e: RunsError| {
            mw.w = None;
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        };
        let unreadable = match self.build(&tmp, old.as_deref(), keep) {
            Ok(u) => u,
            Err(e) => return abandon(self, e),
        };
        if let Some(why) = unreadable {
            // Nothing of the old file could be read: keep it, under a name of its own, rather than lose it.
            let aside = (0..)
                .map(|i| {
                    path.with_extension(if i == 0 {
                        "mcap.unreadable".to_string()
                    } else {
                        format!("mcap.unreadable.{i}")
                    })
                })
                .find(|p| !p.exists())
                .unwrap_or_else(|| path.with_extension("mcap.unreadable"));
            std::fs::rename(&path, &aside).map_err(|e| RunsError::io(&aside, e))?;
            tracing::warn!(
                "{}: not readable ({why}); kept as {} and started a new file",
                path.display(),
                aside.display()
            );
            self.set_aside = Some(aside);
        }
        if let Err(e) = std::fs::rename(&tmp, &path) {
            return abandon(self, RunsError::io(&path, e));
        }
        // What was copied is in the file: a later rebuild keeps it.
        self.flushed = self.seq;
        self.unflushed.clear();
        Ok(())
    }

    /// Write the schemas, channels and kept messages of `old` to a new file
    /// at `tmp`; `Some(why)` when `old` had nothing readable.
    fn build(
        &mut self,
        tmp: &Path,
        old: Option<&[u8]>,
        keep: Option<Keep>,
    ) -> Result<Option<String>, RunsError> {
        let mut w = create_mcap(tmp)?;
        // The same channel ids every time (the same order): messages kept in memory keep theirs.
        let mut channels = BTreeMap::new();
        for (topic, schema, json) in CHANNELS {
            let s = w
                .add_schema(schema, "jsonschema", json.as_bytes())
                .map_err(|e| mcap_err(tmp, e))?;
            let c =
                w.add_channel(s, topic, "json", &BTreeMap::new()).map_err(|e| mcap_err(tmp, e))?;
            channels.insert(topic, c);
        }
        self.channels = channels;
        self.w = Some(w);
        self.seq = 0;
        let mut unreadable = None;
        if let (Some(bytes), Some(keep)) = (old, keep) {
            let mut copied = 0usize;
            match mcap::MessageStream::new(bytes) {
                Err(e) => unreadable = Some(e.to_string()),
                Ok(stream) => {
                    for m in stream {
                        // A file cut short by a crash (or a failed write) ends in an error: what came before it is kept.
                        let m = match m {
                            Ok(m) => m,
                            Err(e) => {
                                if copied == 0 && matches!(keep, Keep::UpTo(_)) {
                                    unreadable = Some(e.to_string());
                                }
                                break;
                            }
                        };
                        let Some(&ch) = self.channels.get(m.channel.topic.as_str()) else {
                            continue;
                        };
                        let kept = match keep {
                            Keep::UpTo(until) => serde_json::from_slice::<Value>(&m.data)
                                .ok()
                                .and_then(|v| v.get("update").and_then(Value::as_u64))
                                .is_none_or(|u| u <= until),
                            Keep::Written(last) => m.sequence <= last,
                        };
                        if kept {
                            self.raw(ch, m.log_time, &m.data)?;
                            copied += 1;
                        }
                    }
                }
            }
            if let Keep::UpTo(until) = keep {
                tracing::info!(
                    "{}: kept {copied} messages up to update {until}",
                    self.path.display()
                );
            }
        }
        // The copied messages reach the file before it replaces the old one.
        if let Some(w) = self.w.as_mut() {
            w.flush().map_err(|e| mcap_err(tmp, e))?;
        }
        Ok(unreadable)
    }

    /// Where [`MetricsWriter::create`] moved an old file it could not read
    /// anything from (kept, not replaced), if it did.
    pub fn set_aside(&self) -> Option<&Path> {
        self.set_aside.as_deref()
    }

    /// Messages waiting in memory for the file to be writable again.
    pub fn pending(&self) -> usize {
        if self.broken.is_some() { self.unflushed.len() } else { 0 }
    }

    fn raw(&mut self, channel_id: u16, log_time: u64, data: &[u8]) -> Result<(), RunsError> {
        self.seq += 1;
        let h = mcap::records::MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time,
            publish_time: log_time,
        };
        let w = self.w.as_mut().ok_or_else(|| RunsError::file(&self.path, "not open"))?;
        w.write_to_known_channel(&h, data).map_err(|e| mcap_err(&self.path, e))
    }

    /// A JSON message on one of [`CHANNELS`].
    pub fn json(&mut self, topic: &str, msg: &Value) -> Result<(), RunsError> {
        let ch = *self
            .channels
            .get(topic)
            .ok_or_else(|| RunsError::file(&self.path, format!("no channel {topic}")))?;
        let data = serde_json::to_vec(msg).map_err(|e| mcap_err(&self.path, e))?;
        let t = now_ns();
        if let Some(why) = &self.broken {
            if self.unflushed.len() >= BACKLOG_MAX {
                return Err(RunsError::file(
                    &self.path,
                    format!(
                        "{BACKLOG_MAX} messages wait for the file to be writable again ({why}): no more are kept"
                    ),
                ));
            }
            self.unflushed.push((ch, t, data));
            return Ok(());
        }
        let written = self.raw(ch, t, &data);
        self.unflushed.push((ch, t, data));
        if let Err(e) = written {
            self.fail(&e);
        }
        Ok(())
    }

    /// A write failed: stop writing to the file, keep the messages.
    fn fail(&mut self, e: &RunsError) {
        tracing::warn!(
            "{e}: the messages are kept in memory and the file is rebuilt at the next flush"
        );
        self.broken = Some(e.to_string());
        self.w = None;
    }

    /// After a failed write: the file rebuilt from what it holds up to its
    /// last flush, and the messages since written again.
    fn reopen(&mut self) -> Result<(), RunsError> {
        let (flushed, backlog) = (self.flushed, std::mem::take(&mut self.unflushed));
        let rebuilt = self.open(Some(Keep::Written(flushed))).and_then(|()| {
            backlog.iter().try_for_each(|(ch, t, d)| self.raw(*ch, *t, d))?;
            self.w
                .as_mut()
                .ok_or_else(|| RunsError::file(&self.path, "not open"))?
                .flush()
                .map_err(|e| mcap_err(&self.path, e))
        });
        match rebuilt {
            Ok(()) => {
                tracing::info!(
                    "{}: writable again; {} kept messages written",
                    self.path.display(),
                    backlog.len()
                );
                self.broken = None;
                self.flushed = self.seq;
                self.unflushed.clear();
                Ok(())
            }
            Err(e) => {
                self.unflushed = backlog;
                self.broken = Some(e.to_string());
                self.w = None;
                Err(e)
            }
        }
    }

    /// End the current chunk and push it to the file, so a running (or
    /// killed) run's metrics can be read up to here. After a failed write
    /// this rebuilds the file; an error says the messages still wait.
    pub fn flush(&mut self) -> Result<(), RunsError> {
        if self.broken.is_some() {
            return self.reopen();
        }
        let r = match self.w.as_mut() {
            Some(w) => w.flush().map_err(|e| mcap_err(&self.path, e)),
            None => Err(RunsError::file(&self.path, "not open")),
        };
        match r {
            Ok(()) => {
                self.flushed = self.seq;
                self.unflushed.clear();
                Ok(())
            }
            Err(e) => {
                self.fail(&e);
                self.reopen()
            }
        }
    }

    /// Write the summary and close the file.
    pub fn finish(mut self) -> Result<(), RunsError> {
        if self.broken.is_some() {
            self.reopen()?;
        }
        let path = self.path.clone();
        let w = self.w.as_mut().ok_or_else(|| RunsError::file(&path, "not open"))?;
        w.finish().map_err(|e| mcap_err(&path, e))?;
        Ok(())
    }
}

#[cfg(test)]
mod test_budget {
    //! A byte budget for the files that this thread's writers create.
    use std::cell::RefCell;
    use std::sync::Arc;
    use std::sync::atomic::AtomicU64;

    thread_local!(static BUDGET: RefCell<Option<Arc<AtomicU64>>> = const { RefCell::new(None) });

    pub(super) fn set(b: Option<Arc<AtomicU64>>) {
        BUDGET.with(|c| *c.borrow_mut() = b);
    }
    pub(super) fn get() -> Option<Arc<AtomicU64>> {
        BUDGET.with(|c| c.borrow().clone())
    }
}

/// Where a run's metrics messages go: the run's `metrics.mcap` in one
/// process, a buffer sent to the coordinator in the cluster.
pub trait MetricsSink {
    fn write(&mut self, m: Metric) -> Result<(), RunsError>;
}

impl MetricsSink for MetricsWriter {
    fn write(&mut self, m: Metric) -> Result<(), RunsError> {
        self.json(m.topic(), &m.to_json())
    }
}

/// Messages kept in memory (a worker's share of an update, sent to the coordinator).
#[derive(Debug, Default)]
pub struct BufferedSink {
    pub messages: Vec<Metric>,
}

impl MetricsSink for BufferedSink {
    fn write(&mut self, m: Metric) -> Result<(), RunsError> {
        self.messages.push(m);
        Ok(())
    }
}

pub(crate) fn mcap_err(path: &Path, e: impl std::fmt::Display) -> RunsError {
    RunsError::file(path, format!("MCAP: {e}"))
}

/// A new uncompressed MCAP writer over `w`.
pub(crate) fn mcap_writer<W: std::io::Write + std::io::Seek>(
    w: W,
    path: &Path,
) -> Result<mcap::Writer<W>, RunsError> {
    mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .library(concat!("navthinker ", env!("CARGO_PKG_VERSION")))
        .create(w)
        .map_err(|e| mcap_err(path, e))
}

#[cfg(test)]
mod tests;
