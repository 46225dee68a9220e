//! Foxglove 3D replays: one MCAP file per episode that opens in Foxglove's
//! 3D panel (`navthinker eval --mcap DIR`).
//!
//! The messages are Foxglove's own protobuf schemas, from the `foxglove`
//! crate (its `Encode` gives the published `FileDescriptorSet` each channel
//! carries); time is simulated time from 0 (step × `env.step_seconds`).
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/scene` | `foxglove.SceneUpdate` | the scene once, as seen from above: walls, furniture, floor (a mesh scene's triangles from [`CUTAWAY_BELOW_M`] under to [`CUTAWAY_M`] over the robots' floor) |
//! | `/scene/cutaway` | `foxglove.SceneUpdate` | the rest of the scene once, translucent (the ceiling; a mesh's triangles outside the cut): hide the topic for a clear view from above |
//! | `/tf` | `foxglove.FrameTransform` | `world → robotK` every step, `robotK → robotK/camera` (the optical frame: x right, y down, z forward) |
//! | `/robots` | `foxglove.SceneUpdate` | every robot: body, heading, goal, its track so far |
//! | `/humans` | `foxglove.SceneUpdate` | every human: body, heading, its track so far, its true plan ahead (dashed: what the trajectory head is trained on) |
//! | `/robotK/depth` | `foxglove.RawImage` | robot K's depth, `32FC1` metres, in `robotK/camera` |
//! | `/robotK/calibration` | `foxglove.CameraCalibration` | that camera's pinhole model |
//! | `/predicted/humans` | `foxglove.SceneUpdate` | lookahead methods: the trajectory head's humans after the executed action's imagination |
//! | `/lookahead` | `foxglove.SceneUpdate` | lookahead methods: for every candidate action, the robot's move, the humans predicted after it, its probability and nearest predicted human |
//! | `/replay/step` | JSON | per step and robot: action, probabilities, value, pose, geodesic to goal |
//!
//! A metadata record `episode` holds the agent, the episode and its record.
//! The file is written under a temporary name and renamed when the episode
//! ends: a replay that is there is whole.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use foxglove::Encode;
use foxglove::messages::{
    ArrowPrimitive, CameraCalibration, Color, CylinderPrimitive, FrameTransform, LinePrimitive, Point3, Pose, Quaternion, RawImage, SceneEntity, SceneUpdate, TextPrimitive, Timestamp,
    TriangleListPrimitive, Vector3, line_primitive,
};
use navthinker_env::render::SceneRenderer;
use navthinker_env::{Action, Env, EpisodeRecord, Vec2, export};
use navthinker_runfiles::RunsError;
use serde_json::{Value, json};

/// A mesh scene's triangles are kept up to this height above the robots'
/// floor (ceilings and upper storeys hide the view from above), and down
/// to [`CUTAWAY_BELOW_M`] under it.
pub const CUTAWAY_M: f32 = 2.0;
pub const CUTAWAY_BELOW_M: f32 = 0.3;

const STEP_SCHEMA: &str = r#"{"type":"object","description":"One step of a replayed episode: per robot, what it did and where it was","properties":{"step":{"type":"integer"},"time_s":{"type":"number"},"robots":{"type":"array","items":{"type":"object","properties":{"robot":{"type":"integer"},"action":{"type":"string"},"probs":{"type":"array","items":{"type":"number"}},"value":{"type":"number"},"x":{"type":"number"},"y":{"type":"number"},"yaw":{"type":"number"},"geodesic_to_goal":{"type":"number"},"active":{"type":"boolean"}}}}},"required":["step","robots"]}"#;

const ACTION_NAMES: [&str; Action::COUNT] = ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"];
/// One colour per action (STOP, FORWARD, LEFT, RIGHT).
const ACTION_COLORS: [[f64; 3]; Action::COUNT] = [[0.85, 0.2, 0.2], [0.15, 0.65, 0.25], [0.2, 0.45, 0.9], [0.85, 0.55, 0.1]];

/// What a policy decided for one robot at one step.
#[derive(Debug, Clone, Copy)]
pub struct Decision<'a> {
    pub action: Action,
    /// The policy's probabilities `[|A|]` (learned agents).
    pub probs: Option<&'a [f32]>,
    pub value: Option<f32>,
    pub lookahead: Option<Lookahead<'a>>,
}

/// The imagination of one robot at one step (lookahead methods): what the
/// trajectory head predicts after each candidate action.
#[derive(Debug, Clone, Copy)]
pub struct Lookahead<'a> {
    /// `[|A|, N, T, 2]`: human positions in the robot frame after the action.
    pub predicted: &'a [f32],
    /// `[|A|, N]`: presence probabilities.
    pub presence: &'a [f32],
    /// `[|A|]`: nearest human predicted present, metres (∞ when none).
    pub nearest: &'a [f32],
    /// Presence at or above this is drawn.
    pub threshold: f32,
}

/// An MCAP file of protobuf (Foxglove's schemas) and JSON channels. Made
/// with [`McapOut::create`] it is written under a temporary name until
/// [`McapOut::finish`] (removed if never finished); with
/// [`McapOut::create_in_place`], at its own name as it goes (a log that a
/// crash leaves readable up to its last chunk).
pub struct McapOut {
    w: Option<mcap::Writer<BufWriter<File>>>,
    /// By name and encoding (`foxglove.RawImage` can be both a JSON and a protobuf schema).
    schemas: BTreeMap<(String, String), u16>,
    channels: BTreeMap<String, u16>,
    seq: u32,
    tmp: PathBuf,
    path: PathBuf,
}

fn mcap_err(path: &Path, e: impl std::fmt::Display) -> RunsError {
    RunsError::file(path, format!("MCAP: {e}"))
}

impl McapOut {
    /// A file that appears at `path` when finished.
    pub fn create(path: &Path) -> Result<McapOut, RunsError> {
        Self::open(path, path.with_extension("mcap.tmp"), "navthinker")
    }

    /// A file written at `path` as it goes; `library` names the writer.
    pub fn create_in_place(path: &Path, library: &str) -> Result<McapOut, RunsError> {
        Self::open(path, path.to_path_buf(), library)
    }

    fn open(path: &Path, tmp: PathBuf, library: &str) -> Result<McapOut, RunsError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| RunsError::io(dir, e))?;
        }
        let file = File::create(&tmp).map_err(|e| RunsError::io(&tmp, e))?;
        let w = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .library(format!("{library} {}", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(|e| mcap_err(&tmp, e))?;
        Ok(McapOut { w: Some(w), schemas: BTreeMap::new(), channels: BTreeMap::new(), seq: 0, tmp, path: path.to_path_buf() })
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>, RunsError> {
        self.w.as_mut().ok_or_else(|| RunsError::file(&self.tmp, "already finished"))
    }

    fn channel(&mut self, topic: &str, schema: (&str, &str, &[u8]), encoding: &str) -> Result<u16, RunsError> {
        if let Some(&c) = self.channels.get(topic) {
            return Ok(c);
        }
        let tmp = self.tmp.clone();
        let key = (schema.0.to_string(), schema.1.to_string());
        let s = match self.schemas.get(&key) {
            Some(&s) => s,
            None => {
                let s = self.writer()?.add_schema(schema.0, schema.1, schema.2).map_err(|e| mcap_err(&tmp, e))?;
                self.schemas.insert(key, s);
                s
            }
        };
        let c = self.writer()?.add_channel(s, topic, encoding, &BTreeMap::new()).map_err(|e| mcap_err(&tmp, e))?;
        self.channels.insert(topic.to_string(), c);
        Ok(c)
    }

    fn raw(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<(), RunsError> {
        self.seq += 1;
        let h = mcap::records::MessageHeader { channel_id, sequence: self.seq, log_time: t_ns, publish_time: t_ns };
        let tmp = self.tmp.clone();
        self.writer()?.write_to_known_channel(&h, data).map_err(|e| mcap_err(&tmp, e))
    }

    /// A message of one of Foxglove's schemas on `topic`.
    pub fn proto<M: Encode>(&mut self, topic: &str, t_ns: u64, msg: &M) -> Result<(), RunsError> {
        let c = match self.channels.get(topic) {
            Some(&c) => c,
            None => {
                let schema = M::get_schema().ok_or_else(|| RunsError::file(&self.tmp, format!("{topic}: the message type has no schema")))?;
                self.channel(topic, (&schema.name, &schema.encoding, &schema.data), &M::get_message_encoding())?
            }
        };
        let mut buf = Vec::with_capacity(msg.encoded_len().unwrap_or(256));
        msg.encode(&mut buf).map_err(|e| RunsError::file(&self.tmp, format!("{topic}: {e}")))?;
        self.raw(c, t_ns, &buf)
    }

    /// A JSON message on `topic`, its schema `(name, JSON schema)`.
    pub fn json(&mut self, topic: &str, schema: (&str, &str), t_ns: u64, msg: &Value) -> Result<(), RunsError> {
        let c = self.channel(topic, (schema.0, "jsonschema", schema.1.as_bytes()), "json")?;
        let data = serde_json::to_vec(msg).map_err(|e| RunsError::file(&self.tmp, e.to_string()))?;
        self.raw(c, t_ns, &data)
    }

    /// Where the file is (or will be, once finished).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Push what is buffered to the file.
    pub fn flush(&mut self) -> Result<(), RunsError> {
        let tmp = self.tmp.clone();
        self.writer()?.flush().map_err(|e| mcap_err(&tmp, e))
    }

    /// Writes the metadata record `name` (if any) and the summary, and
    /// gives the file its name.
    pub fn finish(mut self, metadata: Option<(&str, BTreeMap<String, String>)>) -> Result<PathBuf, RunsError> {
        let tmp = self.tmp.clone();
        let mut w = self.w.take().ok_or_else(|| RunsError::file(&tmp, "already finished"))?;
        if let Some((name, metadata)) = metadata {
            w.write_metadata(&mcap::records::Metadata { name: name.into(), metadata }).map_err(|e| mcap_err(&tmp, e))?;
        }
        w.finish().map_err(|e| mcap_err(&tmp, e))?;
        let file = w.into_inner().into_inner().map_err(|e| RunsError::io(&tmp, e.into_error()))?;
        file.sync_all().map_err(|e| RunsError::io(&tmp, e))?;
        if tmp != self.path {
            std::fs::rename(&tmp, &self.path).map_err(|e| RunsError::io(&self.path, e))?;
        }
        Ok(self.path.clone())
    }
}

impl Drop for McapOut {
    fn drop(&mut self) {
        // A replay never finished is not left behind half-written (a log written in place stays).
        if self.w.take().is_some() && self.tmp != self.path {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

fn stamp(t_ns: u64) -> Timestamp {
    Timestamp::new((t_ns / 1_000_000_000) as u32, (t_ns % 1_000_000_000) as u32)
}

fn color(c: [f64; 3], a: f64) -> Option<Color> {
    Some(Color { r: c[0], g: c[1], b: c[2], a })
}

fn p3(x: f32, y: f32, z: f32) -> Point3 {
    Point3 { x: x as f64, y: y as f64, z: z as f64 }
}

fn yaw_quat(yaw: f32) -> Quaternion {
    let h = yaw as f64 * 0.5;
    Quaternion { x: 0.0, y: 0.0, z: h.sin(), w: h.cos() }
}

/// The camera's optical frame (x right, y down, z forward) in the robot
/// frame (x forward, y left, z up).
pub const OPTICAL: Quaternion = Quaternion { x: -0.5, y: 0.5, z: -0.5, w: 0.5 };

fn pose(x: f32, y: f32, z: f32, yaw: f32) -> Option<Pose> {
    Some(Pose { position: Some(Vector3 { x: x as f64, y: y as f64, z: z as f64 }), orientation: Some(yaw_quat(yaw)) })
}

fn line(points: Vec<Point3>, thickness: f64, c: Option<Color>, kind: line_primitive::Type) -> LinePrimitive {
    LinePrimitive { r#type: kind as i32, pose: pose(0.0, 0.0, 0.0, 0.0), thickness, scale_invariant: false, points, color: c, colors: Vec::new(), indices: Vec::new() }
}

fn entity(id: &str, frame: &str, t_ns: u64) -> SceneEntity {
    SceneEntity { timestamp: Some(stamp(t_ns)), frame_id: frame.to_string(), id: id.to_string(), ..SceneEntity::default() }
}

fn cylinder(x: f32, y: f32, z: f32, radius: f32, height: f32, c: Option<Color>) -> CylinderPrimitive {
    CylinderPrimitive {
        pose: pose(x, y, z + height * 0.5, 0.0),
        size: Some(Vector3 { x: 2.0 * radius as f64, y: 2.0 * radius as f64, z: height as f64 }),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: c,
    }
}

fn arrow(x: f32, y: f32, z: f32, yaw: f32, length: f32, c: Option<Color>) -> ArrowPrimitive {
    ArrowPrimitive { pose: pose(x, y, z, yaw), shaft_length: length as f64 * 0.7, shaft_diameter: 0.04, head_length: length as f64 * 0.3, head_diameter: 0.1, color: c }
}

fn text(x: f32, y: f32, z: f32, s: String, c: Option<Color>) -> TextPrimitive {
    TextPrimitive { pose: pose(x, y, z, 0.0), billboard: true, font_size: 14.0, scale_invariant: true, color: c, text: s }
}

/// The scene as `foxglove.SceneUpdate` entities in the world frame, split
/// into what a view from above shows and the cutaway: a procedural or map
/// scene's walls, furniture and floor, and its ceiling; a mesh scene's
/// triangles between [`CUTAWAY_BELOW_M`] under and [`CUTAWAY_M`] over the
/// robots' floor (shaded by height), and the others. Together they are every
/// triangle the depth camera sees.
pub fn scene_entities(env: &Env) -> (Vec<SceneEntity>, Vec<SceneEntity>) {
    let assets = env.assets();
    let (mut shown, mut cut) = (Vec::new(), Vec::new());
    match &assets.renderer {
        SceneRenderer::Mesh(m) => {
            let mesh = m.mesh();
            let floor = assets.floor_height;
            let (lo, hi) = (floor - CUTAWAY_BELOW_M, floor + CUTAWAY_M);
            let mut parts = [(vec![u32::MAX; mesh.vertices.len()], TriangleListPrimitive { pose: pose(0.0, 0.0, 0.0, 0.0), ..TriangleListPrimitive::default() }), (vec![u32::MAX; mesh.vertices.len()], TriangleListPrimitive { pose: pose(0.0, 0.0, 0.0, 0.0), color: color([0.7, 0.7, 0.75], 0.12), ..TriangleListPrimitive::default() })];
            for t in &mesh.triangles {
                let vs = t.map(|i| mesh.vertices[i as usize]);
                let (zmin, zmax) = vs.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(v.z), b.max(v.z)));
                let part = usize::from(zmin >= hi || zmax <= lo);
                let (remap, prim) = &mut parts[part];
                for &i in t {
                    if remap[i as usize] == u32::MAX {
                        remap[i as usize] = prim.points.len() as u32;
                        let v = mesh.vertices[i as usize];
                        prim.points.push(p3(v.x, v.y, v.z));
                        if part == 0 {
                            // Light at the floor, darker up the walls.
                            let s = (0.85 - 0.35 * ((v.z - floor) / CUTAWAY_M).clamp(0.0, 1.0)) as f64;
                            prim.colors.push(Color { r: s, g: s, b: s * 1.04, a: 1.0 });
                        }
                    }
                    prim.indices.push(remap[i as usize]);
                }
            }
            let [(_, a), (_, b)] = parts;
            for (prim, id, out) in [(a, "scene", &mut shown), (b, "scene/cutaway", &mut cut)] {
                if !prim.indices.is_empty() {
                    let mut e = entity(id, "world", 0);
                    e.triangles.push(prim);
                    out.push(e);
                }
            }
        }
        SceneRenderer::Prisms(_) => {
            for (name, vertices, triangles) in export::scene_parts(&assets.scene) {
                let (c, a, out) = match name {
                    "walls" => ([0.55, 0.57, 0.62], 1.0, &mut shown),
                    "furniture" => ([0.62, 0.5, 0.38], 1.0, &mut shown),
                    "floor" => ([0.9, 0.9, 0.88], 1.0, &mut shown),
                    _ => ([0.7, 0.7, 0.75], 0.12, &mut cut),
                };
                let prim = TriangleListPrimitive {
                    pose: pose(0.0, 0.0, 0.0, 0.0),
                    points: vertices.iter().map(|v| p3(v[0], v[1], v[2])).collect(),
                    color: color(c, a),
                    colors: Vec::new(),
                    indices: triangles.iter().flatten().copied().collect(),
                };
                let mut e = entity(&format!("scene/{name}"), "world", 0);
                e.triangles.push(prim);
                out.push(e);
            }
        }
    }
    (shown, cut)
}

/// The pinhole model of the depth camera (Falcon's: square, `hfov`, pixel
/// centres at `u + 0.5`, so the principal point is `(S − 1) / 2` in the
/// ROS convention Foxglove uses).
pub fn calibration(frame: &str, side: usize, hfov_degrees: f32, t_ns: u64) -> CameraCalibration {
    let f = side as f64 * 0.5 / (hfov_degrees as f64 * 0.5).to_radians().tan();
    let c = (side as f64 - 1.0) * 0.5;
    CameraCalibration {
        timestamp: Some(stamp(t_ns)),
        frame_id: frame.to_string(),
        width: side as u32,
        height: side as u32,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![f, 0.0, c, 0.0, f, c, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![f, 0.0, c, 0.0, 0.0, f, c, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
}

/// Robot frame → world for a robot at `(x, y, yaw)`.
fn to_world(x: f32, y: f32, yaw: f32, p: [f32; 2]) -> Vec2 {
    let (s, c) = yaw.sin_cos();
    Vec2::new(x + c * p[0] - s * p[1], y + s * p[0] + c * p[1])
}

/// Where a robot at `(x, y, yaw)` would be after `action` if nothing stopped it.
pub fn after(action: Action, x: f32, y: f32, yaw: f32, forward: f32, turn: f32) -> (f32, f32, f32) {
    match action {
        Action::Stop => (x, y, yaw),
        Action::Forward => (x + forward * yaw.cos(), y + forward * yaw.sin(), yaw),
        Action::TurnLeft => (x, y, yaw + turn),
        Action::TurnRight => (x, y, yaw - turn),
    }
}

/// How far the discrete actions move a robot.
#[derive(Debug, Clone, Copy)]
pub struct Motion {
    pub forward: f32,
    /// Radians.
    pub turn: f32,
}

/// What a decision's imagination looks like, as two entities `id` in
/// `frame` for a robot at `(x, y, z, yaw)` there: the humans the trajectory
/// head predicts after the executed action (`/predicted/humans`), and, for
/// every candidate action, the robot's move, the humans predicted after it
/// (faint) and a label with its probability and nearest predicted human
/// (`/lookahead`). `None` without a lookahead.
pub fn imagination(id: &str, frame: &str, (x0, y0, z, yaw0): (f32, f32, f32, f32), d: &Decision<'_>, m: Motion, t: u64) -> Option<(SceneEntity, SceneEntity)> {
    let l = d.lookahead?;
    let na = l.nearest.len();
    if na == 0 || l.presence.len() % na != 0 {
        return None;
    }
    let nh = l.presence.len() / na;
    let tt = l.predicted.len() / (na * nh * 2).max(1);
    if tt == 0 || l.predicted.len() != na * nh * tt * 2 {
        return None;
    }
    // The humans the trajectory head predicts after action `a`, from the pose the action leads to.
    let humans_after = |a: usize, thickness: f64, alpha: f64, c: [f64; 3]| -> Vec<LinePrimitive> {
        let Some(act) = Action::from_index(a) else { return Vec::new() };
        let (x, y, yaw) = after(act, x0, y0, yaw0, m.forward, m.turn);
        (0..nh)
            .filter(|&h| l.presence[a * nh + h] >= l.threshold)
            .map(|h| {
                let pts = (0..tt).map(|j| {
                    let o = ((a * nh + h) * tt + j) * 2;
                    let q = to_world(x, y, yaw, [l.predicted[o], l.predicted[o + 1]]);
                    p3(q.x, q.y, z + 0.08)
                });
                line(pts.collect(), thickness, color(c, alpha * l.presence[a * nh + h] as f64), line_primitive::Type::LineStrip)
            })
            .collect()
    };
    let chosen = d.action as usize;
    let mut predicted = entity(id, frame, t);
    predicted.lines = humans_after(chosen, 0.06, 1.0, [0.75, 0.1, 0.75]);
    let mut look = entity(id, frame, t);
    for a in 0..na.min(Action::COUNT) {
        let Some(act) = Action::from_index(a) else { continue };
        let c = ACTION_COLORS[a];
        let p = d.probs.and_then(|p| p.get(a)).copied().unwrap_or(0.0);
        let (x, y, yaw) = after(act, x0, y0, yaw0, m.forward, m.turn);
        // The move: a segment forward, an arc for a turn, a ring for STOP.
        let h = z + 0.1;
        let pts: Vec<Point3> = match act {
            Action::Forward => vec![p3(x0, y0, h), p3(x, y, h)],
            Action::TurnLeft | Action::TurnRight => (0..=8).map(|i| yaw0 + (yaw - yaw0) * i as f32 / 8.0).map(|th| p3(x0 + 0.45 * th.cos(), y0 + 0.45 * th.sin(), h)).collect(),
            Action::Stop => (0..=12).map(|i| i as f32 / 12.0 * std::f32::consts::TAU).map(|th| p3(x0 + 0.12 * th.cos(), y0 + 0.12 * th.sin(), h)).collect(),
        };
        let width = 0.02 + 0.08 * p as f64;
        look.lines.push(line(pts, width, color(c, if a == chosen { 1.0 } else { 0.6 }), line_primitive::Type::LineStrip));
        look.lines.extend(humans_after(a, 0.02, 0.5, c));
        let near = l.nearest[a];
        let near = if near.is_finite() { format!("{near:.1} m") } else { "none".into() };
        let tip = to_world(x, y, yaw, [0.55, 0.0]);
        look.texts.push(text(tip.x, tip.y, h + 0.1, format!("{} p={p:.2} nearest {near}", ACTION_NAMES[a]), color(c, 1.0)));
    }
    Some((predicted, look))
}

/// A scene update of one entity.
pub fn update(e: SceneEntity) -> SceneUpdate {
    SceneUpdate { deletions: Vec::new(), entities: vec![e] }
}

/// A goal at polar `(rho, phi)` in `frame` (a robot's own), with the robot's
/// heading there, as one entity `goal`.
pub fn goal_update(frame: &str, [rho, phi]: [f32; 2], t: u64) -> SceneUpdate {
    let (gx, gy) = (rho * phi.cos(), rho * phi.sin());
    let mut e = entity("goal", frame, t);
    e.arrows.push(arrow(0.0, 0.0, 0.3, 0.0, 0.5, color([0.2, 0.4, 0.95], 1.0)));
    e.cylinders.push(cylinder(gx, gy, 0.0, 0.2, 0.02, color([0.1, 0.8, 0.3], 0.5)));
    e.lines.push(line(vec![p3(0.0, 0.0, 0.05), p3(gx, gy, 0.05)], 0.02, color([0.1, 0.6, 0.2], 0.8), line_primitive::Type::LineStrip));
    e.texts.push(text(gx, gy, 0.3, format!("goal {rho:.2} m"), color([0.1, 0.6, 0.2], 1.0)));
    update(e)
}

/// A depth frame in metres as a `foxglove.RawImage` (`32FC1`, row 0 = top) in `frame`.
pub fn depth_image(frame: &str, side: usize, metres: &[f32], t: u64) -> RawImage {
    let data: Vec<u8> = metres.iter().flat_map(|x| x.to_le_bytes()).collect();
    RawImage { timestamp: Some(stamp(t)), frame_id: frame.to_string(), width: side as u32, height: side as u32, encoding: "32FC1".into(), step: (side * 4) as u32, data: data.into() }
}

/// `parent → child` for a child at `(x, y, z, yaw)` in the parent.
pub fn transform(parent: &str, child: &str, (x, y, z, yaw): (f32, f32, f32, f32), t: u64) -> FrameTransform {
    FrameTransform { timestamp: Some(stamp(t)), parent_frame_id: parent.into(), child_frame_id: child.into(), translation: Some(Vector3 { x: x as f64, y: y as f64, z: z as f64 }), rotation: Some(yaw_quat(yaw)) }
}

/// `robot → camera`: the optical frame `height` above the robot's origin.
pub fn camera_transform(robot: &str, camera: &str, height: f32, t: u64) -> FrameTransform {
    FrameTransform { timestamp: Some(stamp(t)), parent_frame_id: robot.into(), child_frame_id: camera.into(), translation: Some(Vector3 { x: 0.0, y: 0.0, z: height as f64 }), rotation: Some(OPTICAL) }
}

/// One episode's replay, open for writing.
#[derive(Debug)]
pub struct EpisodeReplay {
    out: McapOut,
    step: u64,
    dt_ns: u64,
    floor: f32,
    robot_tracks: Vec<Vec<Vec2>>,
    human_tracks: Vec<Vec<Vec2>>,
    agent: String,
}

impl std::fmt::Debug for McapOut {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapOut").field("path", &self.path).finish_non_exhaustive()
    }
}

impl EpisodeReplay {
    /// Start the replay of `env`'s episode (as it is reset) at `path`, by `agent`.
    pub fn create(path: &Path, agent: &str, env: &Env) -> Result<EpisodeReplay, RunsError> {
        let mut out = McapOut::create(path)?;
        let (shown, cut) = scene_entities(env);
        out.proto("/scene", 0, &SceneUpdate { deletions: Vec::new(), entities: shown })?;
        out.proto("/scene/cutaway", 0, &SceneUpdate { deletions: Vec::new(), entities: cut })?;
        let dt_ns = (env.config().step_seconds as f64 * 1e9).round() as u64;
        Ok(EpisodeReplay { out, step: 0, dt_ns, floor: env.assets().floor_height, robot_tracks: vec![Vec::new(); env.robots().len()], human_tracks: vec![Vec::new(); env.humans().len()], agent: agent.to_string() })
    }

    /// Where the file will be once the episode ends.
    pub fn path(&self) -> &Path {
        &self.out.path
    }

    /// The state of `env` before its next step: frames, robots, humans and
    /// tracks; each robot's depth (`[k, S·S]`, metres) and calibration; and
    /// what each robot decided (`decisions[k]`, empty at the episode's end).
    pub fn step(&mut self, env: &Env, depth_m: Option<&[f32]>, decisions: &[Decision<'_>]) -> Result<(), RunsError> {
        let t = self.step * self.dt_ns;
        self.state(env, t)?;
        let cfg = env.config();
        let side = cfg.depth.resolution;
        let px = side * side;
        for k in 0..env.robots().len() {
            let cam = format!("robot{k}/camera");
            if let Some(d) = depth_m.and_then(|d| d.get(k * px..(k + 1) * px)) {
                self.out.proto(&format!("/robot{k}/depth"), t, &depth_image(&cam, side, d, t))?;
                self.out.proto(&format!("/robot{k}/calibration"), t, &calibration(&cam, side, cfg.depth.hfov_degrees, t))?;
            }
        }
        if !decisions.is_empty() {
            self.decisions(env, t, decisions)?;
        }
        self.step += 1;
        Ok(())
    }

    fn state(&mut self, env: &Env, t: u64) -> Result<(), RunsError> {
        let cfg = env.config();
        let z = self.floor;
        for (k, r) in env.robots().iter().enumerate() {
            let base = format!("robot{k}");
            self.out.proto("/tf", t, &transform("world", &base, (r.position.x, r.position.y, z, r.yaw), t))?;
            self.out.proto("/tf", t, &camera_transform(&base, &format!("{base}/camera"), cfg.depth.height, t))?;
        }
        // Robots: body, heading, goal, track.
        let mut robots = SceneUpdate::default();
        for (k, r) in env.robots().iter().enumerate() {
            self.robot_tracks[k].push(r.position);
            let body = if r.active { [0.2, 0.4, 0.95] } else { [0.5, 0.5, 0.6] };
            let mut e = entity(&format!("robot{k}"), "world", t);
            e.cylinders.push(cylinder(r.position.x, r.position.y, z, cfg.robot.radius, cfg.robot.height, color(body, 0.9)));
            e.arrows.push(arrow(r.position.x, r.position.y, z + cfg.robot.height + 0.05, r.yaw, 0.5, color(body, 1.0)));
            e.cylinders.push(cylinder(r.goal.x, r.goal.y, z, cfg.robot.success_distance, 0.02, color([0.1, 0.8, 0.3], 0.35)));
            e.texts.push(text(r.goal.x, r.goal.y, z + 0.3, format!("goal {k}"), color([0.1, 0.6, 0.2], 1.0)));
            let track: Vec<Point3> = self.robot_tracks[k].iter().map(|p| p3(p.x, p.y, z + 0.03)).collect();
            if track.len() >= 2 {
                e.lines.push(line(track, 0.04, color(body, 1.0), line_primitive::Type::LineStrip));
            }
            robots.entities.push(e);
        }
        self.out.proto("/robots", t, &robots)?;
        // Humans: body, heading, track, true plan ahead (in the first robot's privileged view).
        let hc = &cfg.humans;
        let nh = hc.max_count;
        let tt = hc.future_steps + 1;
        let (mut future, mut mask) = (vec![0.0f32; nh * tt * 2], vec![0.0f32; nh]);
        let r0 = &env.robots()[0];
        env.privileged(0, &mut future, &mut mask);
        let mut e = entity("humans", "world", t);
        for i in 0..env.humans().len() {
            let p = env.human_position(i);
            if let Some(tr) = self.human_tracks.get_mut(i) {
                tr.push(p);
            }
            let c = [0.95, 0.45, 0.1];
            e.cylinders.push(cylinder(p.x, p.y, z, hc.radius, hc.height, color(c, 0.85)));
            let v = env.human_velocity(i);
            let heading = env.humans()[i].heading;
            let heading = if heading.is_finite() { heading } else if v.length() > 1e-4 { v.y.atan2(v.x) } else { 0.0 };
            e.arrows.push(arrow(p.x, p.y, z + hc.height + 0.05, heading, 0.4, color(c, 1.0)));
            if let Some(tr) = self.human_tracks.get(i).filter(|tr| tr.len() >= 2) {
                e.lines.push(line(tr.iter().map(|q| p3(q.x, q.y, z + 0.02)).collect(), 0.03, color(c, 0.8), line_primitive::Type::LineStrip));
            }
            if i < nh && mask[i] > 0.0 {
                // Dashes: every other segment of the plan.
                let pts: Vec<Point3> = (0..tt).map(|j| to_world(r0.position.x, r0.position.y, r0.yaw, [future[(i * tt + j) * 2], future[(i * tt + j) * 2 + 1]])).map(|q| p3(q.x, q.y, z + 0.05)).collect();
                let dashes: Vec<Point3> = pts.windows(2).step_by(2).flat_map(|w| [w[0], w[1]]).collect();
                if !dashes.is_empty() {
                    e.lines.push(line(dashes, 0.03, color([0.6, 0.3, 0.05], 0.9), line_primitive::Type::LineList));
                }
            }
        }
        self.out.proto("/humans", t, &SceneUpdate { deletions: Vec::new(), entities: vec![e] })?;
        Ok(())
    }

    fn decisions(&mut self, env: &Env, t: u64, decisions: &[Decision<'_>]) -> Result<(), RunsError> {
        let cfg = env.config();
        let turn = cfg.robot.turn_degrees.to_radians();
        let mut rows = Vec::new();
        let (mut predicted, mut lookahead) = (SceneUpdate::default(), SceneUpdate::default());
        for (k, (r, d)) in env.robots().iter().zip(decisions).enumerate() {
            let mut row = json!({"robot": k, "action": ACTION_NAMES[d.action as usize], "x": r.position.x, "y": r.position.y, "yaw": r.yaw, "geodesic_to_goal": r.geodesic_to_goal(), "active": r.active});
            if let Some(p) = d.probs {
                row["probs"] = json!(p);
            }
            if let Some(v) = d.value {
                row["value"] = json!(v);
            }
            rows.push(row);
            let motion = Motion { forward: cfg.robot.forward_step, turn };
            if let Some((p, l)) = imagination(&format!("robot{k}"), "world", (r.position.x, r.position.y, self.floor, r.yaw), d, motion, t) {
                predicted.entities.push(p);
                lookahead.entities.push(l);
            }
        }
        self.out.json("/replay/step", ("navthinker.ReplayStep", STEP_SCHEMA), t, &json!({"step": self.step, "time_s": t as f64 * 1e-9, "robots": rows}))?;
        if !predicted.entities.is_empty() {
            self.out.proto("/predicted/humans", t, &predicted)?;
            self.out.proto("/lookahead", t, &lookahead)?;
        }
        Ok(())
    }

    /// The episode's end: its final state, its record as metadata; the file
    /// takes its name. Returns the path.
    pub fn finish(mut self, env: &Env, record: &EpisodeRecord) -> Result<PathBuf, RunsError> {
        let t = self.step * self.dt_ns;
        self.state(env, t)?;
        let mut meta = BTreeMap::new();
        meta.insert("agent".to_string(), self.agent.clone());
        meta.insert("episode_id".to_string(), env.episode().episode_id.clone());
        meta.insert("scene_id".to_string(), env.episode().scene.to_string());
        meta.insert("steps".to_string(), self.step.to_string());
        meta.insert("step_seconds".to_string(), env.config().step_seconds.to_string());
        meta.insert("record".to_string(), serde_json::to_string(record).map_err(|e| RunsError::file(&self.out.tmp, e.to_string()))?);
        self.out.finish(Some(("episode", meta)))
    }
}

/// A file name from an episode id or an agent name.
pub fn file_stem(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' { c } else { '_' }).collect()
}

/// `DIR/episode-<id>.mcap`.
pub fn episode_path(dir: &Path, episode_id: &str) -> PathBuf {
    dir.join(format!("episode-{}.mcap", file_stem(episode_id)))
}

/// Replays of a baseline's episodes ([`navthinker_env::eval::StepWatch`]):
/// each robot's depth rendered before every step.
#[derive(Debug)]
pub struct BaselineReplay {
    path: PathBuf,
    agent: String,
    replay: Option<EpisodeReplay>,
    scratch: navthinker_env::render::RenderScratch,
    depth: Vec<f32>,
}

impl BaselineReplay {
    /// The replay of `episode_id` by `agent` in `dir`.
    pub fn new(dir: &Path, agent: &str, episode_id: &str) -> BaselineReplay {
        BaselineReplay { path: episode_path(dir, episode_id), agent: agent.to_string(), replay: None, scratch: Default::default(), depth: Vec::new() }
    }

    fn open(&mut self, env: &Env) -> Result<&mut EpisodeReplay, RunsError> {
        if self.replay.is_none() {
            self.replay = Some(EpisodeReplay::create(&self.path, &self.agent, env)?);
        }
        self.replay.as_mut().ok_or_else(|| RunsError::file(&self.path, "not open"))
    }
}

fn env_err(e: RunsError) -> navthinker_env::EnvError {
    navthinker_env::EnvError::io(Path::new("replay"), std::io::Error::other(e.to_string()))
}

impl navthinker_env::eval::StepWatch for BaselineReplay {
    fn before_step(&mut self, env: &mut Env, actions: &[Action]) -> Result<(), navthinker_env::EnvError> {
        let side = env.config().depth.resolution;
        let k = env.robots().len();
        self.depth.resize(k * side * side, 0.0);
        for j in 0..k {
            env.render_depth(j, &mut self.scratch, &mut self.depth[j * side * side..(j + 1) * side * side]);
        }
        let decisions: Vec<Decision<'_>> = actions.iter().map(|&a| Decision { action: a, probs: None, value: None, lookahead: None }).collect();
        let depth = std::mem::take(&mut self.depth);
        let r = self.open(env).and_then(|rep| rep.step(env, Some(&depth), &decisions));
        self.depth = depth;
        r.map_err(env_err)
    }

    fn finished(&mut self, env: &Env, record: &EpisodeRecord) -> Result<(), navthinker_env::EnvError> {
        self.open(env).map_err(env_err)?;
        match self.replay.take() {
            Some(r) => r.finish(env, record).map(|_| ()).map_err(env_err),
            None => Ok(()),
        }
    }
}

/// Replays of a learned policy's episodes ([`crate::PolicyWatch`]): what it
/// saw, chose and imagined.
#[derive(Debug)]
pub struct PolicyReplays {
    dir: PathBuf,
    agent: String,
    ids: Vec<String>,
    open: BTreeMap<usize, EpisodeReplay>,
    threshold: f32,
    /// Replays finished.
    pub written: Vec<PathBuf>,
}

impl PolicyReplays {
    /// Replays into `dir` of the episodes whose ids are `ids` (dataset
    /// order); predicted humans drawn from presence `threshold` up.
    pub fn new(dir: &Path, agent: &str, ids: Vec<String>, threshold: f32) -> PolicyReplays {
        PolicyReplays { dir: dir.to_path_buf(), agent: agent.to_string(), ids, open: BTreeMap::new(), threshold, written: Vec::new() }
    }

    /// Episode `episode`'s replay, opened at its first step; `None` for the
    /// episodes past `ids` (not replayed).
    fn replay(&mut self, episode: usize, env: &Env) -> Result<Option<&mut EpisodeReplay>, RunsError> {
        let Some(id) = self.ids.get(episode) else { return Ok(None) };
        if !self.open.contains_key(&episode) {
            let r = EpisodeReplay::create(&episode_path(&self.dir, id), &self.agent, env)?;
            self.open.insert(episode, r);
        }
        Ok(self.open.get_mut(&episode))
    }
}

impl crate::PolicyWatch for PolicyReplays {
    fn before_step(&mut self, episode: usize, env: &Env, depth: &[f32], acted: &navthinker_learner::acting::Acted, rows: std::ops::Range<usize>) -> Result<(), crate::TrainError> {
        if episode >= self.ids.len() {
            return Ok(());
        }
        let max_depth = env.config().depth.max_depth;
        let metres: Vec<f32> = depth.iter().map(|x| x * max_depth).collect();
        let na = if acted.actions.is_empty() { 0 } else { acted.probs.len() / acted.actions.len() };
        let n = acted.actions.len();
        let per = |v: &[f32], row: usize| -> Option<std::ops::Range<usize>> {
            let w = v.len() / n.max(1);
            (w > 0 && v.len() == w * n).then(|| row * w..(row + 1) * w)
        };
        let threshold = self.threshold;
        let decisions: Vec<Decision<'_>> = rows
            .map(|row| {
                let lookahead = match (per(&acted.predicted, row), per(&acted.presence, row), per(&acted.nearest, row)) {
                    (Some(p), Some(q), Some(nr)) => Some(Lookahead { predicted: &acted.predicted[p], presence: &acted.presence[q], nearest: &acted.nearest[nr], threshold }),
                    _ => None,
                };
                Decision {
                    action: Action::from_index(acted.actions[row] as usize).unwrap_or(Action::Stop),
                    probs: acted.probs.get(row * na..(row + 1) * na),
                    value: acted.values.get(row).copied(),
                    lookahead,
                }
            })
            .collect();
        if let Some(r) = self.replay(episode, env)? {
            r.step(env, Some(&metres), &decisions)?;
        }
        Ok(())
    }

    fn finished(&mut self, episode: usize, env: &Env, record: &EpisodeRecord) -> Result<(), crate::TrainError> {
        self.replay(episode, env)?;
        if let Some(r) = self.open.remove(&episode) {
            self.written.push(r.finish(env, record)?);
        }
        Ok(())
    }
}
