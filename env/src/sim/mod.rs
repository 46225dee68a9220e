//! One social-navigation environment: K robots and a crowd in one scene.
//!
//! Step order: every active robot executes its action (forward steps slide
//! along walls and are blocked by other robots, as on Habitat's navmesh);
//! then the humans take one ORCA step along their routes (seeing the robots
//! only when `react_to_robot`); then contacts, rewards and metrics are
//! evaluated. A robot's episode ends on STOP, human contact or timeout; the
//! environment's episode ends when every robot's has.

use std::sync::Arc;

use glam::Vec2;

use crate::EnvError;
use crate::assets::SceneAssets;
use crate::config::{EnvConfig, ProximityShape};
use crate::episode::{Episode, wrap_angle};
use crate::geodesic::{DistanceField, geodesic_within};
use crate::metrics::{EpisodeRecord, RobotRecord};
use crate::orca::Crowd;
use crate::render::Cylinder;

mod humans;
mod observe;
mod reset;
pub use humans::{HUMAN_STATE_DIM, Human};

/// Habitat's discrete actions, in Habitat's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Action {
    Stop = 0,
    Forward = 1,
    TurnLeft = 2,
    TurnRight = 3,
}

impl Action {
    pub const ALL: [Action; 4] =
        [Action::Stop, Action::Forward, Action::TurnLeft, Action::TurnRight];
    pub const COUNT: usize = 4;

    pub fn from_index(i: usize) -> Option<Action> {
        Action::ALL.get(i).copied()
    }
}

/// Why a robot's episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Success,
    /// STOP farther than the success distance.
    StoppedEarly,
    HumanCollision,
    Timeout,
}

/// The reward of one robot on one step, term by term.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RewardTerms {
    pub progress: f32,
    pub slack: f32,
    pub success: f32,
    pub proximity: f32,
    pub contact: f32,
    pub scene: f32,
    /// Falcon's trajectory-cover term (standing on a human's upcoming path).
    pub cover: f32,
    /// The term supplied from outside (e.g. a world-model trajectory cost).
    pub extra: f32,
}

impl RewardTerms {
    pub fn total(&self) -> f32 {
        self.progress
            + self.slack
            + self.success
            + self.proximity
            + self.contact
            + self.scene
            + self.cover
            + self.extra
    }
}

/// What one robot got from one step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepResult {
    pub reward: f32,
    pub terms: RewardTerms,
    /// The robot's episode ended on this step.
    pub done: bool,
    /// The robot was already done before this step (its action was ignored).
    pub inactive: bool,
}

/// A robot's state and running metrics.
#[derive(Debug, Clone)]
pub struct Robot {
    pub position: Vec2,
    pub yaw: f32,
    pub goal: Vec2,
    /// Displacement of the last step divided by the step time.
    pub velocity: Vec2,
    pub active: bool,
    pub outcome: Option<Outcome>,
    field: Arc<DistanceField>,
    geodesic_start: f32,
    geo: f32,
    path_length: f32,
    steps: u32,
    compliant_steps: u32,
    scene_collisions: u32,
    human_contact: bool,
    min_human_distance: f32,
}

impl Robot {
    /// Current geodesic distance to the goal.
    pub fn geodesic_to_goal(&self) -> f32 {
        self.geo
    }
    pub fn field(&self) -> &DistanceField {
        &self.field
    }
}

/// One environment.
#[derive(Debug, Clone)]
pub struct Env {
    cfg: Arc<EnvConfig>,
    assets: Arc<SceneAssets>,
    episode: Episode,
    robots: Vec<Robot>,
    humans: Vec<Human>,
    crowd: Crowd,
    /// Crowd index of each robot when humans react to robots.
    robot_agents: Vec<usize>,
    step: u32,
    cylinders: Vec<Cylinder>,
    /// Per-step scratch: which robots stopped, which bumped.
    stopped: Vec<bool>,
    bumped: Vec<bool>,
}

