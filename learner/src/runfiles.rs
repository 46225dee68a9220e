//! A run's files in MCAP: `metrics.mcap` (JSON messages with JSON schemas,
//! plus `foxglove.RawImage` frames in Foxglove's JSON encoding) and
//! `checkpoints/ckpt-<update>.mcap` (records as attachments, a `resume`
//! metadata record). Checkpoints are written atomically (temp file, fsync,
//! rename, directory fsync); attachments carry CRCs, which reading checks.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::LearnerError;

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

fn mcap_err(path: &Path, e: impl std::fmt::Display) -> LearnerError {
    LearnerError::file(path, format!("MCAP: {e}"))
}

/// A new uncompressed MCAP file at `path`.
fn create_mcap(path: &Path) -> Result<mcap::Writer<BufWriter<File>>, LearnerError> {
    let f = File::create(path).map_err(|e| LearnerError::io(path, e))?;
    mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .library(concat!("navthinker ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(f))
        .map_err(|e| mcap_err(path, e))
}

/// Nanoseconds since the Unix epoch.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Standard base64 (RFC 4648, with padding).
pub fn base64(data: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(data.len().div_ceil(3) * 4);
    for c in data.chunks(3) {
        let b = [c[0], *c.get(1).unwrap_or(&0), *c.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for (i, sh) in [18, 12, 6, 0].into_iter().enumerate() {
            s.push(if i <= c.len() { T[((n >> sh) & 63) as usize] as char } else { '=' });
        }
    }
    s
}

/// The metrics file of a run, open for writing.
pub struct MetricsWriter {
    w: mcap::Writer<BufWriter<File>>,
    channels: BTreeMap<&'static str, u16>,
    seq: u32,
    path: PathBuf,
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
    pub fn create(path: &Path, keep_until: Option<u64>) -> Result<MetricsWriter, LearnerError> {
        let old = match keep_until {
            Some(_) if path.exists() => Some(std::fs::read(path).map_err(|e| LearnerError::io(path, e))?),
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
        let mut mw = MetricsWriter { w, channels, seq: 0, path: path.to_path_buf() };
        if let (Some(bytes), Some(until)) = (old, keep_until) {
            let mut copied = 0usize;
            for m in mcap::MessageStream::new(&bytes).map_err(|e| mcap_err(path, e))? {
                let Ok(m) = m else { break };
                let Some(&ch) = mw.channels.get(m.channel.topic.as_str()) else { continue };
                let upd = serde_json::from_slice::<Value>(&m.data).ok().and_then(|v| v.get("update").and_then(Value::as_u64));
                if upd.is_some_and(|u| u > until) {
                    continue;
                }
                mw.raw(ch, m.log_time, &m.data)?;
                copied += 1;
            }
            tracing::info!("{}: kept {copied} messages up to update {until}", path.display());
        }
        std::fs::rename(&tmp, path).map_err(|e| LearnerError::io(path, e))?;
        Ok(mw)
    }

    fn raw(&mut self, channel_id: u16, log_time: u64, data: &[u8]) -> Result<(), LearnerError> {
        self.seq += 1;
        let h = mcap::records::MessageHeader { channel_id, sequence: self.seq, log_time, publish_time: log_time };
        self.w.write_to_known_channel(&h, data).map_err(|e| mcap_err(&self.path, e))
    }

    /// A JSON message on one of [`CHANNELS`].
    pub fn json(&mut self, topic: &str, msg: &Value) -> Result<(), LearnerError> {
        let ch = *self.channels.get(topic).ok_or_else(|| LearnerError::file(&self.path, format!("no channel {topic}")))?;
        let data = serde_json::to_vec(msg).map_err(|e| mcap_err(&self.path, e))?;
        self.raw(ch, now_ns(), &data)
    }

    /// End the current chunk and push it to the file, so a running (or
    /// killed) run's metrics can be read up to here.
    pub fn flush(&mut self) -> Result<(), LearnerError> {
        self.w.flush().map_err(|e| mcap_err(&self.path, e))
    }

    /// Write the summary and close the file.
    pub fn finish(mut self) -> Result<(), LearnerError> {
        self.w.finish().map_err(|e| mcap_err(&self.path, e))?;
        Ok(())
    }
}

/// What a checkpoint holds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Checkpoint {
    /// The `resume` metadata record (update count, env steps, RNG state, config, hash, …).
    pub resume: BTreeMap<String, String>,
    /// Named burnpack records: `policy.bpk`, `policy-optim.bpk`, `world-model.bpk`, …
    pub records: BTreeMap<String, Vec<u8>>,
}

/// `dir/ckpt-<update>.mcap`.
pub fn checkpoint_path(dir: &Path, update: u64) -> PathBuf {
    dir.join(format!("ckpt-{update}.mcap"))
}

/// A checkpoint as the bytes of an MCAP file (what is written to disk, and
/// what rank 0 sends down the ring when a generation starts).
pub fn checkpoint_bytes(ck: &Checkpoint) -> Result<Vec<u8>, LearnerError> {
    let what = Path::new("checkpoint");
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .library(concat!("navthinker ", env!("CARGO_PKG_VERSION")))
        .create(std::io::Cursor::new(Vec::new()))
        .map_err(|e| mcap_err(what, e))?;
    let t = now_ns();
    for (name, data) in &ck.records {
        let a = mcap::Attachment { log_time: t, create_time: t, name: name.clone(), media_type: "application/x-burnpack".into(), data: Cow::Borrowed(data) };
        w.attach(&a).map_err(|e| mcap_err(what, e))?;
    }
    w.write_metadata(&mcap::records::Metadata { name: "resume".into(), metadata: ck.resume.clone() }).map_err(|e| mcap_err(what, e))?;
    w.finish().map_err(|e| mcap_err(what, e))?;
    Ok(w.into_inner().into_inner())
}

/// Write a checkpoint atomically and keep the newest `keep` of the directory.
pub fn write_checkpoint(dir: &Path, update: u64, ck: &Checkpoint, keep: usize) -> Result<PathBuf, LearnerError> {
    std::fs::create_dir_all(dir).map_err(|e| LearnerError::io(dir, e))?;
    let path = checkpoint_path(dir, update);
    let tmp = dir.join(format!(".ckpt-{update}.mcap.tmp"));
    let bytes = checkpoint_bytes(ck)?;
    {
        let mut f = File::create(&tmp).map_err(|e| LearnerError::io(&tmp, e))?;
        f.write_all(&bytes).map_err(|e| LearnerError::io(&tmp, e))?;
        f.sync_all().map_err(|e| LearnerError::io(&tmp, e))?;
    }
    std::fs::rename(&tmp, &path).map_err(|e| LearnerError::io(&path, e))?;
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    let all = list_checkpoints(dir)?;
    for (_, old) in all.iter().rev().skip(keep) {
        let _ = std::fs::remove_file(old);
    }
    Ok(path)
}

/// Checkpoints in `dir` as `(update, path)`, oldest first.
pub fn list_checkpoints(dir: &Path) -> Result<Vec<(u64, PathBuf)>, LearnerError> {
    let mut v = Vec::new();
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(v),
        Err(e) => return Err(LearnerError::io(dir, e)),
    };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(u) = name.strip_prefix("ckpt-").and_then(|s| s.strip_suffix(".mcap")).and_then(|s| s.parse::<u64>().ok()) {
            v.push((u, e.path()));
        }
    }
    v.sort();
    Ok(v)
}

/// Read and check one checkpoint (attachment CRCs, the `resume` record).
pub fn read_checkpoint(path: &Path) -> Result<Checkpoint, LearnerError> {
    let bytes = std::fs::read(path).map_err(|e| LearnerError::io(path, e))?;
    parse_checkpoint(&bytes, path)
}

/// Parse and check checkpoint bytes; `path` names them in errors.
pub fn parse_checkpoint(bytes: &[u8], path: &Path) -> Result<Checkpoint, LearnerError> {
    let summary = mcap::Summary::read(bytes).map_err(|e| mcap_err(path, e))?.ok_or_else(|| LearnerError::file(path, "MCAP file has no summary (not finished?)"))?;
    let mut ck = Checkpoint::default();
    for idx in &summary.attachment_indexes {
        let a = mcap::read::attachment(bytes, idx).map_err(|e| mcap_err(path, format!("attachment `{}`: {e}", idx.name)))?;
        ck.records.insert(a.name, a.data.into_owned());
    }
    let meta = summary.metadata_indexes.iter().find(|m| m.name == "resume").ok_or_else(|| LearnerError::file(path, "no `resume` metadata record"))?;
    ck.resume = mcap::read::metadata(bytes, meta).map_err(|e| mcap_err(path, e))?.metadata;
    Ok(ck)
}

/// The newest checkpoint of `dir` that reads back; unreadable ones are
/// skipped with a warning (returned as the second value).
pub fn newest_checkpoint(dir: &Path) -> Result<Option<(PathBuf, Checkpoint, Vec<String>)>, LearnerError> {
    let mut warnings = Vec::new();
    for (_, p) in list_checkpoints(dir)?.into_iter().rev() {
        match read_checkpoint(&p) {
            Ok(ck) => return Ok(Some((p, ck, warnings))),
            Err(e) => {
                tracing::warn!("skipping checkpoint: {e}");
                warnings.push(e.to_string());
            }
        }
    }
    Ok(None)
}

/// Write `data` to `path` atomically (temp file, fsync, rename).
pub fn write_atomic(path: &Path, data: &[u8]) -> Result<(), LearnerError> {
    let tmp = path.with_extension("tmp");
    let mut f = File::create(&tmp).map_err(|e| LearnerError::io(&tmp, e))?;
    f.write_all(data).and_then(|_| f.sync_all()).map_err(|e| LearnerError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| LearnerError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foo"), "Zm9v");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
    }

    #[test]
    fn checkpoints_round_trip_rotate_and_skip_corrupt_files() {
        let dir = std::env::temp_dir().join(format!("navthinker-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mk = |u: u64| Checkpoint {
            resume: BTreeMap::from([("update".to_string(), u.to_string())]),
            records: BTreeMap::from([("policy.bpk".to_string(), vec![u as u8; 1000])]),
        };
        for u in [1, 2, 3, 10] {
            write_checkpoint(&dir, u, &mk(u), 3).unwrap();
        }
        let list: Vec<u64> = list_checkpoints(&dir).unwrap().into_iter().map(|(u, _)| u).collect();
        assert_eq!(list, vec![2, 3, 10], "keeps the newest 3, sorted numerically");
        assert_eq!(read_checkpoint(&checkpoint_path(&dir, 3)).unwrap(), mk(3));
        // Flip one byte inside the newest checkpoint's attachment payload: its CRC fails.
        let p = checkpoint_path(&dir, 10);
        let mut b = std::fs::read(&p).unwrap();
        let at = b.windows(4).position(|w| w == [10, 10, 10, 10]).unwrap() + 500;
        b[at] ^= 0xff;
        std::fs::write(&p, &b).unwrap();
        assert!(read_checkpoint(&p).is_err());
        let (path, ck, warn) = newest_checkpoint(&dir).unwrap().unwrap();
        assert_eq!(path, checkpoint_path(&dir, 3));
        assert_eq!(ck, mk(3));
        assert_eq!(warn.len(), 1, "{warn:?}");
        // A truncated file (a crash mid-write without the atomic rename) is skipped too.
        std::fs::write(checkpoint_path(&dir, 11), &b[..b.len() / 2]).unwrap();
        assert_eq!(newest_checkpoint(&dir).unwrap().unwrap().0, checkpoint_path(&dir, 3));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn metrics_resume_keeps_messages_up_to_the_checkpoint() {
        let dir = std::env::temp_dir().join(format!("navthinker-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("metrics.mcap");
        let mut w = MetricsWriter::create(&p, None).unwrap();
        for u in 1..=5u64 {
            w.json("/train/stats", &serde_json::json!({"update": u, "env_step": u * 10})).unwrap();
        }
        w.json("/images/depth", &crate::trainer::raw_image("robot0", 2, &[0.0, 0.25, 0.5, 1.0], serde_json::json!({"update": 5}))).unwrap();
        w.finish().unwrap();
        let mut w = MetricsWriter::create(&p, Some(3)).unwrap();
        w.json("/train/stats", &serde_json::json!({"update": 4, "env_step": 40})).unwrap();
        w.finish().unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let ups: Vec<u64> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| serde_json::from_slice::<Value>(&m.unwrap().data).unwrap()["update"].as_u64().unwrap())
            .collect();
        assert_eq!(ups, vec![1, 2, 3, 4]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
