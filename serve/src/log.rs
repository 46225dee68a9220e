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

use std::path::{Path, PathBuf};

use navthinker_analysis::foxglove::{self, Decision, Lookahead, McapOut, Motion};
use navthinker_env::Action;
use navthinker_proto::policy as pb;
use navthinker_runfiles::{DepthImage, RunsError, Timestamp, topics};
use serde_json::{Value, json};

use crate::camera::PolicyCamera;

const ACT_SCHEMA: &str = r#"{"type":"object","description":"One act of a served session","properties":{"step":{"type":"integer"},"seq":{"type":"integer"},"action":{"type":"string"},"probs":{"type":"array"},"value":{"type":"number"},"compute_ms":{"type":"number"},"queue_ms":{"type":"number"}},"required":["step","action"]}"#;
const SESSION_SCHEMA: &str = r#"{"type":"object","description":"A served session: robot, sensor, camera rule, policy","properties":{"session_id":{"type":"string"},"robot":{"type":"string"},"camera_rule":{"type":"string"}},"required":["session_id"]}"#;

const ACTIONS: [&str; 4] = ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"];

/// What an act showed of the robot and what the policy imagined, for the 3D topics.
#[derive(Debug, Clone, Copy)]
pub struct ActScene<'a> {
    /// The robot's map pose `(x, y, yaw)`, when the act gave a map goal.
    pub pose: Option<[f32; 3]>,
    /// The goal in the robot frame (`rho`, `phi`).
    pub goal: [f32; 2],
    /// The trajectory head's humans after each imagined action (lookahead methods).
    pub lookahead: Option<Lookahead<'a>>,
}

/// One session's MCAP file, open for writing.
pub struct SessionLog {
    out: McapOut,
    camera: PolicyCamera,
    motion: Motion,
    pub path: PathBuf,
}

impl std::fmt::Debug for SessionLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionLog").field("path", &self.path).finish_non_exhaustive()
    }
}

impl SessionLog {
    /// `DIR/session-<id>.mcap`, starting with the session's description.
    pub fn create(
        dir: &Path,
        id: &str,
        camera: PolicyCamera,
        motion: Motion,
        session: Value,
    ) -> Result<SessionLog, RunsError> {
        let path = dir.join(format!("session-{id}.mcap"));
        let out = McapOut::create_in_place(&path, "navthinker-serve")?;
        let mut log = SessionLog { out, camera, motion, path };
        let t = navthinker_runfiles::now_ns();
        log.out.json("/serve/session", ("navthinker.ServeSession", SESSION_SCHEMA), t, &session)?;
        log.out.flush()?;
        Ok(log)
    }

    /// One act: the reply and the policy's input it was computed from (`depth / max depth`).
    pub fn act(
        &mut self,
        r: &pb::ActReply,
        input: &[f32],
        scene: &ActScene<'_>,
    ) -> Result<(), RunsError> {
        self.write(r, input, scene)
    }

    fn write(
        &mut self,
        r: &pb::ActReply,
        input: &[f32],
        scene: &ActScene<'_>,
    ) -> Result<(), navthinker_runfiles::RunsError> {
        let t = navthinker_runfiles::now_ns();
        let look: Vec<Value> = r.lookahead.iter().map(|l| json!({"action": ACTIONS.get(l.action as usize).copied().unwrap_or("?"), "nearest_human_m": l.nearest_human_m, "change": l.change})).collect();
        let c = r.command.unwrap_or_default();
        let msg = json!({
            "step": r.step, "seq": r.seq, "action": ACTIONS.get(r.action as usize).copied().unwrap_or("?"), "probs": r.probs, "value": r.value,
            "v_mps": c.v_mps, "omega_radps": c.omega_radps, "duration_s": c.duration_s,
            "compute_ms": r.compute_ms, "queue_ms": r.queue_ms, "batch": r.batch, "lookahead": look,
        });
        self.out.json("/serve/act", ("navthinker.ServeAct", ACT_SCHEMA), t, &msg)?;
        let side = self.camera.side;
        // At the /serve/act message's log time, which carries the session's step.
        let img = DepthImage {
            timestamp: Some(Timestamp::of_ns(t)),
            ..DepthImage::square("policy_input", side, input)
        };
        let img = serde_json::to_value(&img).unwrap_or_default();
        self.out.json(
            topics::IMAGES_DEPTH,
            ("foxglove.RawImage", navthinker_runfiles::RAW_IMAGE_SCHEMA),
            t,
            &img,
        )?;
        // The 3D topics: the robot's frames, its camera, its goal and what it imagined.
        if let Some([x, y, yaw]) = scene.pose {
            self.out.proto("/tf", t, &foxglove::transform("map", "robot", (x, y, 0.0, yaw), t))?;
        }
        self.out.proto(
            "/tf",
            t,
            &foxglove::camera_transform("robot", "robot/camera", self.camera.height_m, t),
        )?;
        let metres: Vec<f32> = input.iter().map(|v| v * self.camera.max_depth_m).collect();
        self.out.proto(
            "/robot/depth",
            t,
            &foxglove::depth_image("robot/camera", side, &metres, t),
        )?;
        self.out.proto(
            "/robot/calibration",
            t,
            &foxglove::calibration("robot/camera", side, self.camera.hfov_degrees, t),
        )?;
        self.out.proto("/robot/goal", t, &foxglove::goal_update("robot", scene.goal, t))?;
        let action = Action::from_index(r.action as usize).unwrap_or(Action::Stop);
        let d = Decision {
            action,
            probs: Some(&r.probs),
            value: Some(r.value),
            lookahead: scene.lookahead,
        };
        if let Some((predicted, look)) =
            foxglove::imagination("robot", "robot", (0.0, 0.0, 0.0, 0.0), &d, self.motion, t)
        {
            self.out.proto("/predicted/humans", t, &foxglove::update(predicted))?;
            self.out.proto("/lookahead", t, &foxglove::update(look))?;
        }
        Ok(())
    }

    /// Writes the summary and closes the file.
    pub fn finish(self) -> Result<(), RunsError> {
        self.out.finish(None).map(|_| ())
    }
}
