//! Starting an episode: the checks that it fits the environment, and its
//! robots, humans and ORCA crowd as [`Env::reset`] builds them.

use glam::Vec2;

use super::{Env, Human, Robot};
use crate::EnvError;
use crate::episode::{Episode, wrap_angle};

fn check_point(what: &str, p: Vec2, ok: bool) -> Result<(), EnvError> {
    if ok {
        Ok(())
    } else {
        Err(EnvError::BadPose {
            what: what.into(),
            x: p.x,
            y: p.y,
            problem: "not on the navigable floor of its scene".into(),
        })
    }
}

impl Env {
    /// An episode this environment can run: its scene, at most
    /// `env.humans.max_count` humans, every start, goal and waypoint free.
    pub(super) fn check_episode(&self, episode: &Episode) -> Result<(), EnvError> {
        if episode.scene != self.assets.scene.id {
            return Err(EnvError::config(
                "episode.scene_id",
                format!(
                    "{} given to an environment of scene {}",
                    episode.scene, self.assets.scene.id
                ),
            ));
        }
        if episode.humans.len() > self.cfg.humans.max_count {
            // The privileged slots (the auxiliary and world-model targets) hold max_count humans: more would be dropped unseen.
            return Err(EnvError::config(
                "env.humans.max_count",
                format!(
                    "episode {} has {} humans, more than env.humans.max_count = {}: raise it",
                    episode.episode_id,
                    episode.humans.len(),
                    self.cfg.humans.max_count
                ),
            ));
        }
        let a = &self.assets;
        for (k, r) in episode.robots.iter().enumerate() {
            check_point(
                &format!("episode {} robot {k} start", episode.episode_id),
                r.start,
                a.robot_nav.is_navigable(r.start),
            )?;
            check_point(
                &format!("episode {} robot {k} goal", episode.episode_id),
                r.goal,
                a.robot_nav.is_navigable(r.goal),
            )?;
        }
        for (k, h) in episode.humans.iter().enumerate() {
            for &w in &h.route {
                check_point(
                    &format!("episode {} human {k} waypoint", episode.episode_id),
                    w,
                    a.human_free.is_free(w),
                )?;
            }
        }
        Ok(())
    }

    /// The episode's robots at their starts, each with its goal's distance field.
    pub(super) fn robots_of(&self, episode: &Episode) -> Vec<Robot> {
        let a = &self.assets;
        episode
            .robots
            .iter()
            .map(|t| {
                let field = a.goal_field(t.goal);
                let geo = field.distance(t.start);
                Robot {
                    position: t.start,
                    yaw: wrap_angle(t.yaw),
                    goal: t.goal,
                    velocity: Vec2::ZERO,
                    active: true,
                    outcome: None,
                    geodesic_start: if t.geodesic > 0.0 { t.geodesic } else { geo },
                    geo,
                    field,
                    path_length: 0.0,
                    steps: 0,
                    compliant_steps: 0,
                    scene_collisions: 0,
                    human_contact: false,
                    min_human_distance: f32::INFINITY,
                }
            })
            .collect()
    }

    /// The episode's humans at the starts of their routes.
    pub(super) fn humans_of(&self, episode: &Episode) -> Vec<Human> {
        let base = self.cfg.human_speed();
        episode
            .humans
            .iter()
            .map(|h| Human {
                route: h.route.clone(),
                target: 1 % h.route.len(),
                arrived: h.route.len() < 2 && !self.cfg.humans.loop_routes,
                path: None,
                next: 0,
                later: Vec::new(),
                speed: base * h.speed_scale,
                heading: f32::NAN,
                anchor: h.route[0],
                anchor_step: 0,
            })
            .collect()
    }

    /// The ORCA crowd of the humans (and of the robots, when humans react to them).
    pub(super) fn fill_crowd(&mut self) {
        self.crowd.clear();
        let hc = &self.cfg.humans;
        for h in &self.humans {
            self.crowd.add_agent(h.route[0], Vec2::ZERO, hc.orca_params(hc.radius, h.speed));
        }
        self.robot_agents.clear();
        if hc.react_to_robot {
            for r in &self.robots {
                let params =
                    hc.orca_params(self.cfg.robot.radius + hc.robot_margin, self.cfg.robot_speed());
                let i = self.crowd.add_agent(r.position, Vec2::ZERO, params);
                // The robot is moved by its policy, and does not run ORCA:
                // humans take the whole avoidance on themselves.
                self.crowd.set_driven(i, true);
                self.crowd.set_cooperative(i, false);
                self.robot_agents.push(i);
            }
        }
    }
}