impl Env {
    /// An environment running `episode` in the scene of `assets`. Fails
    /// when a start, goal or waypoint is not navigable.
    pub fn new(
        cfg: Arc<EnvConfig>,
        assets: Arc<SceneAssets>,
        episode: Episode,
    ) -> Result<Env, EnvError> {
        let crowd = Crowd::new(assets.obstacles.clone());
        let mut env = Env {
            cfg,
            assets,
            episode: episode.clone(),
            robots: Vec::new(),
            humans: Vec::new(),
            crowd,
            robot_agents: Vec::new(),
            step: 0,
            cylinders: Vec::new(),
            stopped: Vec::new(),
            bumped: Vec::new(),
        };
        env.reset(episode)?;
        Ok(env)
    }

    /// Starts `episode` (which must be in the same scene).
    pub fn reset(&mut self, episode: Episode) -> Result<(), EnvError> {
        self.check_episode(&episode)?;
        self.robots = self.robots_of(&episode);
        self.humans = self.humans_of(&episode);
        self.fill_crowd();
        for i in 0..self.humans.len() {
            self.plan_leg(i);
        }
        self.step = 0;
        self.episode = episode;
        for k in 0..self.robots.len() {
            let d = self.nearest_human(self.robots[k].position);
            self.robots[k].min_human_distance = d;
        }
        Ok(())
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    pub fn assets(&self) -> &Arc<SceneAssets> {
        &self.assets
    }
    pub fn episode(&self) -> &Episode {
        &self.episode
    }
    pub fn robots(&self) -> &[Robot] {
        &self.robots
    }
    pub fn humans(&self) -> &[Human] {
        &self.humans
    }
    pub fn crowd(&self) -> &Crowd {
        &self.crowd
    }
    /// Steps taken in this episode.
    pub fn elapsed(&self) -> u32 {
        self.step
    }
    pub fn human_position(&self, i: usize) -> Vec2 {
        self.crowd.position(i)
    }
    pub fn human_velocity(&self, i: usize) -> Vec2 {
        self.crowd.velocity(i)
    }
    /// Every robot's episode has ended.
    pub fn done(&self) -> bool {
        self.robots.iter().all(|r| !r.active)
    }

    /// The distance from robot position `p` to human `i` for the social
    /// terms when it is below `limit`, else `None`: geodesic over the robot's
    /// free space where a path exists (Euclidean otherwise) with `geodesic`,
    /// else the centre distance.
    fn social_distance(&self, p: Vec2, i: usize, limit: f32, geodesic: bool) -> Option<f32> {
        let q = self.crowd.position(i);
        if geodesic {
            // Over the navigable component: both ends on it means a path
            // exists; an end off it (another component, or a robot that slid
            // into a cell too close to a wall) reads Euclidean.
            let m = &self.assets.robot_nav;
            geodesic_within(&m.grid, &m.nav, p, q, limit)
        } else {
            let d = (q - p).length();
            (d < limit).then_some(d)
        }
    }

    fn nearest_human(&self, p: Vec2) -> f32 {
        (0..self.humans.len())
            .map(|i| (self.crowd.position(i) - p).length())
            .fold(f32::INFINITY, f32::min)
    }

    /// Whether a robot disc at `p` is clear of the scene and of the other robots.
    fn robot_free(&self, k: usize, p: Vec2) -> bool {
        let r = self.cfg.robot.radius;
        self.assets.geometry.disc_free(p, r)
            && self
                .robots
                .iter()
                .enumerate()
                .all(|(j, o)| j == k || (o.position - p).length_squared() >= 4.0 * r * r)
    }

    /// Moves robot `k` by `delta`, sliding along whatever blocks it.
    /// Returns the new position and whether the motion was obstructed.
    fn slide(&self, k: usize, delta: Vec2) -> (Vec2, bool) {
        let r = self.cfg.robot.radius;
        // Normal of what blocked us: the nearest wall, or the other robot.
        let normal = |contact: Vec2| {
            let robot_normal = self
                .robots
                .iter()
                .enumerate()
                .filter(|&(j, o)| j != k && (o.position - contact).length() < 2.0 * r + 0.02)
                .map(|(_, o)| (contact - o.position).normalize_or_zero())
                .next();
            robot_normal.or_else(|| self.assets.geometry.nearest_normal(contact))
        };
        crate::collide::slide(self.robots[k].position, delta, |p| self.robot_free(k, p), normal)
    }

    /// Advances one step. `actions[k]` is robot k's action (ignored for
    /// robots already done); `extra[k]`, when given, is added to robot k's
    /// reward (the outside hook, e.g. a predicted-trajectory cost).
    pub fn step(&mut self, actions: &[Action], extra: Option<&[f32]>, out: &mut [StepResult]) {
        let mut stopped = std::mem::take(&mut self.stopped);
        let mut bumped = std::mem::take(&mut self.bumped);
        stopped.clear();
        stopped.resize(self.robots.len(), false);
        bumped.clear();
        bumped.resize(self.robots.len(), false);
        // 1. Robots act.
        self.act_robots(actions, &mut stopped, &mut bumped);
        // 2. Humans walk.
        self.walk_humans();
        // 3. Contacts, rewards, metrics.
        for k in 0..self.robots.len() {
            out[k] = if self.robots[k].active {
                let extra_k = extra.and_then(|e| e.get(k)).copied().unwrap_or(0.0);
                self.score_robot(k, stopped[k], bumped[k], extra_k)
            } else {
                StepResult { inactive: true, ..StepResult::default() }
            };
        }
        self.stopped = stopped;
        self.bumped = bumped;
    }

    /// Every active robot takes its action (STOP marks it stopped, a
    /// FORWARD that slid along a wall marks it bumped).
    fn act_robots(&mut self, actions: &[Action], stopped: &mut [bool], bumped: &mut [bool]) {
        let rc = self.cfg.robot.clone();
        let dt = self.cfg.step_seconds;
        for k in 0..self.robots.len() {
            if !self.robots[k].active {
                self.robots[k].velocity = Vec2::ZERO;
                continue;
            }
            let before = self.robots[k].position;
            match actions.get(k).copied().unwrap_or(Action::Stop) {
                Action::Stop => stopped[k] = true,
                Action::TurnLeft => {
                    self.robots[k].yaw =
                        wrap_angle(self.robots[k].yaw + rc.turn_degrees.to_radians())
                }
                Action::TurnRight => {
                    self.robots[k].yaw =
                        wrap_angle(self.robots[k].yaw - rc.turn_degrees.to_radians())
                }
                Action::Forward => {
                    let yaw = self.robots[k].yaw;
                    let (p, blocked) =
                        self.slide(k, Vec2::new(yaw.cos(), yaw.sin()) * rc.forward_step);
                    self.robots[k].position = p;
                    bumped[k] = blocked;
                }
            }
            let r = &mut self.robots[k];
            r.velocity = (r.position - before) / dt;
            r.path_length += (r.position - before).length();
        }
    }

    /// The humans walk one step (the robots, where humans react to them, as ORCA agents moved by their policy).
    fn walk_humans(&mut self) {
        let dt = self.cfg.step_seconds;
        for (k, &i) in self.robot_agents.iter().enumerate() {
            self.crowd.set_position(i, self.robots[k].position);
            self.crowd.set_velocity(i, self.robots[k].velocity);
        }
        self.steer_humans();
        self.crowd.step(dt);
        self.step += 1;
    }

    /// Robot `k`'s reward terms and metrics after the step, and whether its episode ended.
    fn score_robot(&mut self, k: usize, stopped: bool, bumped: bool, extra_k: f32) -> StepResult {
        let rc = &self.cfg.robot;
        let w = &self.cfg.reward;
        let contact = rc.radius + self.cfg.humans.radius;
        let pos = self.robots[k].position;
        let near = self.nearest_human(pos);
        let geo = self.robots[k].field.distance(pos);
        // PSC: every human at least psc_distance away (geodesic where a path exists).
        let m = &self.cfg.metrics;
        let compliant = near >= m.psc_distance
            || (0..self.humans.len())
                .all(|i| self.social_distance(pos, i, m.psc_distance, m.psc_geodesic).is_none());
        let (proximity, cover) = self.social_terms(pos, geo, near);
        let r = &mut self.robots[k];
        let mut t =
            RewardTerms { slack: w.slack, extra: extra_k, proximity, cover, ..Default::default() };
        if geo.is_finite() && r.geo.is_finite() {
            t.progress = w.progress * (r.geo - geo);
        }
        r.geo = geo;
        r.steps += 1;
        r.min_human_distance = r.min_human_distance.min(near);
        if compliant {
            r.compliant_steps += 1;
        }
        if bumped {
            r.scene_collisions += 1;
            t.scene = -w.scene_collision;
        }
        if near < contact {
            r.human_contact = true;
            t.contact = -w.contact;
            r.outcome = Some(Outcome::HumanCollision);
        } else if stopped {
            if geo < rc.success_distance {
                t.success = w.success;
                r.outcome = Some(Outcome::Success);
            } else {
                r.outcome = Some(Outcome::StoppedEarly);
            }
        } else if self.step >= rc.max_steps {
            r.outcome = Some(Outcome::Timeout);
        }
        if r.outcome.is_some() {
            r.active = false;
        }
        StepResult {
            done: r.outcome.is_some(),
            terms: t,
            reward: t.total(),
            ..StepResult::default()
        }
    }

    /// Falcon's social terms at `pos` (goal `geo` away, nearest human `near`):
    /// the proximity penalty and the trajectory-cover penalty, only while
    /// the goal is farther than `env.reward.social_goal_distance`.
    fn social_terms(&self, pos: Vec2, geo: f32, near: f32) -> (f32, f32) {
        let w = &self.cfg.reward;
        let (mut proximity, mut cover) = (0.0, 0.0);
        if geo > w.social_goal_distance || geo.is_nan() {
            if w.proximity > 0.0 && near < w.proximity_distance {
                let ds = (0..self.humans.len()).filter_map(|i| {
                    self.social_distance(pos, i, w.proximity_distance, w.proximity_geodesic)
                });
                proximity = match w.proximity_shape {
                    ProximityShape::Exponential => {
                        ds.map(|d| -w.proximity * (-d / w.proximity_distance).exp()).sum()
                    }
                    ProximityShape::Nearest => ds.fold(0.0, |_, _| -w.proximity),
                };
            }
            if w.trajectory_cover > 0.0 {
                cover = self.cover_penalty(pos);
            }
        }
        (proximity, cover)
    }

    /// The humans walk on for `seconds` while every robot stands still (a
    /// real robot waiting for its action during a round trip to a policy
    /// server), in steps of at most `env.step_seconds`. A human that comes
    /// within contact of an active robot ends that robot's episode as a
    /// human collision, as in [`Env::step`]; the step counter and the
    /// robots' poses do not change.
    pub fn humans_walk(&mut self, seconds: f32) {
        if !(seconds > 0.0 && seconds.is_finite()) || self.done() {
            return;
        }
        let contact = self.cfg.robot.radius + self.cfg.humans.radius;
        let mut left = seconds;
        while left > 1e-6 {
            let dt = left.min(self.cfg.step_seconds);
            for (k, &i) in self.robot_agents.iter().enumerate() {
                self.robots[k].velocity = Vec2::ZERO;
                self.crowd.set_position(i, self.robots[k].position);
                self.crowd.set_velocity(i, Vec2::ZERO);
            }
            self.steer_humans();
            self.crowd.step(dt);
            for k in 0..self.robots.len() {
                if !self.robots[k].active {
                    continue;
                }
                let near = self.nearest_human(self.robots[k].position);
                let r = &mut self.robots[k];
                r.min_human_distance = r.min_human_distance.min(near);
                if near < contact {
                    r.human_contact = true;
                    r.outcome = Some(Outcome::HumanCollision);
                    r.active = false;
                }
            }
            left -= dt;
        }
    }

    /// The finished episode's record (valid once [`Env::done`]).
    pub fn record(&self) -> EpisodeRecord {
        let robots = self
            .robots
            .iter()
            .map(|r| {
                let success = r.outcome == Some(Outcome::Success);
                let l = r.geodesic_start;
                RobotRecord {
                    success,
                    spl: if success { l / l.max(r.path_length).max(1e-9) } else { 0.0 },
                    psc: if r.steps == 0 { 1.0 } else { r.compliant_steps as f32 / r.steps as f32 },
                    h_coll: r.human_contact,
                    steps: r.steps,
                    path_length: r.path_length,
                    geodesic: l,
                    scene_collisions: r.scene_collisions,
                    min_human_distance: r.min_human_distance,
                    outcome: r
                        .outcome
                        .map(|o| format!("{o:?}"))
                        .unwrap_or_else(|| "Running".into()),
                }
            })
            .collect();
        EpisodeRecord {
            episode_id: self.episode.episode_id.clone(),
            scene_id: self.episode.scene.to_string(),
            robots,
            humans: self.humans.len() as u64,
        }
    }
}
