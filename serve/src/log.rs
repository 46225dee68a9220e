//! A served session's log: one MCAP file per session (`--log-dir DIR`),
//! viewable in Foxglove and replayable like a training run's metrics.
//!
//! * `/serve/session`: once, at the start: the session, the robot's name,
//!   the sensor, the camera rule, the policy;
//! * `/serve/act`: every act: step, the robot's seq, the action, its
//!   probabilities, the value, the velocity command, the server's compute and
//!   queue time, the batch size, the lookahead summary when asked for;
//! * `/images/depth`: every act: the policy's input as a `foxglove.RawImage`
//!   (`32FC1`, depth / max depth), the frame after the camera rule.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use navthinker_proto::policy as pb;
use serde_json::{Value, json};

const ACT_SCHEMA: &str = r#"{"type":"object","description":"One act of a served session","properties":{"step":{"type":"integer"},"seq":{"type":"integer"},"action":{"type":"string"},"probs":{"type":"array"},"value":{"type":"number"},"compute_ms":{"type":"number"},"queue_ms":{"type":"number"}},"required":["step","action"]}"#;
const SESSION_SCHEMA: &str = r#"{"type":"object","description":"A served session: robot, sensor, camera rule, policy","properties":{"session_id":{"type":"string"},"robot":{"type":"string"},"camera_rule":{"type":"string"}},"required":["session_id"]}"#;

const ACTIONS: [&str; 4] = ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"];

/// One session's MCAP file, open for writing.
pub struct SessionLog {
    w: mcap::Writer<BufWriter<File>>,
    channels: [u16; 3],
    seq: u32,
    side: usize,
    pub path: PathBuf,
}

impl std::fmt::Debug for SessionLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionLog").field("path", &self.path).finish_non_exhaustive()
    }
}

fn err(path: &Path, e: impl std::fmt::Display) -> String {
    format!("{}: {e}", path.display())
}

impl SessionLog {
    /// `DIR/session-<id>.mcap`, starting with the session's description.
    pub fn create(dir: &Path, id: &str, side: usize, session: Value) -> Result<SessionLog, String> {
        std::fs::create_dir_all(dir).map_err(|e| err(dir, e))?;
        let path = dir.join(format!("session-{id}.mcap"));
        let file = File::create(&path).map_err(|e| err(&path, e))?;
        let mut w = mcap::WriteOptions::new().compression(None).profile("").library(concat!("navthinker-serve ", env!("CARGO_PKG_VERSION"))).create(BufWriter::new(file)).map_err(|e| err(&path, e))?;
        let mut channels = [0u16; 3];
        for (k, (topic, schema, text)) in [("/serve/session", "navthinker.ServeSession", SESSION_SCHEMA), ("/serve/act", "navthinker.ServeAct", ACT_SCHEMA), ("/images/depth", "foxglove.RawImage", navthinker_runfiles::RAW_IMAGE_SCHEMA)].into_iter().enumerate() {
            let s = w.add_schema(schema, "jsonschema", text.as_bytes()).map_err(|e| err(&path, e))?;
            channels[k] = w.add_channel(s, topic, "json", &BTreeMap::new()).map_err(|e| err(&path, e))?;
        }
        let mut log = SessionLog { w, channels, seq: 0, side, path };
        log.write(0, &session)?;
        Ok(log)
    }

    fn write(&mut self, k: usize, msg: &Value) -> Result<(), String> {
        let data = serde_json::to_vec(msg).map_err(|e| err(&self.path, e))?;
        self.seq += 1;
        let t = navthinker_runfiles::now_ns();
        let h = mcap::records::MessageHeader { channel_id: self.channels[k], sequence: self.seq, log_time: t, publish_time: t };
        self.w.write_to_known_channel(&h, &data).map_err(|e| err(&self.path, e))
    }

    /// One act: the reply and the policy's input it was computed from (`depth / max depth`).
    pub fn act(&mut self, r: &pb::ActReply, input: &[f32]) -> Result<(), String> {
        let look: Vec<Value> = r.lookahead.iter().map(|l| json!({"action": ACTIONS.get(l.action as usize).copied().unwrap_or("?"), "nearest_human_m": l.nearest_human_m, "change": l.change})).collect();
        let c = r.command.unwrap_or_default();
        let msg = json!({
            "step": r.step, "seq": r.seq, "action": ACTIONS.get(r.action as usize).copied().unwrap_or("?"), "probs": r.probs, "value": r.value,
            "v_mps": c.v_mps, "omega_radps": c.omega_radps, "duration_s": c.duration_s,
            "compute_ms": r.compute_ms, "queue_ms": r.queue_ms, "batch": r.batch, "lookahead": look,
        });
        self.write(1, &msg)?;
        let img = navthinker_runfiles::raw_image("policy_input", self.side, input, json!({"step": r.step}));
        self.write(2, &img)
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<(), String> {
        self.w.finish().map(|_| ()).map_err(|e| err(&self.path, e))
    }
}
