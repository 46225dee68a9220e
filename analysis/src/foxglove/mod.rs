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

mod draw;
mod out;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use foxglove::messages::{Point3, SceneEntity, SceneUpdate, line_primitive};
use navthinker_env::{Action, Env, EpisodeRecord, Vec2};
use navthinker_runfiles::RunsError;
use serde_json::json;

pub use draw::{
    Motion, OPTICAL, after, calibration, camera_transform, depth_image, goal_update, imagination,
    scene_entities, transform, update,
};
use draw::{arrow, color, cylinder, entity, line, p3, text, to_world};
pub use out::McapOut;

/// A mesh scene's triangles are kept up to this height above the robots'
/// floor (ceilings and upper storeys hide the view from above), and down
/// to [`CUTAWAY_BELOW_M`] under it.
pub const CUTAWAY_M: f32 = 2.0;
pub const CUTAWAY_BELOW_M: f32 = 0.3;

const STEP_SCHEMA: &str = r#"{"type":"object","description":"One step of a replayed episode: per robot, what it did and where it was","properties":{"step":{"type":"integer"},"time_s":{"type":"number"},"robots":{"type":"array","items":{"type":"object","properties":{"robot":{"type":"integer"},"action":{"type":"string"},"probs":{"type":"array","items":{"type":"number"}},"value":{"type":"number"},"x":{"type":"number"},"y":{"type":"number"},"yaw":{"type":"number"},"geodesic_to_goal":{"type":"number"},"active":{"type":"boolean"}}}}},"required":["step","robots"]}"#;

const ACTION_NAMES: [&str; Action::COUNT] = ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"];
/// One colour per action (STOP, FORWARD, LEFT, RIGHT).
const ACTION_COLORS: [[f64; 3]; Action::COUNT] =
    [[0.85, 0.2, 0.2], [0.15, 0.65, 0.25], [0.2, 0.45, 0.9], [0.85, 0.55, 0.1]];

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

impl EpisodeReplay {
    /// Start the replay of `env`'s episode (as it is reset) at `path`, by `agent`.
    pub fn create(path: &Path, agent: &str, env: &Env) -> Result<EpisodeReplay, RunsError> {
        let mut out = McapOut::create(path)?;
        let (shown, cut) = scene_entities(env);
        out.proto("/scene", 0, &SceneUpdate { deletions: Vec::new(), entities: shown })?;
        out.proto("/scene/cutaway", 0, &SceneUpdate { deletions: Vec::new(), entities: cut })?;
        let dt_ns = (env.config().step_seconds as f64 * 1e9).round() as u64;
        Ok(EpisodeReplay {
            out,
            step: 0,
            dt_ns,
            floor: env.assets().floor_height,
            robot_tracks: vec![Vec::new(); env.robots().len()],
            human_tracks: vec![Vec::new(); env.humans().len()],
            agent: agent.to_string(),
        })
    }

    /// Where the file will be once the episode ends.
    pub fn path(&self) -> &Path {
        self.out.path()
    }

