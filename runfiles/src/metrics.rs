//! `metrics.mcap`: the channels, the writer, and where a run's messages go.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::RunsError;

/// Channels of `metrics.mcap`: topic, schema name, JSON schema.
pub const CHANNELS: [(&str, &str, &str); 7] = [
    ("/train/stats", "navthinker.TrainStats", r#"{"type":"object","description":"One PPO update: losses/*, charts/* and worldmodel/* keyed by env_step","properties":{"update":{"type":"integer"},"env_step":{"type":"integer"}},"required":["update","env_step"]}"#),
    ("/train/episodes", "navthinker.Episode", r#"{"type":"object","description":"One finished training episode: its metrics per robot","properties":{"env_step":{"type":"integer"},"episode_id":{"type":"string"},"scene_id":{"type":"string"},"robots":{"type":"array"}},"required":["env_step","robots"]}"#),
    ("/worldmodel/eval", "navthinker.WorldModelEval", r#"{"type":"object","description":"Held-out world-model metrics","properties":{"env_step":{"type":"integer"},"cos_sim":{"type":"number"},"depth_rmse":{"type":"number"},"ade":{"type":"number"},"fde":{"type":"number"}},"required":["env_step"]}"#),
    ("/eval/val", "navthinker.Evaluation", r#"{"type":"object","description":"Evaluation of the current policy on the held-out episodes (rates in [0, 1])","properties":{"env_step":{"type":"integer"},"sr":{"type":"number"},"spl":{"type":"number"},"psc":{"type":"number"},"h_coll":{"type":"number"}},"required":["env_step","sr"]}"#),
    ("/cluster/generations", "navthinker.Generation", r#"{"type":"object","description":"A new generation of the cluster: its members, ranks and scene shards","properties":{"generation":{"type":"integer"},"update":{"type":"integer"},"world":{"type":"integer"},"members":{"type":"array"}},"required":["generation","world"]}"#),
    ("/images/depth", "foxglove.RawImage", RAW_IMAGE_SCHEMA),
    ("/images/predicted_depth", "foxglove.RawImage", RAW_IMAGE_SCHEMA),
];

/// Foxglove's `RawImage` as a JSON schema (bytes are base64 in JSON).
const RAW_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.RawImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"width":{"type":"integer"},"height":{"type":"integer"},"encoding":{"type":"string"},"step":{"type":"integer"},"data":{"type":"string","contentEncoding":"base64"}}}"#;

/// A new uncompressed MCAP file at `path`.
fn create_mcap(path: &Path) -> Result<mcap::Writer<BufWriter<File>>, RunsError> {
    let f = File::create(path).map_err(|e| RunsError::io(path, e))?;
    mcap_writer(BufWriter::new(f), path)
}

/// Nanoseconds since the Unix epoch.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// The metrics file of a run, open for writing.
pub struct MetricsWriter {
    w: mcap::Writer<BufWriter<File>>,
    channels: BTreeMap<&'static str, u16>,
    seq: u32,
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
        let old = match keep_until {
            Some(_) if path.exists() => Some(std::fs::read(path).map_err(|e| RunsError::io(path, e))?),
            _ => None,
        };
        let tmp = path.with_extension("mcap.tmp");
        let mut w = create_mcap(&tmp)?;
        let mut channels = BTreeMap::new();
        for (topic, schema, json) in CHANNELS {
            let s = w.add_schema(schema, "jsonschema", json.as_bytes()).map_err(|e| mcap_err(&tmp, e))?;
            let c = w.add_channel(s, topic, "json", &BTreeMap::new()).map_err(|e| mcap_err(&tmp, e))?;
            channels.insert(topic, c);
        }
        let mut mw = MetricsWriter { w, channels, seq: 0, path: path.to_path_buf(), set_aside: None };
        let mut unreadable = None;
        if let (Some(bytes), Some(until)) = (old, keep_until) {
            let mut copied = 0usize;
            match mcap::MessageStream::new(&bytes) {
                Err(e) => unreadable = Some(e.to_string()),
                Ok(stream) => {
                    for m in stream {
                        // A file cut short by a crash ends in an error: what came before it is kept.
                        let m = match m {
                            Ok(m) => m,
                            Err(e) => {
                                if copied == 0 {
                                    unreadable = Some(e.to_string());
                                }
                                break;
                            }
                        };
                        let Some(&ch) = mw.channels.get(m.channel.topic.as_str()) else { continue };
                        let upd = serde_json::from_slice::<Value>(&m.data).ok().and_then(|v| v.get("update").and_then(Value::as_u64));
                        if upd.is_some_and(|u| u > until) {
                            continue;
                        }
                        mw.raw(ch, m.log_time, &m.data)?;
                        copied += 1;
                    }
                }
            }
            tracing::info!("{}: kept {copied} messages up to update {until}", path.display());
        }
        if let Some(why) = unreadable {
            // Nothing of the old file could be read: keep it, under a name of its own, rather than lose it.
            let aside = (0..).map(|i| path.with_extension(if i == 0 { "mcap.unreadable".to_string() } else { format!("mcap.unreadable.{i}") })).find(|p| !p.exists()).unwrap_or_else(|| path.with_extension("mcap.unreadable"));
            std::fs::rename(path, &aside).map_err(|e| RunsError::io(&aside, e))?;
            tracing::warn!("{}: not readable ({why}); kept as {} and started a new file", path.display(), aside.display());
            mw.set_aside = Some(aside);
        }
        std::fs::rename(&tmp, path).map_err(|e| RunsError::io(path, e))?;
        Ok(mw)
    }

    /// Where [`MetricsWriter::create`] moved an old file it could not read
    /// anything from (kept, not replaced), if it did.
    pub fn set_aside(&self) -> Option<&Path> {
        self.set_aside.as_deref()
    }

    fn raw(&mut self, channel_id: u16, log_time: u64, data: &[u8]) -> Result<(), RunsError> {
        self.seq += 1;
        let h = mcap::records::MessageHeader { channel_id, sequence: self.seq, log_time, publish_time: log_time };
        self.w.write_to_known_channel(&h, data).map_err(|e| mcap_err(&self.path, e))
    }

    /// A JSON message on one of [`CHANNELS`].
    pub fn json(&mut self, topic: &str, msg: &Value) -> Result<(), RunsError> {
        let ch = *self.channels.get(topic).ok_or_else(|| RunsError::file(&self.path, format!("no channel {topic}")))?;
        let data = serde_json::to_vec(msg).map_err(|e| mcap_err(&self.path, e))?;
        self.raw(ch, now_ns(), &data)
    }

    /// End the current chunk and push it to the file, so a running (or
    /// killed) run's metrics can be read up to here.
    pub fn flush(&mut self) -> Result<(), RunsError> {
        self.w.flush().map_err(|e| mcap_err(&self.path, e))
    }

    /// Write the summary and close the file.
    pub fn finish(mut self) -> Result<(), RunsError> {
        self.w.finish().map_err(|e| mcap_err(&self.path, e))?;
        Ok(())
    }
}


/// Where a run's metrics messages go: the run's `metrics.mcap` in one
/// process, a buffer sent to the coordinator in the cluster.
pub trait MetricsSink {
    fn json(&mut self, topic: &str, msg: &Value) -> Result<(), RunsError>;
}

impl MetricsSink for MetricsWriter {
    fn json(&mut self, topic: &str, msg: &Value) -> Result<(), RunsError> {
        MetricsWriter::json(self, topic, msg)
    }
}

/// Messages kept in memory (a worker's share of an update, sent to the coordinator).
#[derive(Debug, Default)]
pub struct BufferedSink {
    pub messages: Vec<(String, Value)>,
}

impl MetricsSink for BufferedSink {
    fn json(&mut self, topic: &str, msg: &Value) -> Result<(), RunsError> {
        self.messages.push((topic.to_string(), msg.clone()));
        Ok(())
    }
}

pub(crate) fn mcap_err(path: &Path, e: impl std::fmt::Display) -> RunsError {
    RunsError::file(path, format!("MCAP: {e}"))
}

/// A new uncompressed MCAP writer over `w`.
pub(crate) fn mcap_writer<W: std::io::Write + std::io::Seek>(w: W, path: &Path) -> Result<mcap::Writer<W>, RunsError> {
    mcap::WriteOptions::new().compression(None).profile("").library(concat!("navthinker ", env!("CARGO_PKG_VERSION"))).create(w).map_err(|e| mcap_err(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_resume_keeps_messages_up_to_the_checkpoint() {
        let dir = std::env::temp_dir().join(format!("navthinker-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_default();
        let p = dir.join("metrics.mcap");
        let mut w = MetricsWriter::create(&p, None).expect("create");
        for u in 1..=5u64 {
            w.json("/train/stats", &serde_json::json!({"update": u, "env_step": u * 10})).expect("write");
        }
        w.json("/images/depth", &crate::raw_image("robot0", 2, &[0.0, 0.25, 0.5, 1.0], serde_json::json!({"update": 5}))).expect("image");
        w.finish().expect("finish");
        let mut w = MetricsWriter::create(&p, Some(3)).expect("reopen");
        w.json("/train/stats", &serde_json::json!({"update": 4, "env_step": 40})).expect("write");
        assert!(w.json("/no/such/topic", &serde_json::json!({})).is_err());
        w.finish().expect("finish");
        let bytes = std::fs::read(&p).expect("read");
        let ups: Vec<u64> = mcap::MessageStream::new(&bytes)
            .expect("mcap")
            .map(|m| serde_json::from_slice::<Value>(&m.expect("message").data).expect("json")["update"].as_u64().unwrap_or(0))
            .collect();
        assert_eq!(ups, vec![1, 2, 3, 4]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_unreadable_old_file_is_kept_aside_not_replaced() {
        let dir = std::env::temp_dir().join(format!("navthinker-metrics-aside-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_default();
        let p = dir.join("metrics.mcap");
        for (i, old) in [b"not an mcap file at all".to_vec(), Vec::new()].into_iter().enumerate() {
            std::fs::write(&p, &old).expect("write");
            let mut w = MetricsWriter::create(&p, Some(3)).expect("resume over an unreadable file");
            let aside = w.set_aside().expect("set aside").to_path_buf();
            assert_eq!(std::fs::read(&aside).expect("kept"), old, "the old bytes, untouched");
            assert!(aside.to_string_lossy().ends_with(if i == 0 { ".mcap.unreadable" } else { ".mcap.unreadable.1" }), "{}", aside.display());
            w.json("/train/stats", &serde_json::json!({"update": 4, "env_step": 40})).expect("write");
            w.finish().expect("finish");
            assert!(mcap::Summary::read(&std::fs::read(&p).expect("read")).expect("mcap").is_some(), "a new, valid file");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