    /// The state of `env` before its next step: frames, robots, humans and
    /// tracks; each robot's depth (`[k, S·S]`, metres) and calibration; and
    /// what each robot decided (`decisions[k]`, empty at the episode's end).
    pub fn step(
        &mut self,
        env: &Env,
        depth_m: Option<&[f32]>,
        decisions: &[Decision<'_>],
    ) -> Result<(), RunsError> {
        let t = self.step * self.dt_ns;
        self.state(env, t)?;
        let cfg = env.config();
        let side = cfg.depth.resolution;
        let px = side * side;
        for k in 0..env.robots().len() {
            let cam = format!("robot{k}/camera");
            if let Some(d) = depth_m.and_then(|d| d.get(k * px..(k + 1) * px)) {
                self.out.proto(&format!("/robot{k}/depth"), t, &depth_image(&cam, side, d, t))?;
                self.out.proto(
                    &format!("/robot{k}/calibration"),
                    t,
                    &calibration(&cam, side, cfg.depth.hfov_degrees, t),
                )?;
            }
        }
        if !decisions.is_empty() {
            self.decisions(env, t, decisions)?;
        }
        self.step += 1;
        Ok(())
    }

    fn state(&mut self, env: &Env, t: u64) -> Result<(), RunsError> {
        self.frames(env, t)?;
        // Robots: body, heading, goal, track.
        let robots = self.robots_update(env, t);
        self.out.proto("/robots", t, &robots)?;
        // Humans: body, heading, track, true plan ahead (in the first robot's privileged view).
        let humans = self.humans_entity(env, t);
        self.out.proto(
            "/humans",
            t,
            &SceneUpdate { deletions: Vec::new(), entities: vec![humans] },
        )?;
        Ok(())
    }

    /// Publishes every robot's `world → robotK` and `robotK → robotK/camera` frames.
    fn frames(&mut self, env: &Env, t: u64) -> Result<(), RunsError> {
        let cfg = env.config();
        let z = self.floor;
        for (k, r) in env.robots().iter().enumerate() {
            let base = format!("robot{k}");
            self.out.proto(
                "/tf",
                t,
                &transform("world", &base, (r.position.x, r.position.y, z, r.yaw), t),
            )?;
            self.out.proto(
                "/tf",
                t,
                &camera_transform(&base, &format!("{base}/camera"), cfg.depth.height, t),
            )?;
        }
        Ok(())
    }

    /// Extends every robot's track and draws its body, heading, goal and track.
    fn robots_update(&mut self, env: &Env, t: u64) -> SceneUpdate {
        let cfg = env.config();
        let z = self.floor;
        let mut robots = SceneUpdate::default();
        for (k, r) in env.robots().iter().enumerate() {
            self.robot_tracks[k].push(r.position);
            let body = if r.active { [0.2, 0.4, 0.95] } else { [0.5, 0.5, 0.6] };
            let mut e = entity(&format!("robot{k}"), "world", t);
            e.cylinders.push(cylinder(
                r.position.x,
                r.position.y,
                z,
                cfg.robot.radius,
                cfg.robot.height,
                color(body, 0.9),
            ));
            e.arrows.push(arrow(
                r.position.x,
                r.position.y,
                z + cfg.robot.height + 0.05,
                r.yaw,
                0.5,
                color(body, 1.0),
            ));
            e.cylinders.push(cylinder(
                r.goal.x,
                r.goal.y,
                z,
                cfg.robot.success_distance,
                0.02,
                color([0.1, 0.8, 0.3], 0.35),
            ));
            e.texts.push(text(
                r.goal.x,
                r.goal.y,
                z + 0.3,
                format!("goal {k}"),
                color([0.1, 0.6, 0.2], 1.0),
            ));
            let track: Vec<Point3> =
                self.robot_tracks[k].iter().map(|p| p3(p.x, p.y, z + 0.03)).collect();
            if track.len() >= 2 {
                e.lines.push(line(track, 0.04, color(body, 1.0), line_primitive::Type::LineStrip));
            }
            robots.entities.push(e);
        }
        robots
    }

    /// Extends every human's track and draws its body, heading, track and
    /// true plan ahead (in the first robot's privileged view), as one entity.
    fn humans_entity(&mut self, env: &Env, t: u64) -> SceneEntity {
        let cfg = env.config();
        let z = self.floor;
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
            let heading = human_heading(env, i);
            e.arrows.push(arrow(p.x, p.y, z + hc.height + 0.05, heading, 0.4, color(c, 1.0)));
            if let Some(tr) = self.human_tracks.get(i).filter(|tr| tr.len() >= 2) {
                e.lines.push(line(
                    tr.iter().map(|q| p3(q.x, q.y, z + 0.02)).collect(),
                    0.03,
                    color(c, 0.8),
                    line_primitive::Type::LineStrip,
                ));
            }
            if mask.get(i).is_some_and(|&m| m > 0.0) {
                let dashes = plan_dashes(&future, i, tt, (r0.position.x, r0.position.y, r0.yaw), z);
                if !dashes.is_empty() {
                    e.lines.push(line(
                        dashes,
                        0.03,
                        color([0.6, 0.3, 0.05], 0.9),
                        line_primitive::Type::LineList,
                    ));
                }
            }
        }
        e
    }

    fn decisions(
        &mut self,
        env: &Env,
        t: u64,
        decisions: &[Decision<'_>],
    ) -> Result<(), RunsError> {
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
            if let Some((p, l)) = imagination(
                &format!("robot{k}"),
                "world",
                (r.position.x, r.position.y, self.floor, r.yaw),
                d,
                motion,
                t,
            ) {
                predicted.entities.push(p);
                lookahead.entities.push(l);
            }
        }
        self.out.json(
            "/replay/step",
            ("navthinker.ReplayStep", STEP_SCHEMA),
            t,
            &json!({"step": self.step, "time_s": t as f64 * 1e-9, "robots": rows}),
        )?;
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
        meta.insert(
            "record".to_string(),
            serde_json::to_string(record)
                .map_err(|e| RunsError::file(self.out.path(), e.to_string()))?,
        );
        self.out.finish(Some(("episode", meta)))
    }
}

/// Human `i`'s heading: its own once it has one, else the direction it
/// walks (0 standing still).
fn human_heading(env: &Env, i: usize) -> f32 {
    let v = env.human_velocity(i);
    let heading = env.humans()[i].heading;
    if heading.is_finite() {
        heading
    } else if v.length() > 1e-4 {
        v.y.atan2(v.x)
    } else {
        0.0
    }
}

/// Human `i`'s true plan ahead (`future`, `[N, T, 2]` in the frame of a
/// robot at `(x, y, yaw)`) as world points at height `z`, dashed.
fn plan_dashes(
    future: &[f32],
    i: usize,
    tt: usize,
    (x, y, yaw): (f32, f32, f32),
    z: f32,
) -> Vec<Point3> {
    // Dashes: every other segment of the plan.
    let pts: Vec<Point3> = (0..tt)
        .map(|j| to_world(x, y, yaw, [future[(i * tt + j) * 2], future[(i * tt + j) * 2 + 1]]))
        .map(|q| p3(q.x, q.y, z + 0.05))
        .collect();
    pts.windows(2).step_by(2).flat_map(|w| [w[0], w[1]]).collect()
}

/// A file name from an episode id or an agent name.
pub fn file_stem(s: &str) -> String {
    s.chars()
        .map(
            |c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' { c } else { '_' },
        )
        .collect()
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
        BaselineReplay {
            path: episode_path(dir, episode_id),
            agent: agent.to_string(),
            replay: None,
            scratch: Default::default(),
            depth: Vec::new(),
        }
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
    fn before_step(
        &mut self,
        env: &mut Env,
        actions: &[Action],
    ) -> Result<(), navthinker_env::EnvError> {
        let side = env.config().depth.resolution;
        let k = env.robots().len();
        self.depth.resize(k * side * side, 0.0);
        for j in 0..k {
            env.render_depth(
                j,
                &mut self.scratch,
                &mut self.depth[j * side * side..(j + 1) * side * side],
            );
        }
        let decisions: Vec<Decision<'_>> = actions
            .iter()
            .map(|&a| Decision { action: a, probs: None, value: None, lookahead: None })
            .collect();
        let depth = std::mem::take(&mut self.depth);
        let r = self.open(env).and_then(|rep| rep.step(env, Some(&depth), &decisions));
        self.depth = depth;
        r.map_err(env_err)
    }

    fn finished(
        &mut self,
        env: &Env,
        record: &EpisodeRecord,
    ) -> Result<(), navthinker_env::EnvError> {
        self.open(env).map_err(env_err)?;
        match self.replay.take() {
            Some(r) => r.finish(env, record).map(|_| ()).map_err(env_err),
            None => Ok(()),
        }
    }
}

/// Replays of a learned policy's episodes ([`navthinker_train::PolicyWatch`]): what it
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
        PolicyReplays {
            dir: dir.to_path_buf(),
            agent: agent.to_string(),
            ids,
            open: BTreeMap::new(),
            threshold,
            written: Vec::new(),
        }
    }

    /// Episode `episode`'s replay, opened at its first step; `None` for the
    /// episodes past `ids` (not replayed).
    fn replay(
        &mut self,
        episode: usize,
        env: &Env,
    ) -> Result<Option<&mut EpisodeReplay>, RunsError> {
        let Some(id) = self.ids.get(episode) else { return Ok(None) };
        if !self.open.contains_key(&episode) {
            let r = EpisodeReplay::create(&episode_path(&self.dir, id), &self.agent, env)?;
            self.open.insert(episode, r);
        }
        Ok(self.open.get_mut(&episode))
    }
}

impl navthinker_train::PolicyWatch for PolicyReplays {
    fn before_step(
        &mut self,
        episode: usize,
        env: &Env,
        depth: &[f32],
        acted: &navthinker_learner::acting::Acted,
        rows: std::ops::Range<usize>,
    ) -> Result<(), navthinker_train::TrainError> {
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
                let lookahead = match (
                    per(&acted.predicted, row),
                    per(&acted.presence, row),
                    per(&acted.nearest, row),
                ) {
                    (Some(p), Some(q), Some(nr)) => Some(Lookahead {
                        predicted: &acted.predicted[p],
                        presence: &acted.presence[q],
                        nearest: &acted.nearest[nr],
                        threshold,
                    }),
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

    fn finished(
        &mut self,
        episode: usize,
        env: &Env,
        record: &EpisodeRecord,
    ) -> Result<(), navthinker_train::TrainError> {
        self.replay(episode, env)?;
        if let Some(r) = self.open.remove(&episode) {
            self.written.push(r.finish(env, record)?);
        }
        Ok(())
    }
}
